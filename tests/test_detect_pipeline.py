"""`clvit detect` as a pipeline (reader thread, model, writer thread): the same outputs as the
stages run one after the other, in input order whatever each stage's timing; errors in any
stage end the run with what was done written whole; the line it steers by is the one `follow`
and `sim` steer by (junctions, flooded masks)."""

from __future__ import annotations

import json
import random
import threading
import time

import cv2
import numpy as np
import pytest
from conftest import BrightPixels

from clvit import detect
from clvit.checkpoint import ModelMeta
from clvit.cli import main
from clvit.detect import InOrderWorker, read_ahead, run_detection
from clvit.errors import ClvitError
from clvit.inference import Predictor
from clvit.lines import LineParams
from clvit.navigation import NavigationFilter, steer

W, H = 200, 120


@pytest.fixture
def predictor():
    return Predictor.from_model(BrightPixels(), ModelMeta(model="bright", width=96, height=64))


def frame(x_top, x_bottom, branch=False):
    """A dark frame with a bright line from (x_top, 0) to (x_bottom, H-1); with `branch`, a
    longer (so stronger) line corner to corner across it."""
    image = np.full((H, W, 3), 25, np.uint8)
    cv2.line(image, (x_top, 0), (x_bottom, H - 1), (255, 255, 255), 4)
    if branch:
        cv2.line(image, (0, H - 1), (W - 1, 0), (255, 255, 255), 4)
    return image


