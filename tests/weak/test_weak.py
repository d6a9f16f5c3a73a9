"""The labelling project and the weak-supervision loop.

State tests (no training): decisions, undo, hand labels, per-phase numbers checked by hand,
two processes writing at once. Loop tests (a tiny CL-ViT on a rendered pool): every frame ends
labelled, hand labels within budget, phase 2 beats phase 1 on the new site; a predict that
crashes half-way and a train killed with SIGKILL both carry on without lost or doubled rows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from conftest import TINY_CLVIT

from clvit.cli import main
from clvit.errors import ClvitError
from clvit.io import read_image, read_mask, write_image
from clvit.weak import confidence, expert, export, phases, report
from clvit.weak.expert import ExpertPolicy
from clvit.weak.project import Project

W, H = 96, 64


def _pool(folder, n):
    for i in range(n):
        write_image(folder / f"f{i:02d}.png", np.full((H, W, 3), i % 256, np.uint8))
    return folder


def _line_mask(row):
    mask = np.zeros((H, W), np.uint8)
    mask[row : row + 3] = 1
    return mask


@pytest.fixture()
def project(tmp_path):
    return Project.create(tmp_path / "proj", _pool(tmp_path / "pool", 10), size=(W, H))


# -------------------------------------------------------------------- state
def test_create_copies_frames_and_refuses_a_second_time(tmp_path, project):
    assert project.status_counts() == {
        "unlabelled": 10,
        "predicted": 0,
        "accepted": 0,
        "rejected": 0,
        "hand_labelled": 0,
        "total": 10,
    }
    f = project.frame("f03")
    assert f.image == "frames/f03.png" and project.image_path(f).is_file()
    assert project.config["site"] == "pool" and project.size == (W, H)
    with pytest.raises(ClvitError, match="already a labelling project"):
        Project.create(tmp_path / "proj", tmp_path / "pool")


def test_init_from_video_keeps_every_kth_frame(tmp_path):
    import cv2

    video = tmp_path / "dive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(9):
        writer.write(np.full((H, W, 3), 20 * i, np.uint8))
    writer.release()
    project = Project.create(tmp_path / "proj", video, every=4)
    assert [f.name for f in project.frames()] == ["dive_000000", "dive_000004", "dive_000008"]


def test_decide_undo_and_hand_label(project):
    f = project.frame("f00")
    with pytest.raises(ClvitError, match="no prediction"):
        project.decide(f.id, "accept", by="ann")
    project.record_prediction(f, 1, "m", _line_mask(10), 0.8, {"angle_deg": 0})
    assert project.frame(f.id).status == "predicted" and project.frame(f.id).phase == 1
    assert read_mask(project.prediction_mask_path(f)).sum() == 3 * W
    project.decide(f.id, "reject", by="ann")
    label = project.save_hand_label(f.id, _line_mask(30), by="bob", geometry={"points": [[0, 31], [95, 31]]})
    assert label.status == "hand_labelled" and label.label_source == "polyline"
    assert read_mask(project.label_mask_path(label))[31].all()
    # ann's reject is not the last change to f00: undoing it would drop bob's label.
    with pytest.raises(ClvitError, match="changed by bob"):
        project.undo(by="ann")
    assert project.undo(by="ann", frame_id=f.id).status == "rejected"  # bob's label undone
    assert project.undo(by="ann").status == "predicted"  # then ann's reject
    assert project.undo(by="ann") is None
    assert [d.undone_by for d in project.decisions()] == ["ann", "ann"]
    # A prediction in a later phase does not overwrite an accepted label.
    project.decide(f.id, "accept", by="ann")
    project.record_prediction(f, 2, "m", _line_mask(40), 0.1)
    assert project.frame(f.id).status == "accepted" and project.frame(f.id).phase == 1
    assert read_mask(project.label_mask_path(f))[10].all()


def test_frames_order_and_filters(project):
    for name, score in [("f01", 0.2), ("f02", 0.9), ("f03", 0.5)]:
        project.record_prediction(project.frame(name), 1, "m", _line_mask(5), score)
    assert [f.name for f in project.frames(status="predicted", order="score_desc")] == ["f02", "f03", "f01"]
    assert [f.name for f in project.frames(order="score_asc")][:3] == ["f01", "f03", "f02"]
    assert len(project.frames(status=("unlabelled", "predicted"))) == 10
    with pytest.raises(ClvitError, match="status 'done'"):
        project.frames(status="done")


def _two_phases(project):
    """Phase 1 predicts all 10 frames: 2 accepted, 8 rejected, 3 of those drawn by hand.
    Phase 2 predicts the 5 left: 3 accepted (one by confidence), 2 rejected, both drawn."""
    frames = project.frames()
    for f in frames:
        project.record_prediction(f, 1, "models/phase1/last.safetensors", _line_mask(5), 0.5)
    for f in frames[:2]:
        project.decide(f.id, "accept", by="ann")
    for f in frames[2:]:
        project.decide(f.id, "reject", by="ann")
    for f in frames[2:5]:
        project.save_hand_label(f.id, _line_mask(20), by="ann")
    for f in frames[5:]:
        project.record_prediction(f, 2, "models/phase2/last.safetensors", _line_mask(6), 0.7)
    project.decide(frames[5].id, "accept", by="auto:confidence", detail={"expert_verdict": "reject"})
    project.decide(frames[6].id, "accept", by="ann")
    project.decide(frames[7].id, "accept", by="ann")
    for f in frames[8:]:
        project.decide(f.id, "reject", by="ann")
        project.save_hand_label(f.id, _line_mask(30), by="ann", source="cvat")


def test_status_numbers_by_hand(project, capsys):
    _two_phases(project)
    status = report.project_status(project)
    assert status["counts"] == {
        "unlabelled": 0,
        "predicted": 0,
        "accepted": 5,
        "rejected": 0,
        "hand_labelled": 5,
        "total": 10,
    }
    p1, p2 = status["phases"]
    assert (p1["predicted"], p1["accepted"], p1["rejected"], p1["hand_labelled"]) == (10, 2, 8, 3)
    assert (p1["labelled"], p1["remaining"], p1["good_share"], p1["hand_share"]) == (5, 5, 0.2, 0.6)
    assert (p2["predicted"], p2["accepted"], p2["rejected"], p2["hand_labelled"]) == (5, 3, 2, 2)
    assert (p2["labelled"], p2["remaining"], p2["good_share"], p2["hand_share"]) == (10, 0, 0.3, 0.5)
    assert (p2["decided_by_expert"], p2["decided_automatically"]) == (4, 1)
    assert status["hand_share"] == 0.5 and status["remaining"] == 0
    assert status["decisions"]["expert"] == 14 and status["decisions"]["automatic"] == 1
    assert status["decisions"]["automatic_wrong"] == 1 and status["decisions"]["spared_share"] == 1 / 15
    assert main(["weak", "status", str(project.root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["phases"] == status["phases"]


def test_export_writes_layout_and_origins(project, tmp_path):
    _two_phases(project)
    project.undo(by="ann", frame_id=project.frame("f09").id)  # f09 back to rejected: not exported
    result = export.export_dataset(project, tmp_path / "out")
    site = tmp_path / "out" / "pool"
    assert result["frames"] == 9 and result["weak"] == 5 and result["hand"] == 4
    records = {r["name"]: r for r in map(json.loads, (site / "labels.jsonl").read_text().splitlines())}
    assert sorted(records) == [f"f{i:02d}" for i in range(9)]
    assert records["f00"]["origin"] == "weak" and records["f00"]["phase"] == 1
    assert records["f00"]["source"] == "models/phase1/last.safetensors"
    assert records["f02"]["origin"] == "hand" and records["f02"]["source"] == "polyline"
    assert records["f08"]["origin"] == "import" and records["f08"]["source"] == "cvat"
    assert read_mask(site / "masks" / "f08.png")[30].all() and (site / "images" / "f08.png").is_file()
    # Undo one more label and export again: its files go, the index follows.
    project.undo(by="ann", frame_id=project.frame("f08").id)
    assert export.export_dataset(project, tmp_path / "out")["frames"] == 8
    assert not (site / "masks" / "f08.png").exists()


def test_bad_input_is_one_error_line(tmp_path, capsys):
    assert main(["weak", "status", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a labelling project" in err and err.count("\n") == 1
    assert main(["weak", "init", str(tmp_path / "p"), "--pool", str(tmp_path / "missing")]) == 2
    assert "no such folder or video" in capsys.readouterr().err


_WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from clvit.weak.project import Project
    project = Project.open(sys.argv[1])
    me, frames = sys.argv[2], project.frames()
    for i in range(60):
        f = frames[i % len(frames)]
        if i % 3 == 2:
            project.save_hand_label(f.id, np.eye(64, 96, dtype=np.uint8), by=me)
        else:
            project.decide(f.id, "accept" if i % 2 else "reject", by=me)
""")


