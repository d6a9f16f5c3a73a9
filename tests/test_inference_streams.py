"""Several frames in the model at once (`Predictor.probabilities_stream`, OpenVINO streams): the
same maps as one frame at a time, in input order, with N frames really in flight, and `clvit
detect --streams 2` writing the same lines.jsonl as `--streams 1`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import BrightPixels

pytest.importorskip("openvino")

from clvit.checkpoint import ModelMeta  # noqa: E402
from clvit.cli import main  # noqa: E402
from clvit.errors import ClvitError  # noqa: E402
from clvit.inference import Predictor, default_streams  # noqa: E402
from clvit.openvino_ir import export_openvino  # noqa: E402

W, H = 200, 120


@pytest.fixture(scope="module")
def bright_ir(tmp_path_factory):
    path = tmp_path_factory.mktemp("ir") / "bright.xml"
    return export_openvino(BrightPixels(), path, size=(96, 64), meta=ModelMeta(model="bright", width=96, height=64))


def frame(x_top, x_bottom, size=(W, H)):
    """A dark frame with a bright line from (x_top, 0) to (x_bottom, bottom)."""
    image = np.full((size[1], size[0], 3), 25, np.uint8)
    cv2.line(image, (x_top, 0), (x_bottom, size[1] - 1), (255, 255, 255), 4)
    return image


def test_stream_yields_the_maps_of_one_at_a_time_in_input_order(bright_ir):
    """Frames of different sizes and lines, so a map handed back for the wrong frame differs in
    shape or content; the reference is `probability` on a 1-request model, frame by frame."""
    sizes = [(W, H), (160, 90), (W, H), (120, 120), (W, H), (96, 64), (W, H)]
    frames = [frame(20 + 25 * i, 180 - 20 * i, size) for i, size in enumerate(sizes)]
    one = Predictor.from_weights(bright_ir, threads=2, precision="fp32")
    expected = [one.probability(f) for f in frames]
    for streams in (2, 3):
        predictor = Predictor.from_weights(bright_ir, threads=2, precision="fp32", streams=streams)
        got = list(predictor.probabilities_stream(enumerate(frames), lambda item: item[1]))
        assert [i for (i, _), _ in got] == list(range(len(frames)))
        for (_, probability), want in zip(got, expected, strict=True):
            assert probability.shape == want.shape and np.array_equal(probability, want)
    assert len({float(p.sum()) for p in expected}) == len(frames)  # the frames' maps all differ


def test_stream_keeps_n_frames_in_flight_and_stops_cleanly_when_left_early(bright_ir):
    """With 2 streams the first map comes back only after frames 0 and 1 were started and
    frame 2 prepared; with 1, right after frame 0. Leaving the loop early waits for what is in flight,
    and the predictor runs on afterwards."""
    frames = [frame(40 + 10 * i, 120) for i in range(6)]
    for streams, taken_at_first in ((1, 1), (2, 3)):
        taken = []

        def items(taken):
            for i, image in enumerate(frames):
                taken.append(i)
                yield image

        predictor = Predictor.from_weights(bright_ir, threads=2, precision="fp32", streams=streams)
        stream = predictor.probabilities_stream(items(taken))
        first_image, first = next(stream)
        assert len(taken) == taken_at_first and first_image is frames[0]
        assert predictor.last_latency_ms > 0
        stream.close()
        assert np.array_equal(predictor.probability(frames[0]), first)


def test_streams_need_openvino_and_default_to_two_there():
    model = BrightPixels()
    with pytest.raises(ClvitError, match="openvino"):
        Predictor.from_weights("w.safetensors", runtime="onnx", streams=2)
    with pytest.raises(ClvitError, match="streams 0"):
        Predictor.from_weights("w.xml", streams=0)
    assert Predictor.from_model(model, ModelMeta(model="bright")).streams == 1
    assert [default_streams(r, t) for r, t in (("openvino", None), ("openvino", 2), ("openvino", 1))] == [2, 2, 1]
    assert default_streams("torch", None) == default_streams("onnx", 2) == 1


def test_detect_with_two_streams_writes_the_lines_of_one(bright_ir, tmp_path):
    """The same lines.jsonl, latency fields aside, and the same masks, from `--streams 1` and
    `--streams 2` on a small rendered video."""
    path = tmp_path / "dive.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (W, H))
    for i in range(12):
        writer.write(frame(30 + 12 * i, 170 - 9 * i))
    writer.release()
    rows = {}
    for streams in (1, 2):
        out = tmp_path / f"out{streams}"
        args = ["detect", str(path), "--weights", str(bright_ir), "--out", str(out), "--streams", str(streams)]
        assert main([*args, "--precision", "fp32", "--threads", "2", "--json"]) == 0
        rows[streams] = [json.loads(line) for line in (out / "lines.jsonl").read_text().splitlines()]
        for row in rows[streams]:
            del row["latency_ms"], row["postprocess_ms"]
    assert len(rows[2]) == 12 and [r["frame"] for r in rows[2]] == list(range(12))
    assert rows[2] == rows[1] and all(r["dominant"] is not None for r in rows[1])
    for row in rows[1]:
        assert (tmp_path / "out1" / row["mask"]).read_bytes() == (tmp_path / "out2" / row["mask"]).read_bytes()