def write_video(path, frames, fps=10.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for image in frames:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def records(out):
    return [json.loads(line) for line in (out / "lines.jsonl").read_text().splitlines()]


def no_stage_threads_left():
    return not [t for t in threading.enumerate() if t.name in ("clvit-read", "clvit-write")]


# --- the stages ------------------------------------------------------------------------


def test_read_ahead_keeps_order_and_raises_after_the_items_before_an_error():
    def items():
        for i in range(6):
            time.sleep(random.random() / 500)
            yield i
        raise ClvitError("broken at 6")

    got = []
    with pytest.raises(ClvitError, match="broken at 6"):
        for item in read_ahead(items(), depth=2):
            time.sleep(random.random() / 500)
            got.append(item)
    assert got == [0, 1, 2, 3, 4, 5]
    assert no_stage_threads_left()


def test_leaving_read_ahead_early_stops_its_thread_and_closes_the_source():
    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    ahead = read_ahead(endless(), depth=3)
    assert [next(ahead) for _ in range(4)] == [0, 1, 2, 3]
    ahead.close()
    assert closed.is_set() and no_stage_threads_left()


def test_in_order_worker_error_is_raised_by_the_next_put_and_by_close():
    done = []

    def work(items):
        for item in items:
            if item == 3:
                raise OSError(28, "No space left on device")
            done.append(item)

    worker = InOrderWorker(work, depth=2)
    with pytest.raises(OSError):
        for i in range(100):  # never blocks for good: items after the error are dropped
            worker.put(i)
            time.sleep(0.001)
    assert isinstance(worker.close(), OSError) and done == [0, 1, 2]
    assert no_stage_threads_left()


# --- outputs ---------------------------------------------------------------------------


def test_outputs_equal_the_stages_run_one_after_another(tmp_path, predictor, monkeypatch):
    """Each stage slowed at random, so the reader, the model and the writer run ahead of one
    another in every order; the records, masks and overlays are those of a plain loop."""
    images = [frame(60 + 6 * i, 140 - 4 * i) for i in range(10)]
    video = write_video(tmp_path / "dive.mp4", images)
    capture, decoded = cv2.VideoCapture(str(video)), []
    while (read := capture.read())[0]:
        decoded.append(cv2.cvtColor(read[1], cv2.COLOR_BGR2RGB))
    capture.release()
    line_params = LineParams(probability_threshold=predictor.meta.threshold)
    navigation, expected = NavigationFilter(), []
    for image in decoded:  # the reference: one stage after the other
        steering = steer(predictor.probability(image), line_params, navigation)
        overlay = detect.draw_overlay(image, steering.mask, steering.lines, steering.navigation, steering.followed)
        expected.append((steering, overlay))

    rng = random.Random(0)
    slow = predictor._run_logits
    monkeypatch.setattr(predictor, "_run_logits", lambda batch: (time.sleep(rng.random() / 100), slow(batch))[1])
    draw = detect.draw_overlay
    monkeypatch.setattr(detect, "draw_overlay", lambda *a: (time.sleep(rng.random() / 100), draw(*a))[1])
    summary = run_detection(video, predictor, tmp_path / "out", progress=False)

    rows = records(tmp_path / "out")
    assert summary.frames == len(rows) == len(decoded) == 10 and summary.fps > 0
    for i, (row, (steering, overlay)) in enumerate(zip(rows, expected, strict=True)):
        assert row["frame"] == i and row["timestamp"] == pytest.approx(i / 10)
        assert row["dominant"] == steering.lines.dominant.to_dict()
        assert row["followed"] == steering.followed.to_dict()
        assert row["heading_error_deg"] == round(steering.navigation.heading_error_deg, 2)
        mask = cv2.imread(str(tmp_path / "out" / row["mask"]), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(mask, steering.mask * 255)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert (tmp_path / "out" / row["overlay"]).read_bytes() == jpg.tobytes()
    capture = cv2.VideoCapture(summary.overlay_video)
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    capture.release()
    assert no_stage_threads_left()


def test_detect_follows_the_line_at_a_junction_not_the_stronger_branch(tmp_path, predictor):
    """A vertical line at x = 60 (heading 0, offset 60 - 100 = -40 px), then a longer line
    crossing it for 5 frames: the branch is the dominant line, but the followed one and the
    signal stay on the vertical line (steering by the dominant line turned to the branch,
    59 deg, after 3 frames)."""
    images = [frame(60, 60)] * 3 + [frame(60, 60, branch=True)] * 5
    run_detection(write_video(tmp_path / "j.mp4", images), predictor, tmp_path / "out", progress=False)
    rows = records(tmp_path / "out")
    branch_deg = np.degrees(np.arctan2(H - 1, -(W - 1))) % 180  # corner to corner: about 149 deg
    for row in rows[3:]:
        assert row["dominant"]["angle_deg"] == pytest.approx(branch_deg, abs=2.0)
        assert row["followed"]["angle_deg"] == pytest.approx(90.0, abs=2.0)
        assert abs(row["heading_error_deg"]) < 2.0 and row["lateral_offset_px"] == pytest.approx(-40, abs=2.0)


def test_a_flooded_mask_gives_no_line_and_the_signal_holds(tmp_path, predictor):
    """A frame more than MAX_MASK_SHARE bright (glare) has no line to steer by: no lines in its
    record, and the signal holds the previous frame's (a single missing frame is not lost)."""
    glare = frame(60, 60)
    glare[:, 100:] = 255  # half the frame
    images = [frame(60, 60)] * 2 + [glare]
    run_detection(write_video(tmp_path / "g.mp4", images), predictor, tmp_path / "out", progress=False)
    rows = records(tmp_path / "out")
    assert rows[2]["lines"] == [] and rows[2]["dominant"] is None and rows[2]["followed"] is None
    assert rows[2]["line_lost"] is False
    assert (rows[2]["heading_error_deg"], rows[2]["lateral_offset_px"]) == (
        rows[1]["heading_error_deg"],
        rows[1]["lateral_offset_px"],
    )


# --- errors and Ctrl-C -----------------------------------------------------------------


class BreaksAfter(detect.FrameSource):
    """A video source whose decoder fails after `n` frames."""

    kind, fps = "video", 10.0

    def __init__(self, n):
        self.n, self.total = n, n + 5

    def frames(self, every=1):
        for i in range(self.n):
            yield detect.Frame(i, frame(60 + 5 * i, 100), f"{i:06d}", "broken.mp4", i / 10)
        raise ClvitError("broken.mp4: corrupt data at frame 3")


def assert_whole(out, n):
    rows = records(out)  # every line a whole JSON object
    assert [r["frame"] for r in rows] == list(range(n))
    assert not list(out.glob(".*partial*"))
    capture = cv2.VideoCapture(str(out / "overlay.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    capture.release()
    assert no_stage_threads_left()


def test_a_decoder_error_is_one_error_line_after_the_frames_before_it(tmp_path, capsys, tiny_checkpoint, monkeypatch):
    monkeypatch.setattr(detect, "open_source", lambda input, topic=None: BreaksAfter(3))
    status = main(["detect", "broken.mp4", "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and err[-1] == "error: broken.mp4: corrupt data at frame 3"
    assert sum(line.startswith("error:") for line in err) == 1
    assert_whole(tmp_path / "out", 3)


def test_a_write_error_stops_the_run_with_the_frames_before_it(tmp_path, predictor, monkeypatch):
    real_write_image, calls = detect.write_image, []

    def write_image(path, image):
        calls.append(path)
        if len(calls) == 7:  # frame 3's mask
            raise ClvitError(f"{path}: disk full")
        real_write_image(path, image)

    monkeypatch.setattr(detect, "write_image", write_image)
    with pytest.raises(ClvitError, match="000003.png: disk full"):
        video = write_video(tmp_path / "v.mp4", [frame(60, 100)] * 8)
        run_detection(video, predictor, tmp_path / "out", progress=False)
    assert_whole(tmp_path / "out", 3)


def test_ctrl_c_keeps_the_frames_the_model_finished(tmp_path, predictor, monkeypatch):
    real, calls = predictor._run_logits, []

    def interrupted_at_the_fifth(batch):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(batch)

    monkeypatch.setattr(predictor, "_run_logits", interrupted_at_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        video = write_video(tmp_path / "v.mp4", [frame(60, 100)] * 8)
        run_detection(video, predictor, tmp_path / "out", progress=False)
    assert_whole(tmp_path / "out", 4)
