"""`clvit detect` run twice into one folder, and folders whose images share a name: lines.jsonl
is replaced, never appended, and no frame's outputs overwrite another's."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from conftest import BrightPixels

from clvit.checkpoint import ModelMeta
from clvit.detect import run_detection
from clvit.errors import ClvitError
from clvit.inference import Predictor

W, H = 200, 120


@pytest.fixture
def predictor():
    return Predictor.from_model(BrightPixels(), ModelMeta(model="bright", width=96, height=64))


def write_frame(path, x_px):
    """A dark frame with a bright vertical line at x = x_px: offset x_px - W/2."""
    image = np.full((H, W, 3), 25, np.uint8)
    cv2.line(image, (x_px, 0), (x_px, H - 1), (255, 255, 255), 4)
    assert cv2.imwrite(str(path), image)


def records(out):
    return [json.loads(line) for line in (out / "lines.jsonl").read_text().splitlines()]


def test_a_rerun_replaces_lines_jsonl(tmp_path, predictor):
    folder, out = tmp_path / "frames", tmp_path / "out"
    folder.mkdir()
    for i, x in enumerate((60, 100, 140)):
        write_frame(folder / f"f{i}.png", x)
    run_detection(folder, predictor, out, progress=False)
    first = records(out)
    assert [r["frame"] for r in first] == [0, 1, 2]
    with pytest.raises(ClvitError, match="--overwrite"):  # an earlier run is never erased by accident
        run_detection(folder, predictor, out, progress=False)
    assert records(out) == first
    run_detection(folder, predictor, out, progress=False, overwrite=True)
    assert [r["frame"] for r in records(out)] == [0, 1, 2]  # 3 records, not 6
    (folder / "f2.png").unlink()
    summary = run_detection(folder, predictor, out, progress=False, overwrite=True)
    again = records(out)
    assert summary.frames == 2 and [r["source"] for r in again] == [r["source"] for r in first[:2]]


def test_images_sharing_a_name_keep_their_own_outputs(tmp_path, predictor):
    """a.jpg, a.png and a_png.bmp would all be 'a' or 'a_png': each gets its own mask, overlay
    and record, and each mask holds its own frame's line."""
    folder, out = tmp_path / "frames", tmp_path / "out"
    folder.mkdir()
    lines_x = {"a.jpg": 40, "a.png": 100, "a_png.bmp": 160}
    for name, x in lines_x.items():
        write_frame(folder / name, x)
    started = time.perf_counter()
    summary = run_detection(folder, predictor, out, progress=False)
    wall_ms = (time.perf_counter() - started) * 1000
    rows = records(out)
    assert summary.frames == 3 and len(rows) == 3
    assert len({r["mask"] for r in rows}) == 3 and len({r["overlay"] for r in rows}) == 3
    assert len(list((out / "masks").iterdir())) == 3 and len(list((out / "overlays").iterdir())) == 3
    for row in rows:
        x = lines_x[row["source"].rsplit("/", 1)[-1]]
        assert row["dominant"]["offset_px"] == pytest.approx(x - W / 2, abs=2.0), row
        mask = cv2.imread(str(out / row["mask"]), cv2.IMREAD_GRAYSCALE)
        columns = np.flatnonzero(mask.any(axis=0))
        assert abs(columns.mean() - x) < 2.0, row["mask"]
        # the model's time per frame is a real duration, within the run's own wall time
        assert 0 < row["latency_ms"] and row["latency_ms"] + row["postprocess_ms"] < wall_ms
    assert sum(r["latency_ms"] for r in rows) < wall_ms
    assert summary.mean_latency_ms == pytest.approx(np.mean([r["latency_ms"] for r in rows]), abs=0.01)
