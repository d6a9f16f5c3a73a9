import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import TINY_CLVIT

from clvit.checkpoint import load_model, read_meta, read_safetensors
from clvit.data.dataset import find_samples
from clvit.errors import ClvitError
from clvit.evaluate import evaluate_predictor
from clvit.inference import Predictor
from clvit.train import TrainConfig, caveline_loss, train


def tiny_config(root, out, **kw):
    base = dict(
        model="clvit-light",
        data=str(root),
        train_sites=["florida", "spain"],
        val_site="mexico",
        out=str(out),
        size=(128, 72),
        epochs=6,
        batch=4,
        lr=3e-3,
        model_kwargs=TINY_CLVIT,
        progress=False,
    )
    return TrainConfig(**{**base, **kw})


def test_loss_matches_hand_computed_values():
    logits = torch.zeros(1, 1, 2, 2)  # p = 0.5 everywhere
    target = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    bce = np.log(2)
    dice = 1 - (2 * 0.5 + 1) / (1 + 4 * 0.25 + 1)  # smooth = 1
    assert caveline_loss(logits, target, lambda_ce=1, lambda_dice=0).item() == pytest.approx(bce, rel=1e-5)
    assert caveline_loss(logits, target, lambda_ce=0, lambda_dice=1).item() == pytest.approx(dice, rel=1e-5)
    assert caveline_loss(logits, target, lambda_ce=2, lambda_dice=3).item() == pytest.approx(
        2 * bce + 3 * dice, rel=1e-5
    )
    # per-sample weights: a weight-0 sample does not count
    two = torch.cat([logits, torch.full((1, 1, 2, 2), 5.0)])
    targets = torch.cat([target, target])
    w = torch.tensor([1.0, 0.0])
    assert caveline_loss(two, targets, w).item() == pytest.approx(caveline_loss(logits, target).item(), rel=1e-5)


def test_training_lowers_the_loss_and_beats_an_untrained_model(synthetic_root, tmp_path):
    result = train(tiny_config(synthetic_root, tmp_path / "run"))
    losses = [h["train_loss"] for h in result.history]
    assert losses[-1] < losses[0]
    model, meta = load_model(result.best)
    assert meta.model == "clvit-light" and (meta.width, meta.height) == (128, 72)
    assert meta.extra["train_sites"] == ["florida", "spain"]
    samples = find_samples(synthetic_root, ["florida", "spain"])
    trained = evaluate_predictor(Predictor.from_model(model, meta), samples)
    torch.manual_seed(0)
    from clvit.models import create_model

    untrained = evaluate_predictor(Predictor.from_model(create_model("clvit-light", **TINY_CLVIT), meta), samples)
    assert trained["iou"] > untrained["iou"] + 0.05
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == len(result.history)
    assert any((tmp_path / "run" / "tb").iterdir())


def test_interrupted_run_resumes_to_the_same_weights(synthetic_root, tmp_path):
    full = train(tiny_config(synthetic_root, tmp_path / "full", epochs=2, val_site=None))
    # The same run stopped after 5 of its 8 steps (mid-epoch), then resumed.
    cut = train(tiny_config(synthetic_root, tmp_path / "cut", epochs=2, val_site=None, max_steps=5, save_every_s=0))
    # Resumed with the same limit, the run is already done: not one step more.
    again = train(tiny_config(synthetic_root, tmp_path / "cut", epochs=2, val_site=None, max_steps=5), resume=True)
    assert again.history == cut.history and read_meta(again.last).extra["step"] == 5
    resumed = train(tiny_config(synthetic_root, tmp_path / "cut", epochs=2, val_site=None), resume=True)
    a, _ = load_model(full.last)
    b, _ = load_model(resumed.last)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(va.float(), vb.float(), atol=1e-6), k
    assert read_meta(resumed.last).extra["step"] == 8


def test_killed_process_resumes_from_the_command_line(synthetic_root, tmp_path):
    run = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "clvit",
        "train",
        "--data",
        str(synthetic_root),
        "--train-sites",
        "florida,spain",
        "--val-site",
        "",
        "--out",
        str(run),
        "--size",
        "128x72",
        "--epochs",
        "50",
        "--batch",
        "4",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run / "state.safetensors").exists() and time.time() < deadline:
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (run / "state.safetensors").exists()
    step_at_kill = json.loads(read_safetensors(run / "state.safetensors")[1]["loop"])["step"]
    # Resume with a small budget: it must continue from the saved step, not from zero.
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "from clvit.cli.train import config_of_run; from clvit.train import train;"
            f"c=config_of_run({str(run)!r}); c.max_steps={step_at_kill}+2; c.progress=False;"
            "train(c, resume=True)",
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert read_meta(run / "last.safetensors").extra["step"] == step_at_kill + 2


