"""Hostile and broken files, impossible flags and failed writes: each ends in one ClvitError
(one `error:` line, exit 2) that names the file, never a traceback, a hang or a huge allocation.
Every file here is made by the test itself."""

from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from clvit.checkpoint import META_KEY, load_model, read_meta
from clvit.cli import main
from clvit.errors import ClvitError, quote_path


def run_cli(capsys, *argv):
    try:
        status = main([str(a) for a in argv])
    except SystemExit as e:  # argparse refusing a flag
        status = e.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_one_error_line(status, err, *fragments):
    assert status == 2, err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), err
    assert sum(line.startswith("error:") for line in lines) == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[-1], lines[-1]


def png_header_only(width: int, height: int, colour_type: int = 0) -> bytes:
    """A PNG whose IHDR claims width x height, with one tiny IDAT: a few dozen bytes."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


# --- checkpoint and ONNX metadata ----------------------------------------------------------

GOOD_META = {
    "model": "clvit-light",
    "width": 64,
    "height": 64,
    "mean": [0.5, 0.5, 0.5],
    "std": [0.25, 0.25, 0.25],
    "threshold": 0.5,
    "version": "0",
    "model_kwargs": {},
    "extra": {},
}

BAD_META = [
    ({"model_kwargs": {"no_such_argument": 1}}, "no_such_argument"),
    ({"model_kwargs": {"n_maps": -3}}, "n_maps"),
    ({"model_kwargs": {"n_maps": 200_000_000}}, "parameters"),  # would be 27 TB of weights
    ({"model_kwargs": {"n_maps": 2e8}}, "n_maps"),  # a float where an int goes
    ({"model_kwargs": {"patch_px": 0}}, "patch_px"),  # builds, but cannot run
    ({"model_kwargs": {"n_maps": {"deep": 1}}}, "model_kwargs"),
    ({"width": 0}, "width"),
    ({"height": -540}, "height"),
    ({"width": 10**9}, "width"),
    ({"width": "960"}, "width"),
    ({"width": 960.5}, "width"),
    ({"threshold": "0.5"}, "threshold"),
    ({"threshold": 1.0}, "threshold"),
    ({"mean": [0.5]}, "mean"),
    ({"std": [0, 0, 0]}, "std"),
    ({"model": "no-such-model"}, "no-such-model"),
]


@pytest.mark.parametrize("change,fragment", BAD_META, ids=[json.dumps(c) for c, _ in BAD_META])
def test_checkpoint_metadata_out_of_bounds_is_one_error_naming_the_file(tmp_path, change, fragment):
    path = tmp_path / "hostile.safetensors"
    save_file({"x": torch.zeros(1)}, path, metadata={META_KEY: json.dumps({**GOOD_META, **change})})
    with pytest.raises(ClvitError) as caught:
        load_model(path)
    message = str(caught.value)
    assert str(path) in message and fragment in message, message
    assert "\n" not in message


def test_metadata_that_is_not_json_or_nested_too_deep(tmp_path):
    for i, text in enumerate(["{not json", "[" * 100_000, json.dumps({**GOOD_META, "extra": {}})[:-1]]):
        path = tmp_path / f"m{i}.safetensors"
        save_file({"x": torch.zeros(1)}, path, metadata={META_KEY: text})
        with pytest.raises(ClvitError, match="damaged clvit metadata"):
            read_meta(path)


def test_good_metadata_still_reads(tmp_path):
    path = tmp_path / "ok.safetensors"
    save_file({"x": torch.zeros(1)}, path, metadata={META_KEY: json.dumps({**GOOD_META, "future_key": 1})})
    meta = read_meta(path)
    assert (meta.width, meta.height, meta.mean, meta.threshold) == (64, 64, (0.5, 0.5, 0.5), 0.5)


def tiny_onnx(path, metadata: str):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["image"], ["logits"])],
        "g",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, 64, 64])],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(proto, {META_KEY: metadata})
    onnx.save(proto, str(path))
    return path


@pytest.mark.parametrize(
    "change,fragment",
    [
        ({"std": [0, 0, 0]}, "std"),
        ({"width": "wide"}, "width"),
        ({"mean": [0.1]}, "mean"),
        ({"threshold": None}, "threshold"),
    ],
)
def test_onnx_metadata_out_of_bounds(tmp_path, capsys, change, fragment):
    from clvit.export import read_onnx_meta

    path = tiny_onnx(tmp_path / "hostile.onnx", json.dumps({**GOOD_META, **change}))
    with pytest.raises(ClvitError) as caught:
        read_onnx_meta(path)
    assert str(path) in str(caught.value) and fragment in str(caught.value)
    cv2.imwrite(str(tmp_path / "frame.png"), np.zeros((64, 64, 3), np.uint8))
    status, _, err = run_cli(capsys, "detect", tmp_path / "frame.png", "--weights", path, "--out", tmp_path / "o")
    assert_one_error_line(status, err, str(path), fragment)


# --- decompression bombs and impossible sizes ------------------------------------------------


def test_readers_refuse_a_bomb_from_its_header(tmp_path):
    from clvit.io import MAX_IMAGE_PIXELS, image_size, read_grey, read_image, read_mask

    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(png_header_only(100_000, 100_000))  # 10^10 pixels claimed in 80 bytes
    assert 100_000 * 100_000 > MAX_IMAGE_PIXELS
    for read in (read_image, read_mask, read_grey, image_size):
        with pytest.raises(ClvitError, match="MAX_IMAGE_PIXELS") as caught:
            read(bomb)
        assert str(bomb) in str(caught.value)
    palette_bomb = tmp_path / "palette.png"
    palette_bomb.write_bytes(png_header_only(20_000, 20_000, colour_type=3))
    with pytest.raises(ClvitError, match="MAX_IMAGE_PIXELS"):
        read_mask(palette_bomb)


def test_just_over_the_limit_is_refused_and_a_normal_image_is_not(tmp_path, monkeypatch):
    import clvit.io
    from clvit.io import read_image

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((10, 20, 3), np.uint8))
    assert read_image(tmp_path / "a.png").shape == (10, 20, 3)
    monkeypatch.setattr(clvit.io, "MAX_IMAGE_PIXELS", 199)  # one limit: changing it changes every reader
    with pytest.raises(ClvitError, match="20x10"):
        read_image(tmp_path / "a.png")


def test_dataset_checks_sizes_before_decoding_and_names_the_mask(tmp_path):
    from clvit.data.dataset import find_samples

    site = tmp_path / "cave"
    (site / "images").mkdir(parents=True)
    (site / "masks").mkdir()
    cv2.imwrite(str(site / "images" / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    (site / "masks" / "a.png").write_bytes(b"")  # zero-byte mask
    with pytest.raises(ClvitError) as caught:
        find_samples(tmp_path, ["cave"])
    assert str(site / "masks" / "a.png") in str(caught.value) and "a.jpg" not in str(caught.value)
    (site / "masks" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(ClvitError, match="not a readable mask") as caught:
        find_samples(tmp_path, ["cave"])
    assert str(site / "masks" / "a.png") in str(caught.value)
    (site / "images" / "a.jpg").unlink()
    (site / "images" / "a.png").write_bytes(png_header_only(100_000, 100_000))
    with pytest.raises(ClvitError, match="MAX_IMAGE_PIXELS") as caught:
        find_samples(tmp_path, ["cave"])
    assert str(site / "images" / "a.png") in str(caught.value)


def test_lines_and_detect_refuse_a_bomb_in_one_line(tmp_path, capsys, tiny_checkpoint):
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(png_header_only(100_000, 100_000))
    for flags in ([], ["--probability"]):
        status, _, err = run_cli(capsys, "lines", bomb, *flags)
        assert_one_error_line(status, err, str(bomb), "MAX_IMAGE_PIXELS")
    status, _, err = run_cli(capsys, "detect", bomb, "--weights", tiny_checkpoint, "--out", tmp_path / "o")
    assert_one_error_line(status, err, str(bomb), "MAX_IMAGE_PIXELS")


def image_message(store, width, height, data=b"", encoding="rgb8"):
    types = store.types
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam")
    return types["sensor_msgs/msg/Image"](
        header=header,
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * 3,
        data=np.frombuffer(data, np.uint8),
    )


def test_bag_messages_of_impossible_size(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from clvit.bags import image_message_to_rgb

    store = get_typestore(Stores.ROS2_HUMBLE)
    for width, height, fragment in [(0, 0, "0x0"), (0, 10, "0x10"), (200_000, 100_000, "MAX_IMAGE_PIXELS")]:
        with pytest.raises(ClvitError, match=fragment):
            image_message_to_rgb(image_message(store, width, height))
    with pytest.raises(ClvitError, match="truncated"):
        image_message_to_rgb(image_message(store, 4, 4, b"\0" * 10, encoding="mono16"))
    compressed = store.types["sensor_msgs/msg/CompressedImage"](
        header=image_message(store, 1, 1).header,
        format="png",
        data=np.frombuffer(png_header_only(100_000, 100_000), np.uint8),
    )
    with pytest.raises(ClvitError, match="MAX_IMAGE_PIXELS"):
        image_message_to_rgb(compressed)
    empty = store.types["sensor_msgs/msg/CompressedImage"](
        header=compressed.header, format="jpeg", data=np.zeros(0, np.uint8)
    )
    with pytest.raises(ClvitError, match="empty"):
        image_message_to_rgb(empty)


# --- names in messages --------------------------------------------------------------------


def test_a_newline_in_a_file_name_cannot_split_or_forge_an_error_line(tmp_path, capsys):
    assert quote_path("plain/a b.png") == "plain/a b.png"
    name = tmp_path / "a\nerror: forged.png"
    name.write_bytes(b"not an image")
    status, _, err = run_cli(capsys, "lines", name)
    assert_one_error_line(status, err, repr(str(name)))
    assert len(err.strip().splitlines()) == 1


# --- write errors -----------------------------------------------------------------------------


@pytest.fixture
def disk_full(monkeypatch):
    """Every atomic write lands on /dev/full (ENOSPC when flushed), as on a full disk."""
    import os
    import types

    def mkstemp(prefix="", suffix="", dir=None):
        tmp = os.path.join(dir, f"{prefix}full{suffix}")
        open(tmp, "w").close()
        return os.open("/dev/full", os.O_WRONLY), tmp

    monkeypatch.setattr("clvit.io.tempfile", types.SimpleNamespace(mkstemp=mkstemp))


@pytest.fixture
def read_only(monkeypatch):
    """Every atomic write is refused as in a read-only folder (the tests run as root, for whom
    chmod does not refuse anything)."""
    import errno
    import os
    import types

    def mkstemp(prefix="", suffix="", dir=None):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), dir)

    monkeypatch.setattr("clvit.io.tempfile", types.SimpleNamespace(mkstemp=mkstemp))


def test_atomic_write_errors_name_the_file_and_leave_nothing(tmp_path, disk_full):
    from clvit.io import write_json

    with pytest.raises(ClvitError, match="No space left") as caught:
        write_json(tmp_path / "x.json", {"a": 1})
    assert str(tmp_path / "x.json") in str(caught.value)
    assert list(tmp_path.iterdir()) == []


def test_write_into_a_folder_path_or_under_a_file(tmp_path):
    from clvit.io import write_text

    (tmp_path / "taken").mkdir()
    with pytest.raises(ClvitError, match="is a folder"):
        write_text(tmp_path / "taken", "x")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ClvitError, match="is a file") as caught:
        write_text(tmp_path / "file" / "y.txt", "x")
    assert str(tmp_path / "file") in str(caught.value)


def test_detect_export_synth_train_write_errors_are_one_line(tmp_path, capsys, tiny_checkpoint, synthetic_root):
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.zeros((72, 128, 3), np.uint8))
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_folder.onnx").mkdir()
    cases = [
        (["detect", frame, "--weights", tiny_checkpoint, "--out", tmp_path / "a_file"], "a_file"),
        (["export", "--weights", tiny_checkpoint, "--out", tmp_path / "a_folder.onnx"], "is a folder"),
        (
            ["synth", tmp_path / "a_file" / "data", "--per-site", "1", "--size", "64x36", "--sites", "florida"],
            "is a file",
        ),
        (
            [
                "train",
                "--data",
                synthetic_root,
                "--train-sites",
                "florida",
                "--val-site",
                "",
                "--out",
                tmp_path / "a_file",
                "--epochs",
                "1",
                "--model-kwargs",
                json.dumps({"decoder_features": 32, "n_maps": 8}),
            ],
            "a_file",
        ),
    ]
    for argv, fragment in cases:
        status, _, err = run_cli(capsys, *argv)
        assert_one_error_line(status, err, fragment)


def test_commands_on_a_full_or_read_only_disk(tmp_path, capsys, tiny_checkpoint, request):
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.zeros((72, 128, 3), np.uint8))
    for fixture, fragment in (("disk_full", "No space left"), ("read_only", "Read-only")):
        request.getfixturevalue(fixture)
        for argv in (
            ["detect", frame, "--weights", tiny_checkpoint, "--out", tmp_path / fixture],
            ["synth", tmp_path / f"data_{fixture}", "--per-site", "1", "--size", "64x36", "--sites", "florida"],
        ):
            status, _, err = run_cli(capsys, *argv)
            assert_one_error_line(status, err, fragment)


# --- results never lost -----------------------------------------------------------------------


def test_detect_refuses_an_earlier_run_and_overwrite_replaces_it_whole(tmp_path, capsys, tiny_checkpoint):
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(first / name), np.zeros((72, 128, 3), np.uint8))
    cv2.imwrite(str(second / "c.png"), np.zeros((72, 128, 3), np.uint8))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    out = tmp_path / "out"
    status, _, err = run_cli(capsys, "detect", first, "--weights", tiny_checkpoint, "--out", out)
    assert status == 0, err
    (out / "notes.txt").write_text("mine")
    before = (out / "lines.jsonl").read_text()
    assert len(before.splitlines()) == 2
    status, _, err = run_cli(capsys, "detect", tmp_path / "broken.png", "--weights", tiny_checkpoint, "--out", out)
    assert_one_error_line(status, err, str(out), "earlier run", "--overwrite")
    assert (out / "lines.jsonl").read_text() == before  # the failed re-run erased nothing
    status, _, err = run_cli(capsys, "detect", second, "--weights", tiny_checkpoint, "--out", out, "--overwrite")
    assert status == 0, err
    assert [json.loads(line)["source"] for line in (out / "lines.jsonl").read_text().splitlines()] == [
        str(second / "c.png")
    ]
    assert sorted(p.name for p in (out / "masks").iterdir()) == ["c.png"]  # no stale masks of the first run
    assert (out / "notes.txt").read_text() == "mine"


def test_every_command_creates_missing_output_folders(tmp_path, capsys, tiny_checkpoint, synthetic_root):
    from clvit.io import write_image
    from clvit.weak.project import Project

    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.zeros((72, 128, 3), np.uint8))
    missing = tmp_path / "not" / "yet"
    runs = [
        (["detect", frame, "--weights", tiny_checkpoint, "--out", missing / "det"], missing / "det" / "lines.jsonl"),
        (["lines", frame, "--draw", missing / "drawn"], missing / "drawn" / "frame.png"),
        (
            ["synth", missing / "data", "--per-site", "1", "--size", "64x36", "--sites", "florida"],
            missing / "data" / "florida" / "lines.jsonl",
        ),
        (
            [
                "train",
                "--data",
                synthetic_root,
                "--train-sites",
                "florida",
                "--val-site",
                "",
                "--out",
                missing / "run",
                "--max-steps",
                "1",
                "--batch",
                "2",
                "--size",
                "64x64",
                "--model-kwargs",
                json.dumps({"decoder_features": 32, "n_maps": 8}),
            ],
            missing / "run" / "last.safetensors",
        ),
    ]
    pool = tmp_path / "pool"
    write_image(pool / "a.png", np.zeros((36, 64, 3), np.uint8))
    with Project.create(tmp_path / "proj", pool) as project:
        project.record_prediction(
            project.frame("a").id, phase=1, model="m", mask=np.ones((36, 64), np.uint8), score=0.5
        )
    runs.append(
        (["weak", "export-cvat", tmp_path / "proj", missing / "cvat" / "out.xml"], missing / "cvat" / "out.xml")
    )
    for argv, expected in runs:
        status, _, err = run_cli(capsys, *argv)
        assert status == 0 and expected.is_file(), (argv[0], err)


# --- train finds bad files before it writes --------------------------------------------------


@pytest.fixture
def small_site(tmp_path, synthetic_root):
    import shutil

    shutil.copytree(synthetic_root / "florida", tmp_path / "data" / "florida")
    return tmp_path / "data"


@pytest.mark.parametrize("victim", ["images", "masks"])
def test_train_finds_a_truncated_file_before_writing_anything(small_site, tmp_path, capsys, victim):
    path = sorted((small_site / "florida" / victim).iterdir())[3]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    out = tmp_path / "run"
    status, _, err = run_cli(
        capsys,
        "train",
        "--data",
        small_site,
        "--train-sites",
        "florida",
        "--val-site",
        "",
        "--out",
        out,
        "--workers",
        "1",
        "--epochs",
        "1",
        "--size",
        "64x64",
        "--model-kwargs",
        json.dumps({"decoder_features": 32, "n_maps": 8}),
    )
    assert_one_error_line(status, err, str(path), "truncated")
    assert not out.exists()


def test_a_data_loader_worker_error_arrives_as_its_own_message():
    from torch.utils.data._utils import ExceptionWrapper

    try:
        raise ClvitError("data/a.png: not a readable image")
    except ClvitError:
        wrapped = ExceptionWrapper(where="in DataLoader worker process 0")
    with pytest.raises(ClvitError) as caught:
        wrapped.reraise()
    assert str(caught.value) == "data/a.png: not a readable image"


def test_train_json_stdout_is_one_json_document(small_site, tmp_path, capsys):
    status, out, err = run_cli(
        capsys,
        "train",
        "--data",
        small_site,
        "--train-sites",
        "florida",
        "--val-site",
        "",
        "--out",
        tmp_path / "run",
        "--epochs",
        "2",
        "--batch",
        "4",
        "--size",
        "64x64",
        "--model-kwargs",
        json.dumps({"decoder_features": 32, "n_maps": 8}),
        "--json",
    )
    assert status == 0, err
    result = json.loads(out)  # the whole of stdout
    assert result["epoch"] == 2 and result["best"].endswith("best.safetensors")
    assert [json.loads(line)["epoch"] for line in err.splitlines() if line.startswith("{")] == [1, 2]


# --- one error line, not a traceback -----------------------------------------------------------


@pytest.fixture
def project_root(tmp_path):
    from clvit.io import write_image
    from clvit.weak.project import Project

    write_image(tmp_path / "pool" / "a.png", np.zeros((36, 64, 3), np.uint8))
    Project.create(tmp_path / "proj", tmp_path / "pool").close()
    return tmp_path / "proj"


def test_a_damaged_project_database_is_one_error_line(project_root, tmp_path, capsys):
    db = project_root / "project.db"
    good = db.read_bytes()
    damaged_pages = good[:4096] + bytes(range(256)) * ((len(good) - 4096) // 256 + 1)
    for content in (b"this is not a database" * 10, damaged_pages[: len(good)]):
        db.write_bytes(content)
        for suffix in ("-wal", "-shm"):
            (project_root / f"project.db{suffix}").unlink(missing_ok=True)
        status, _, err = run_cli(capsys, "weak", "export-cvat", project_root, tmp_path / "out.xml")
        assert_one_error_line(status, err, str(db), "damaged project database")


@pytest.mark.parametrize(
    "flags,fragment",
    [
        (["--lr", "-1"], "--lr"),
        (["--lr", "nan"], "--lr"),
        (["--weight-decay", "-0.1"], "--weight-decay"),
        (["--seed", "-1"], "--seed"),
        (["--seed", str(2**40)], "seed"),
        (["--size", "30000x30000"], "30000x30000"),
        (["--threshold", "1.5"], "threshold"),
        (["--model-kwargs", '{"no_such_argument": 1}'], "no_such_argument"),
        (["--model-kwargs", "[" * 100_000], "--model-kwargs"),
    ],
)
def test_train_flags_torch_would_refuse_are_one_error_line(synthetic_root, tmp_path, capsys, flags, fragment):
    out = tmp_path / "run"
    status, _, err = run_cli(capsys, "train", "--data", synthetic_root, "--out", out, *flags)
    assert_one_error_line(status, err, fragment)
    assert not out.exists()


def test_config_files_bounded_before_they_are_expanded(tmp_path, capsys):
    import time

    from clvit.train.config import load_config

    laughs = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    laughs += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    bomb = tmp_path / "laughs.yaml"
    bomb.write_text("model_kwargs:\n  " + "\n  ".join(laughs) + "\n")  # 9^10 values from 600 bytes
    start = time.perf_counter()
    with pytest.raises(ClvitError, match="expands to more than"):
        load_config(bomb)
    assert time.perf_counter() - start < 5
    (tmp_path / "self.yaml").write_text("model_kwargs: &a {n: *a}\n")
    with pytest.raises(ClvitError, match="refers to itself"):
        load_config(tmp_path / "self.yaml")
    (tmp_path / "big.yaml").write_text("epochs: 1\n" + "#" * 2_000_000)
    with pytest.raises(ClvitError, match="bytes"):
        load_config(tmp_path / "big.yaml")
    (tmp_path / "bom.yaml").write_text("\ufeffepochs: 3\nsize: [64, 64]\n", encoding="utf-8")
    assert load_config(tmp_path / "bom.yaml") == {"epochs": 3, "size": (64, 64)}
    (tmp_path / "huge.yaml").write_text("size: [30000, 30000]\n")
    with pytest.raises(ClvitError, match="size"):
        load_config(tmp_path / "huge.yaml")


def test_review_start_up_problems_are_one_error_line(project_root, capsys):
    import socket

    status, _, err = run_cli(capsys, "review", project_root, "--port", "70000")
    assert_one_error_line(status, err, "70000")
    status, _, err = run_cli(capsys, "review", project_root, "--host", "no-such-host.invalid", "--port", "0")
    assert_one_error_line(status, err, "no-such-host.invalid")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        status, _, err = run_cli(capsys, "review", project_root, "--port", port)
    assert_one_error_line(status, err, f"127.0.0.1:{port}", "cannot listen")


# --- ROS bags -------------------------------------------------------------------------------


def write_ros2_bag(path, image_times_s, other_times_s=(), storage="sqlite3", frame=None):
    """A ROS 2 bag: /camera/image (Image, rgb8) at the given times, /depth (Float32) at others."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    frame = np.zeros((36, 64, 3), np.uint8) if frame is None else frame
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    t0 = 1_700_000_000 * 10**9
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as writer:
        image = (
            writer.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=store) if image_times_s else None
        )
        depth = writer.add_connection("/depth", "std_msgs/msg/Float32", typestore=store)
        for t_s in image_times_s:
            t = t0 + round(t_s * 1e9)
            header = types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="cam"
            )
            msg = types["sensor_msgs/msg/Image"](
                header=header,
                height=frame.shape[0],
                width=frame.shape[1],
                encoding="rgb8",
                is_bigendian=0,
                step=frame.shape[1] * 3,
                data=frame.ravel(),
            )
            writer.write(image, t, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
        for t_s in other_times_s:
            writer.write(
                depth,
                t0 + round(t_s * 1e9),
                store.serialize_cdr(types["std_msgs/msg/Float32"](data=1.0), "std_msgs/msg/Float32"),
            )
    return path


def test_ros2_bag_with_topics_but_no_image_topic_lists_them(tmp_path, capsys, tiny_checkpoint):
    bag = write_ros2_bag(tmp_path / "depth_only", [], [0.0, 0.1])
    status, _, err = run_cli(capsys, "detect", bag, "--weights", tiny_checkpoint, "--out", tmp_path / "o")
    assert_one_error_line(status, err, "no image topics", "/depth [std_msgs/msg/Float32]")
    assert "no topics at all" not in err


@pytest.mark.parametrize("storage,suffix", [("sqlite3", ".db3"), ("mcap", ".mcap")])
def test_a_lone_storage_file_and_a_folder_without_metadata_are_read(tmp_path, capsys, tiny_checkpoint, storage, suffix):
    bag = write_ros2_bag(tmp_path / "rec", [0.0, 0.1, 0.2], storage=storage)
    [data] = bag.glob(f"*{suffix}")
    lone = tmp_path / "lone" / f"dive{suffix}"  # as Foxglove and mcap exports come: no metadata.yaml
    lone.parent.mkdir()
    data.rename(lone)
    status, out, err = run_cli(capsys, "detect", lone, "--weights", tiny_checkpoint, "--out", tmp_path / "o1", "--json")
    assert status == 0, err
    assert json.loads(out)["frames"] == 3
    (bag / "metadata.yaml").unlink()  # a crashed `ros2 bag record`: the data, no metadata
    lone.rename(bag / f"rec_0{suffix}")
    status, out, err = run_cli(capsys, "detect", bag, "--weights", tiny_checkpoint, "--out", tmp_path / "o2", "--json")
    assert status == 0, err
    assert json.loads(out)["frames"] == 3


def test_unfinished_recordings_get_a_clear_message(tmp_path, capsys, tiny_checkpoint):
    (tmp_path / "dive.bag.active").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    status, _, err = run_cli(
        capsys, "detect", tmp_path / "dive.bag.active", "--weights", tiny_checkpoint, "--out", tmp_path / "o"
    )
    assert_one_error_line(status, err, "did not finish", "rosbag reindex")
    folder = tmp_path / "crashed"
    folder.mkdir()
    for name in ("crashed_0.db3", "crashed_1.db3"):
        (folder / name).write_bytes(b"SQLite format 3\0")
    status, _, err = run_cli(capsys, "detect", folder, "--weights", tiny_checkpoint, "--out", tmp_path / "o")
    assert_one_error_line(status, err, "without metadata.yaml", "ros2 bag reindex")


def test_output_bag_data_file_has_a_proper_name_and_video_the_camera_rate(tmp_path):
    from conftest import BrightPixels
    from rosbags.highlevel import AnyReader

    from clvit.checkpoint import ModelMeta
    from clvit.detect import run_detection
    from clvit.inference import Predictor

    predictor = Predictor.from_model(BrightPixels(), ModelMeta(model="bright", width=64, height=64))
    # a 10 Hz camera for 0.5 s, and one depth message 10 s later: the bag lasts 10 s
    bag = write_ros2_bag(tmp_path / "dive", [0.1 * i for i in range(6)], other_times_s=[10.5])
    summary = run_detection(bag, predictor, tmp_path / "o", progress=False)
    out_bag = tmp_path / "o" / "dive_clvit"
    assert sorted(p.name for p in out_bag.iterdir()) == ["dive_clvit.db3", "metadata.yaml"]
    assert not [p for p in (tmp_path / "o").iterdir() if p.name.startswith(".")]
    with AnyReader([out_bag]) as reader:
        assert sum(c.msgcount for c in reader.connections if c.topic.endswith("clvit/mask")) == 6
    video = cv2.VideoCapture(summary.overlay_video)
    assert video.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0, rel=0.01)  # not 5 / 10.5 s
    video.release()


def test_eval_with_negative_threads_is_one_error_line(synthetic_root, tiny_checkpoint, capsys):
    status, _, err = run_cli(
        capsys, "eval", "--weights", tiny_checkpoint, "--data", synthetic_root, "--sites", "mexico", "--threads", "-1"
    )
    assert_one_error_line(status, err, "--threads")
