"""The weak-supervision loop under torchrun: 2 processes (gloo, CPU) train together, rank 0 alone
predicts, decides, writes the project and prints."""

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from conftest import TINY_CLVIT

from clvit.weak.project import Project

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.distributed
def test_weak_run_under_torchrun_decides_each_frame_once_and_prints_once(tmp_path):
    from clvit.data.synth import write_dataset

    write_dataset(tmp_path / "data", ["florida", "mexico", "spain"], per_site=6, size=(96, 64), seed=0, progress=False)
    project = Project.create(
        tmp_path / "proj",
        tmp_path / "data" / "mexico" / "images",
        seed_data=tmp_path / "data",
        seed_sites=["florida", "spain"],
        size=(96, 64),
        model_kwargs=TINY_CLVIT,
    )
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            "-m",
            "clvit",
            "weak",
            "run",
            str(project.root),
            "--oracle",
            str(tmp_path / "data" / "mexico"),
            "--phases",
            "1",
            "--epochs",
            "1",
            "--batch",
            "4",
            "--json",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    status = json.loads(proc.stdout)["status"]  # one JSON document: printed by rank 0 alone
    assert status["frames"] == 6 and status["remaining"] == 0 and status["current_phase"] == 1
    # each frame predicted once and decided once (not once per process)
    assert sorted(p.frame_id for p in project.predictions(1)) == [f.id for f in project.frames()]
    verdicts = Counter(d.frame_id for d in project.decisions() if d.action in ("accept", "reject"))
    assert sorted(verdicts) == [f.id for f in project.frames()] and set(verdicts.values()) == {1}
    hand = [d.frame_id for d in project.decisions() if d.action == "hand_label"]
    assert len(hand) == len(set(hand)) == status["hand_labels"]
    assert len(project.phases()) == 1 and project.phases()[0]["info"]["seed_samples"] == 12