def test_refuses_to_overwrite_a_run_and_checks_sites(synthetic_root, tmp_path):
    train(tiny_config(synthetic_root, tmp_path / "r", epochs=1, max_steps=1, val_site=None))
    with pytest.raises(ClvitError, match="already holds a run"):
        train(tiny_config(synthetic_root, tmp_path / "r", epochs=1))
    with pytest.raises(ClvitError, match="both a training and the validation site"):
        train(tiny_config(synthetic_root, tmp_path / "s", val_site="spain"))
    with pytest.raises(ClvitError, match="nothing to resume"):
        train(tiny_config(synthetic_root, tmp_path / "none"), resume=True)


def test_epoch_lines_go_to_stderr_so_json_stdout_stays_one_document(synthetic_root, tmp_path, capsys):
    train(tiny_config(synthetic_root, tmp_path / "r", epochs=1, val_site=None, progress=True))
    captured = capsys.readouterr()
    assert captured.out == ""
    assert json.loads(captured.err.strip().splitlines()[-1])["epoch"] == 1


def test_unknown_model_leaves_no_run_folder(synthetic_root, tmp_path):
    with pytest.raises(ClvitError, match="unknown model"):
        train(tiny_config(synthetic_root, tmp_path / "r", model="no-such-model"))
    assert not (tmp_path / "r").exists()


def _rope_line(i: int) -> np.ndarray:
    import cv2

    line = np.zeros((48, 64), np.uint8)
    cv2.line(line, (0, 10 + 6 * i), (63, 14 + 6 * i), 1, 3)
    return line


def _half_seen_site(root, n=4):
    """ROOT/s: a bright rope across dark frames, its masks marking the left half only (as
    `clvit synth --truth seen` marks a rope that fades into the dark), the whole rope in ropes/."""
    from clvit.io import write_image

    for i in range(n):
        rope = _rope_line(i)
        image = np.where(rope[..., None] > 0, 220, 30).astype(np.uint8).repeat(3, axis=2)
        seen = rope.copy()
        seen[:, 32:] = 0
        write_image(root / "s" / "images" / f"f{i}.png", image)
        write_image(root / "s" / "masks" / f"f{i}.png", seen * 255)
        write_image(root / "s" / "ropes" / f"f{i}.png", rope * 255)


def test_unseen_rope_ignored_is_not_taught_as_background(tmp_path):
    from clvit.io import read_image

    _half_seen_site(tmp_path / "data")
    probability = {}
    for mode in ("background", "ignore"):
        cfg = tiny_config(
            tmp_path / "data",
            tmp_path / mode,
            train_sites=["s"],
            val_site=None,
            size=(64, 48),
            epochs=20,
            augment="basic",
            unseen_rope=mode,
        )
        model, meta = load_model(train(cfg).best)
        assert json.loads((tmp_path / mode / "config.json").read_text())["unseen_rope"] == mode
        predictor = Predictor.from_model(model, meta)
        on_unseen = []
        for i in range(4):
            unseen = _rope_line(i) > 0
            unseen[:, :36] = False  # the right half, a few px clear of the cut
            on_unseen.append(
                predictor.probability(read_image(tmp_path / "data" / "s" / "images" / f"f{i}.png"))[unseen]
            )
        probability[mode] = float(np.concatenate(on_unseen).mean())
    # taught as background the unseen half fades; left out of the loss the model traces the rope there too
    assert probability["ignore"] > probability["background"] + 0.15, probability


def test_a_site_without_ropes_is_named_when_unseen_rope_is_ignored(tmp_path, capsys):
    from conftest import make_site

    _half_seen_site(tmp_path / "data")
    make_site(tmp_path / "data", "plain", size=(64, 48))
    cfg = tiny_config(
        tmp_path / "data",
        tmp_path / "run",
        train_sites=["s", "plain"],
        val_site=None,
        size=(64, 48),
        max_steps=1,
        unseen_rope="ignore",
    )
    train(cfg)
    assert "note: --unseen-rope ignore: plain has no ropes/; its masks train as they are" in capsys.readouterr().err