def test_two_processes_write_at_once(project):
    for f in project.frames():
        project.record_prediction(f, 1, "m", _line_mask(5), 0.5)
    writers = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(project.root), name], stderr=subprocess.PIPE)
        for name in ("tab1", "tab2")
    ]
    for w in writers:
        assert w.wait(timeout=120) == 0, w.stderr.read().decode()
    db = sqlite3.connect(project.root / "project.db")
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    by = dict(db.execute("SELECT by, COUNT(*) FROM decisions GROUP BY by").fetchall())
    assert by == {"tab1": 60, "tab2": 60}
    # Every hand label row points to a complete mask file.
    for f in project.frames(status="hand_labelled"):
        assert read_mask(project.label_mask_path(f)).sum() == 64


def test_wilson_bound_and_calibrated_thresholds():
    # 0 wrong of n: the bound is z^2 / (n + z^2); it passes 5 % from n = 52 on
    assert confidence.wilson_upper(0, 52) <= 0.05 < confidence.wilson_upper(0, 51)
    assert confidence.wilson_upper(3, 10) == pytest.approx(0.5583, abs=1e-4)
    verdicts = [(0.9, True)] * 60 + [(0.5, True)] * 5 + [(0.5, False)] * 5 + [(0.1, False)] * 60
    # >= 0.9: 60 right; adding the 0.5s brings 5 wrong of 70. < (0.1 + 0.5) / 2: 60 right.
    assert confidence.calibrate_thresholds(verdicts, 0.05) == (0.9, 0.3)
    few = [(0.9, True)] * 20 + [(0.1, False)] * 20
    assert confidence.calibrate_thresholds(few, 0.05) == (None, None)  # 20 lucky verdicts prove little
    assert confidence.calibrate_thresholds(few, 0.15) == (0.9, 0.5)


