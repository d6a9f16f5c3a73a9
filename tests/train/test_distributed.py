"""Several training processes (torchrun, gloo on the CPU), devices, precision and torch.compile."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_CLVIT

from clvit import distributed
from clvit.checkpoint import read_meta, read_safetensors
from clvit.errors import ClvitError
from clvit.train import EpochSampler, TrainConfig, amp_dtype, train

REPO = Path(__file__).resolve().parents[2]

# Each rank trains, then writes a hash of every tensor of its in-memory model: identical weights
# on both ranks means DDP really averaged the gradients (no rank drifted off on its own data).
RANK_SCRIPT = """
import hashlib, json, os, sys
from pathlib import Path
from clvit.train import TrainConfig, train

cfg = TrainConfig(**json.loads(sys.argv[1]))
result = train(cfg)
hashes = {k: hashlib.sha256(v.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
          for k, v in result.model.state_dict().items()}
report = {"rank": int(os.environ["RANK"]), "hashes": hashes, "history": result.history}
Path(sys.argv[2], f"rank{os.environ['RANK']}.json").write_text(json.dumps(report))
"""


def torchrun(*args, timeout=240) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def tiny(root, out, **kw) -> dict:
    base = dict(
        model="clvit-light",
        data=str(root),
        train_sites=["florida", "spain"],
        val_site=None,
        out=str(out),
        size=[128, 72],
        epochs=1,
        batch=2,
        lr=3e-3,
        model_kwargs=TINY_CLVIT,
        progress=False,
        device="cpu",
    )
    return {**base, **kw}


def tensor_hashes(path) -> dict:
    tensors, _ = read_safetensors(path)
    return {k: hashlib.sha256(v.contiguous().numpy().tobytes()).hexdigest() for k, v in tensors.items()}


def loop_of(run) -> dict:
    return json.loads(read_safetensors(Path(run) / "state.safetensors")[1]["loop"])


def test_sampler_position_is_counted_in_samples_whatever_the_world_size():
    n = 11
    perm = [i for i in EpochSampler(n, seed=3, epoch=1)]  # one process: the permutation itself
    assert sorted(perm) == list(range(n, 2 * n))
    for world in (1, 2, 3):
        for skip in (0, 4, 9):
            shares = [list(EpochSampler(n, seed=3, epoch=1, skip=skip, world=world, rank=r)) for r in range(world)]
            assert len({len(s) for s in shares}) == 1  # the same number of steps everywhere
            # Step k of every rank together uses the next batch*world samples of the permutation.
            dealt = [s[i] for i in range(len(shares[0])) for s in shares]
            assert dealt[: n - skip] == perm[skip:]
            assert set(dealt[n - skip :]) <= set(perm[skip:])  # padding repeats, never adds


@pytest.mark.distributed
def test_two_processes_keep_identical_weights_and_resume_in_one(synthetic_root, tmp_path):
    run = tmp_path / "ddp"
    # 16 samples, 2 per process: 4 steps per epoch. Stop after 3, mid-epoch, validation on.
    cfg = tiny(synthetic_root, run, val_site="mexico", max_steps=3, save_every_s=0)
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    proc = torchrun(str(script), json.dumps(cfg), str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["hashes"] == r1["hashes"]
    assert r0["history"] == r1["history"] and "val_iou" in r0["history"][-1]
    # Rank 0's files hold those same weights.
    assert tensor_hashes(run / "last.safetensors") == r0["hashes"]
    loop = loop_of(run)
    assert (loop["world_size"], loop["step"], loop["samples_in_epoch"]) == (2, 3, 12)
    assert json.loads((run / "config.json").read_text())["runtime"]["world_size"] == 2
    assert (run / "metrics.jsonl").read_text().count("\n") == 1

    # The same run finished by one process: the 4 samples left are 2 steps of 2.
    resumed = train(TrainConfig(**{**cfg, "max_steps": None}), resume=True)
    assert read_meta(resumed.last).extra["step"] == 5 and read_meta(resumed.last).extra["epoch"] == 1
    loop = loop_of(run)
    assert (loop["world_size"], loop["samples"], loop["samples_in_epoch"], loop["epoch"]) == (1, 16, 0, 1)
    assert tensor_hashes(run / "last.safetensors") != r0["hashes"]


@pytest.mark.distributed
def test_one_process_run_resumes_under_torchrun_from_the_command_line(synthetic_root, tmp_path):
    run = tmp_path / "single"
    # bf16 autocast on the CPU: the mixed-precision code path that GPUs take, tried here for real.
    train(TrainConfig(**tiny(synthetic_root, run, max_steps=2, amp="bf16")))
    assert loop_of(run)["samples_in_epoch"] == 4
    proc = torchrun("-m", "clvit", "train", "--resume", str(run), "--max-steps", "4", "--amp", "off", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)  # one JSON document: only rank 0 reports
    assert report["world_size"] == 2 and report["step"] == 4 and report["last"] == str(run / "last.safetensors")
    loop = loop_of(run)
    assert (loop["world_size"], loop["step"], loop["samples_in_epoch"]) == (2, 4, 4 + 2 * 2 * 2)
    config = json.loads((run / "config.json").read_text())
    assert config["runtime"]["resumed"] and config["runtime"]["amp"] == "off" and config["amp"] == "off"
    assert config["model_kwargs"] == TINY_CLVIT


def test_resume_cannot_change_what_the_run_learns(synthetic_root, tmp_path, capsys):
    from clvit.cli import main
    from clvit.train.config import save_run_config

    run = tmp_path / "r"
    run.mkdir()
    save_run_config(run, TrainConfig(**tiny(synthetic_root, run)).resolved())
    assert main(["train", "--resume", str(run), "--model", "unet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--model cannot change in a resumed run" in err
    assert main(["train", "--resume", str(run), "--config", str(run / "config.yaml")]) == 2
    assert "a resumed run keeps its own configuration" in capsys.readouterr().err


def test_devices_and_precision_are_checked():
    assert distributed.resolve_device("cpu") == torch.device("cpu")
    assert distributed.resolve_device("auto").type in ("cpu", "cuda", "mps")
    with pytest.raises(ClvitError, match="choose one of"):
        distributed.resolve_device("tpu")
    cpu = torch.device("cpu")
    assert amp_dtype("auto", cpu) is None and amp_dtype("off", cpu) is None
    assert amp_dtype("bf16", cpu) is torch.bfloat16
    with pytest.raises(ClvitError, match="fp16 needs a CUDA GPU"):
        amp_dtype("fp16", cpu)
    if not torch.cuda.is_available():
        with pytest.raises(ClvitError, match="no CUDA GPU"):
            distributed.resolve_device("cuda")
    # Outside torchrun: one process of rank 0, and the helpers do nothing.
    assert distributed.setup("cpu").world == 1 and distributed.is_rank0()
    assert distributed.broadcast({"a": 1}) == {"a": 1} and distributed.broadcast_flags(True, False) == (True, False)
    distributed.raise_if_any(None)
    with pytest.raises(ClvitError, match="boom"):
        distributed.raise_if_any("boom")


def test_bad_device_is_one_error_line(tmp_path, capsys):
    from clvit.cli import main

    assert main(["train", "--data", str(tmp_path), "--device", "tpu", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --device 'tpu'") and err.count("\n") == 1
    assert not (tmp_path / "run").exists()


def test_compile_unavailable_is_a_clear_error_before_anything_is_written(synthetic_root, tmp_path, monkeypatch):
    import clvit.train.trainer

    monkeypatch.setattr(clvit.train.trainer, "_compile_supported", lambda: False)
    with pytest.raises(ClvitError, match="--compile: torch.compile does not support"):
        train(TrainConfig(**tiny(synthetic_root, tmp_path / "c", compile=True)))
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("CLVIT_TEST_COMPILE") != "1",
    reason="torch.compile of even the tiny model takes minutes on 2 shared cores "
    "(inductor builds C++); set CLVIT_TEST_COMPILE=1 to run it",
)
def test_compile_trains_a_tiny_model_on_the_cpu(synthetic_root, tmp_path):
    # asked for (CLVIT_TEST_COMPILE=1), a compile that fails is a failure, not a skip
    result = train(TrainConfig(**tiny(synthetic_root, tmp_path / "c", compile=True, max_steps=2)))
    assert read_meta(result.last).extra["step"] == 2
    # Compiling leaves the state_dict names alone: the checkpoint loads into a plain model.
    from clvit.checkpoint import load_model

    load_model(result.last)
