"""`clvit weak init --start`: a checkpoint becomes phase 1, so predicting needs no training first."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clvit.checkpoint import ModelMeta, read_meta, save_checkpoint
from clvit.cli import main
from clvit.errors import ClvitError
from clvit.io import write_image
from clvit.weak import phases
from clvit.weak.project import Project

W, H = 96, 64
TINY = {"decoder_features": 128, "n_maps": 16}


@pytest.fixture()
def start(tmp_path):
    from clvit.models import create_model

    path = tmp_path / "start.safetensors"
    model = create_model("clvit-light", **TINY)
    save_checkpoint(path, model, ModelMeta(model="clvit-light", width=W, height=H, model_kwargs=TINY))
    return path


def _pool(folder, n=4):
    for i in range(n):
        image = np.full((H, W, 3), 30, np.uint8)
        image[20 + i : 23 + i] = 220  # a bright horizontal band, moving down by one row per frame
        write_image(folder / f"f{i}.png", image)
    return folder


def test_start_is_phase_one_and_predict_runs_at_once(tmp_path, start):
    project = Project.create(tmp_path / "proj", _pool(tmp_path / "pool"), start_weights=start)
    assert project.current_phase == 1
    copied = project.checkpoint(1)
    assert copied.is_relative_to(project.root) and copied.read_bytes() == start.read_bytes()
    # Model, kwargs and size come from the checkpoint, not from the defaults.
    assert (project.config["model"], project.config["model_kwargs"], project.size) == ("clvit-light", TINY, (W, H))
    result = phases.predict_phase(project, progress=False)
    assert (result["phase"], result["predicted"]) == (1, 4)
    assert project.status_counts()["predicted"] == 4


def test_phase_two_trains_from_the_start(tmp_path, start):
    project = Project.create(tmp_path / "proj", _pool(tmp_path / "pool"), start_weights=start)
    band = np.zeros((H, W), np.uint8)
    band[20:23] = 1
    project.save_hand_label(project.frame("f0").id, band, by="test")
    result = phases.train_phase(project, epochs=1, batch=2, progress=False)
    assert (result["phase"], result["hand_samples"], result["seed_samples"]) == (2, 1, 0)
    assert result["init_weights"] == "models/phase1/start.safetensors"


def test_start_of_another_model_than_asked_is_refused(tmp_path, start):
    with pytest.raises(ClvitError, match="not --model 'deeplabv3plus'"):
        Project.create(tmp_path / "proj", _pool(tmp_path / "pool"), start_weights=start, model="deeplabv3plus")
    assert not (tmp_path / "proj" / "project.db").exists()


def test_cli_start_default_and_bad_start(tmp_path, start, capsys):
    pool = _pool(tmp_path / "pool")
    assert main(["weak", "init", str(tmp_path / "a"), "--pool", str(pool), "--start", str(start), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["start_weights"] == str(start.resolve()) and summary["model"] == "clvit-light"
    # With --seed-data the default is no start: phase 1 trains on the seed sites.
    seed = tmp_path / "seed"
    _pool(seed / "florida" / "images")
    assert main(["weak", "init", str(tmp_path / "b"), "--pool", str(pool), "--seed-data", str(seed), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["start_weights"] is None
    assert Project.open(tmp_path / "b").current_phase == 0
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert main(["weak", "init", str(tmp_path / "c"), "--pool", str(pool), "--start", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bad.safetensors" in err and err.count("\n") == 1
    assert not (tmp_path / "c" / "project.db").exists()


def test_cli_default_start_is_the_shipped_checkpoint(tmp_path, capsys):
    from clvit.shipped import SHIPPED_WEIGHTS

    assert main(["weak", "init", str(tmp_path / "p"), "--pool", str(_pool(tmp_path / "pool")), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = read_meta(SHIPPED_WEIGHTS)
    assert summary["start_weights"] == str(SHIPPED_WEIGHTS.resolve())
    assert (summary["model"], summary["width"], summary["height"]) == (meta.model, meta.width, meta.height)