def _scored_pool(tmp_path, groups):
    """A project with one phase-1 prediction per frame and a ground-truth folder: per group
    (count, score, right) - right predictions equal the truth, wrong ones miss it."""
    n = sum(g[0] for g in groups)
    project = Project.create(tmp_path / "proj", _pool(tmp_path / "pool", n), size=(W, H))
    gt = tmp_path / "gt"
    frames = iter(project.frames())
    for count, score, right in groups:
        for _ in range(count):
            f = next(frames)
            write_image(gt / f"{f.name}.png", _line_mask(20) * 255)
            project.record_prediction(f, 1, "m", _line_mask(20 if right else 40), score)
    return project, gt


def test_sort_with_auto_error_spot_checks_then_decides_clear_cases(tmp_path):
    project, gt = _scored_pool(tmp_path, [(80, 0.9, True), (20, 0.5, True), (20, 0.5, False), (80, 0.1, False)])
    result = expert.sort_predictions(project, gt, ExpertPolicy(auto_error=0.15, check_share=0.5))
    assert result["spot_checked"] == 100 and result["judged"] == 200
    assert (result["auto_accept"], result["auto_reject"]) == (0.9, 0.3)
    # every 0.9 and 0.1 frame outside the spot check is decided without a look, none wrongly
    auto = result["auto_accepted"] + result["auto_rejected"]
    assert result["auto_wrong"] == 0 and result["expert_decisions"] == 200 - auto
    automatic = [f for f in project.frames() if f.decided_by == "auto:confidence"]
    assert len(automatic) == auto and all(f.score in (0.9, 0.1) for f in automatic)
    assert result["accepted"] == 100 and result["label_iou_accepted"] == 1.0
    assert project.status_counts()["predicted"] == 0


def test_cli_sort_annotate_export(tmp_path, capsys):
    project, gt = _scored_pool(tmp_path, [(3, 0.9, True), (3, 0.2, False)])
    root = str(project.root)

    def run(*args):
        assert main(["weak", *args, "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    sort = run("sort", root, "--oracle", str(gt))
    assert (sort["judged"], sort["accepted"], sort["rejected"], sort["expert_decisions"]) == (6, 3, 3, 6)
    annotate = run("annotate", root, "--oracle", str(gt), "--budget", "2")
    assert (annotate["hand_labelled"], annotate["rejected_left"]) == (2, 1)
    assert project.frame(annotate["frames"][0]).label_source == "oracle"
    exported = run("export", root, str(tmp_path / "out"))
    assert (exported["frames"], exported["weak"], exported["hand"], exported["unlabelled"]) == (5, 3, 2, 1)
    assert main(["weak", "sort", root, "--oracle", str(gt), "--auto-error", "0.7"]) == 2
    assert "--auto-error 0.7" in capsys.readouterr().err


def test_confidence_tradeoff_on_expert_verdicts(tmp_path):
    project, gt = _scored_pool(tmp_path, [(100, 0.9, True), (10, 0.5, True), (10, 0.5, False), (100, 0.1, False)])
    expert.sort_predictions(project, gt)  # the expert judges all 220
    (t,) = expert.confidence_tradeoff(project, max_errors=[0.15])
    # a spot check of 55 fixes both thresholds; of the other 165, the ~150 clear ones are spared
    # (165 minus the ~15 mid-band frames not in the check); a check that happens to hold few
    # wrong mid-band frames lets some of them through, so a little error remains
    assert t["judged"] == 220 and t["phases"][0]["phase"] == 1
    assert 145 <= t["spared"] <= 165 and t["error"] < 0.05, t


def _line(x1, y1, x2, y2, votes):
    return {"x1": x1, "y1": y1, "x2": x2, "y2": y2, "votes": votes}


def test_line_coverage_by_hand():
    # pixel centres run 0..95 across a 96 px frame: a horizontal line's chord is 95 px long
    assert confidence.line_coverage(_line(0, 30, 47.5, 30, 1), W, H) == pytest.approx(0.5)
    assert confidence.line_coverage(_line(20, 30, 30, 30, 1), W, H) == pytest.approx(10 / 95)
    # the diagonal corner to corner: the whole chord
    assert confidence.line_coverage(_line(0, 0, W - 1, H - 1, 1), W, H) == pytest.approx(1.0)
    assert confidence.line_coverage(_line(5, 5, 5, 5, 1), W, H) == 0.0


def test_score_prefers_crisp_straight_whole_lines():
    crisp = np.zeros((H, W), np.float32)
    crisp[30:33] = 0.95
    mass = crisp[crisp > 0.5].sum()
    whole = _line(0, 31, W - 1, 31, mass)
    assert confidence.prediction_score(crisp, whole) == pytest.approx(1.0)
    # only half its way across the frame found: coverage 0.5 -> score 0.5 ** (1/3)
    assert confidence.prediction_score(crisp, _line(0, 31, 47.5, 31, mass)) == pytest.approx(0.5 ** (1 / 3))
    # half the mass off the line: support 0.5
    assert confidence.prediction_score(crisp, _line(0, 31, W - 1, 31, mass / 2)) == pytest.approx(0.5 ** (1 / 3))
    smear = np.zeros((H, W), np.float32)
    smear[20:44] = 0.55
    assert confidence.prediction_score(smear, whole) == 0.0  # nothing >= 0.75: no stability
    assert confidence.prediction_score(crisp, None) == 0.0  # no line explains it
    assert confidence.prediction_score(np.zeros((H, W)), whole) == 0.0


def test_verdict_auc_by_hand():
    # accepted 0.9, 0.5; rejected 0.5, 0.1: pairs (0.9>0.5, 0.9>0.1, 0.5=0.5, 0.5>0.1) -> 3.5 / 4
    assert confidence.verdict_auc([(0.9, True), (0.5, True), (0.5, False), (0.1, False)]) == 0.875
    assert confidence.verdict_auc([(0.9, True)]) is None


def test_spearman_by_hand():
    assert confidence.spearman([1, 2, 3, 4], [10, 20, 40, 30]) == pytest.approx(0.8)
    assert confidence.spearman([1, 1, 1], [1, 2, 3]) is None


# -------------------------------------------------------------------- the loop (trains a tiny model)
EPOCHS, BATCH = 6, 4  # 36 steps for phase 1: past the warm-up, so it learns something (30 were too few)
LOOP_EPOCHS = 20  # phase 2 of the loop: 6 left its model in the noise of a half-trained one


@pytest.fixture(scope="module")
def site_data(tmp_path_factory):
    from clvit.data.synth import write_dataset

    root = tmp_path_factory.mktemp("weakdata")
    write_dataset(root, ["florida", "mexico", "spain"], per_site=12, size=(W, H), seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def phase1(site_data, tmp_path_factory):
    """A project over mexico, seeded with florida + spain, phase 1 trained."""
    project = Project.create(
        tmp_path_factory.mktemp("weak") / "proj",
        site_data / "mexico" / "images",
        seed_data=site_data,
        seed_sites=["florida", "spain"],
        size=(W, H),
        model_kwargs=TINY_CLVIT,
    )
    result = phases.train_phase(project, epochs=EPOCHS, batch=BATCH, progress=False)
    assert (result["phase"], result["seed_samples"], result["weak_samples"], result["hand_samples"]) == (1, 24, 0, 0)
    return project.root


def _copy(root, tmp_path):
    shutil.copytree(root, tmp_path / "proj")
    return Project.open(tmp_path / "proj")


def _pooled_iou(project, phase, frames, labels):
    """IoU of phase `phase`'s model over `frames` (intersections and unions summed), against `labels`."""
    from clvit.inference import Predictor

    predictor = Predictor.from_weights(project.checkpoint(phase), threads=1)
    probs = predictor.probabilities([read_image(project.image_path(f)) for f in frames])
    inter = union = 0
    for prob, label in zip(probs, labels, strict=True):
        pred, true = prob > predictor.meta.threshold, read_mask(label) > 0
        inter, union = inter + (pred & true).sum(), union + (pred | true).sum()
    return inter / union


def test_loop_labels_everything_within_budget_and_learns_the_hand_labels(phase1, site_data, tmp_path):
    project = _copy(phase1, tmp_path)
    result = phases.run_loop(
        project,
        site_data / "mexico",
        phases=2,
        policy=ExpertPolicy(budget_per_phase=3),
        progress=False,
        epochs=LOOP_EPOCHS,
        batch=BATCH,
    )
    status = result["status"]
    assert status["counts"]["accepted"] + status["counts"]["hand_labelled"] == 12 and status["remaining"] == 0
    p1, p2 = status["phases"]
    assert p1["predicted"] == 12 and p1["hand_labelled"] == 3  # the budget, no more
    assert p2["predicted"] == 12 - p1["labelled"]
    # the last phase labels what is left by hand, and nothing else
    assert p2["hand_labelled"] == p2["rejected"] == p2["predicted"] - p2["accepted"]
    assert p1["iou"] > 0.05 and p2["iou"] > 0.05
    # phase 2 learnt from the expert: the frames hand-labelled in phase 1, phase 1's model's
    # worst, are traced far better by the model trained on their labels (measured 0.02-0.10 ->
    # 0.24-0.26 over three data seeds). Not asserted: that IoU over the whole pool rises by a
    # margin; at this size that is within what the CPU's float rounding moves (0.300 -> 0.281 on
    # an AMD EPYC, a rise on the Xeons), so it is measured in BENCHMARKS.md instead.
    taught = project.frames(status="hand_labelled", phase=1)
    labels = [project.label_mask_path(f) for f in taught]
    before, after = _pooled_iou(project, 1, taught, labels), _pooled_iou(project, 2, taught, labels)
    assert after > before + 0.1, (before, after)
    info = project.phases()[1]["info"]
    assert info["init_weights"] == "models/phase1/last.safetensors"
    assert info["hand_samples"] == 3 and info["weak_samples"] == p1["accepted"] and info["seed_samples"] == 24
    # the hand labels are the worst predictions of phase 1 (lowest IoU)
    ious = {d.frame_id: d.detail["iou"] for d in project.decisions() if d.action != "hand_label" and d.phase == 1}
    drawn = [f.id for f in project.frames(status="hand_labelled", phase=1)]
    assert max(ious[i] for i in drawn) <= min(v for i, v in ious.items() if i not in drawn)
    # run again: nothing left to do, nothing changes
    again = phases.run_loop(
        project,
        site_data / "mexico",
        phases=2,
        policy=ExpertPolicy(budget_per_phase=3),
        progress=False,
        epochs=LOOP_EPOCHS,
        batch=BATCH,
    )
    assert again["status"]["phases"] == status["phases"]


def test_predict_crash_then_resume(phase1, tmp_path, monkeypatch):
    project = _copy(phase1, tmp_path)
    calls = {"n": 0}
    real = Project.record_prediction

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:
            raise RuntimeError("killed")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Project, "record_prediction", flaky)
    with pytest.raises(RuntimeError, match="killed"):
        phases.predict_phase(project, progress=False)
    monkeypatch.undo()
    assert len(project.predictions(1)) == 5 and project.status_counts()["predicted"] == 5
    result = phases.predict_phase(project, progress=False)
    assert (result["predicted"], result["skipped"]) == (7, 5)
    rows = project.predictions(1)
    assert sorted(p.frame_id for p in rows) == [f.id for f in project.frames()]  # each frame once
    assert all(project.path(p.mask).is_file() for p in rows)


def test_train_killed_then_resumed(site_data, tmp_path):
    project = Project.create(
        tmp_path / "proj",
        site_data / "mexico" / "images",
        seed_data=site_data,
        seed_sites=["florida", "spain"],
        size=(W, H),
        model_kwargs=TINY_CLVIT,
    )
    project.set_config(seed_every=2)  # 12 seed frames: 3 steps an epoch
    state = project.model_dir(1) / "state.safetensors"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(
        [sys.executable, "-m", "clvit", "weak", "train", str(project.root), "--epochs", "3", "--batch", str(BATCH)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while not state.is_file() and time.time() < deadline and child.poll() is None:
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)  # right after its first epoch's save, mid-run
    child.wait()
    assert state.is_file() and project.current_phase == 0
    result = phases.train_phase(project, epochs=3, batch=BATCH, progress=False)
    assert result["phase"] == 1 and result["seed_samples"] == 12 and project.current_phase == 1
    history = project.phases()[0]["info"]["history"]
    assert [h["epoch"] for h in history] == [1, 2, 3] and history[-1]["step"] == 9


def test_thin_line_expert_accepts_by_tolerance_f1(tmp_path):
    """A 1 px line predicted 1 px off: IoU 0 (rejected at --accept-iou 0.5), but every predicted
    pixel is within 2 px of the truth and the other way round, so tolerance F1 is 1 (accepted at
    --accept-tolerance-f1 0.8). A prediction 10 px off is rejected by both rules."""
    project = Project.create(tmp_path / "proj", _pool(tmp_path / "pool", 2), size=(W, H))
    gt = tmp_path / "gt"
    near, far = project.frames()
    true = np.zeros((H, W), np.uint8)
    true[30] = 1
    for frame, row in ((near, 31), (far, 40)):
        write_image(gt / f"{frame.name}.png", true * 255)
        pred = np.zeros((H, W), np.uint8)
        pred[row] = 1
        project.record_prediction(frame, 1, "m", pred, 0.5)
    by_iou = expert.sort_predictions(_copy(project.root, tmp_path / "a"), gt, ExpertPolicy())
    assert (by_iou["accepted"], by_iou["rejected"]) == (0, 2)
    result = expert.sort_predictions(project, gt, ExpertPolicy(accept_tolerance_f1=0.8))
    assert (result["accepted"], result["rejected"], result["accept_tolerance_f1"]) == (1, 1, 0.8)
    assert project.frame(near.name).status == "accepted" and project.frame(far.name).status == "rejected"
    detail = project.decisions(near.id)[-1].detail
    assert (detail["iou"], detail["tolerance_f1"]) == (0.0, 1.0)
    with pytest.raises(ClvitError, match="--accept-tolerance-f1 1.5"):
        ExpertPolicy(accept_tolerance_f1=1.5)


def test_seen_truth_expert_accepts_a_line_traced_on_into_the_dark(tmp_path):
    """With masks/ marking only the seen half of a rope and ropes/ the whole of it, a prediction of
    the whole rope is judged as a person would: recall against the seen half (1), precision
    against the rope (1), so tolerance F1 1 and accepted; against masks/ alone its precision
    would be about 0.5 (F1 about 0.67, rejected at 0.8). A prediction beside the rope is still
    rejected. On a frame with nothing seen nothing had to be found: an empty prediction is
    accepted, and so is one on the rope (precision 1), but not one half beside it (precision 1/2,
    recall 1: F1 2/3)."""
    project = Project.create(tmp_path / "proj", _pool(tmp_path / "pool", 5), size=(W, H))
    site = tmp_path / "site"
    whole, beside, dark, dark_on_rope, dark_beside = project.frames()
    rope = np.zeros((H, W), np.uint8)
    rope[30] = 1
    seen = rope.copy()
    seen[30, W // 2 :] = 0
    cases = [(whole, 30, seen), (beside, 40, seen), (dark, None, 0 * seen), (dark_on_rope, 30, 0 * seen)]
    for frame, pred_row, seen_mask in cases + [(dark_beside, 40, 0 * seen)]:
        write_image(site / "masks" / f"{frame.name}.png", seen_mask * 255)
        write_image(site / "ropes" / f"{frame.name}.png", rope * 255)
        pred = np.zeros((H, W), np.uint8)
        if pred_row is not None:
            pred[pred_row] = 1
        if frame is dark_beside:
            pred[30] = 1
        project.record_prediction(frame, 1, "m", pred, 0.5)
    result = expert.sort_predictions(project, site, ExpertPolicy(accept_tolerance_f1=0.8))
    assert (result["accepted"], result["rejected"]) == (3, 2)
    assert [project.frame(f.name).status for f in (whole, dark, dark_on_rope)] == ["accepted"] * 3
    assert project.decisions(whole.id)[-1].detail["tolerance_f1"] == 1.0
    assert project.decisions(dark_beside.id)[-1].detail["tolerance_f1"] == pytest.approx(2 / 3, abs=1e-4)
    # without the rope the same prediction is held to the seen half: precision 50/96 within 2 px,
    # recall 1 - also when the masks are a plain folder that a ropes/ folder merely lies beside
    held_to_the_seen_half = pytest.approx(2 * (50 / 96) / (1 + 50 / 96))
    plain = tmp_path / "plain"
    shutil.copytree(site / "masks", plain / "gt")
    shutil.copytree(site / "ropes", plain / "ropes")
    assert expert.prediction_agreement(project, whole, plain / "gt")[1] == held_to_the_seen_half
    assert expert.prediction_agreement(project, whole, site / "masks")[1] == 1.0
    (site / "ropes" / f"{whole.name}.png").unlink()
    assert expert.prediction_agreement(project, whole, site / "masks")[1] == held_to_the_seen_half
