"""`clvit detect` and `clvit lines` on every input kind, written by the tests: images, folders,
a few-frame video, a camera (stood in by that video), ROS 1 and ROS 2 bags; and bad inputs."""

import json
import math

import cv2
import numpy as np
import pytest
from conftest import BrightPixels

from clvit.checkpoint import ModelMeta
from clvit.cli import main
from clvit.detect import run_detection
from clvit.errors import ClvitError
from clvit.inference import Predictor

W, H = 200, 120  # frames; the model runs at 96x64, outputs come back at the frame size


@pytest.fixture
def bright_predictor():
    return Predictor.from_model(BrightPixels(), ModelMeta(model="bright", width=96, height=64))


def frame_with_line(x_top, x_bottom, width=W, height=H):
    """Dark frame with a bright line from (x_top, 0) to (x_bottom, height-1), RGB."""
    image = np.full((height, width, 3), 25, np.uint8)
    cv2.line(image, (x_top, 0), (x_bottom, height - 1), (255, 255, 255), 4)
    return image


def expected_angle_offset(x_top, x_bottom, width=W, height=H):
    angle = math.degrees(math.atan2(height - 1, x_bottom - x_top)) % 180
    a = math.radians(angle)
    offset = -math.sin(a) * (width / 2 - x_top) + math.cos(a) * (height / 2 - 0)
    return angle, offset


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def write_video(path, frames_rgb, fps=10.0):
    h, w = frames_rgb[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for frame in frames_rgb:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def write_bag(
    path, frames_rgb, ros2, compressed, topics=("/camera/image",), t0_ns=1_700_000_000_000_000_000, mcap=False
):
    """A bag with image topics (+ an unrelated topic), one message per 100 ms on each."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types = store.types
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(
            path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
        )
        serialize = store.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        serialize = store.serialize_ros1
    msgtype = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        image_conns = [writer.add_connection(topic, msgtype, typestore=store) for topic in topics]
        other_conn = writer.add_connection("/depth", "std_msgs/msg/Float32", typestore=store)
        for i, frame in enumerate(frames_rgb):
            t = t0_ns + i * 100_000_000
            stamp = types["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            header = (
                types["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")
                if ros2
                else types["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="cam")
            )
            if compressed:
                ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                msg = types[msgtype](header=header, format="png", data=png.ravel())
            else:
                h, w = frame.shape[:2]
                bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
                msg = types[msgtype](
                    header=header, height=h, width=w, encoding="bgr8", is_bigendian=0, step=w * 3, data=bgr.ravel()
                )
            for image_conn in image_conns:
                writer.write(image_conn, t, serialize(msg, msgtype))
            writer.write(other_conn, t, serialize(types["std_msgs/msg/Float32"](data=float(i)), "std_msgs/msg/Float32"))
    return path


def read_bag(path):
    from rosbags.highlevel import AnyReader

    out = {}
    with AnyReader([path]) as reader:
        for connection, t, raw in reader.messages():
            out.setdefault(connection.topic, []).append((t, reader.deserialize(raw, connection.msgtype)))
    return out


def run_cli(capsys, *argv):
    status = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_one_error_line(status, err, *fragments):
    assert status == 2
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), err
    assert sum(line.startswith("error:") for line in lines) == 1
    for fragment in fragments:
        assert fragment in lines[-1], lines[-1]


# --- images and folders ----------------------------------------------------------------


def test_folder_of_images_with_known_lines(tmp_path, bright_predictor):
    folder = tmp_path / "frames"
    folder.mkdir()
    lines_drawn = [(90, 110), (100, 100), (120, 70)]
    for i, (top, bottom) in enumerate(lines_drawn):
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(frame_with_line(top, bottom), cv2.COLOR_RGB2BGR))
    summary = run_detection(folder, bright_predictor, tmp_path / "out", progress=False)
    assert summary.kind == "folder" and summary.frames == 3 and summary.frames_with_line == 3
    records = read_jsonl(tmp_path / "out" / "lines.jsonl")
    assert [r["frame"] for r in records] == [0, 1, 2]
    for record, (top, bottom) in zip(records, lines_drawn):
        angle, offset = expected_angle_offset(top, bottom)
        assert (record["width"], record["height"]) == (W, H)
        assert abs(record["dominant"]["angle_deg"] - angle) < 1.5
        assert abs(record["dominant"]["offset_px"] - offset) < 2.5
        assert len(record["lines"]) == 1
        assert record["line_lost"] is False and record["timestamp"] is None
        assert record["latency_ms"] > 0 and record["postprocess_ms"] > 0  # bounded by wall time in test_detect_reruns
        mask = cv2.imread(str(tmp_path / "out" / record["mask"]), cv2.IMREAD_GRAYSCALE)
        overlay = cv2.imread(str(tmp_path / "out" / record["overlay"]))
        assert mask.shape == (H, W) and overlay.shape == (H, W, 3)  # original resolution
        assert set(np.unique(mask)) <= {0, 255} and mask.any()
    # the first frame starts the filter; the second is smoothed towards its own heading
    assert records[0]["heading_error_deg"] == pytest.approx(records[0]["dominant"]["angle_deg"] - 90, abs=0.01)
    raw = [r["dominant"]["angle_deg"] - 90 for r in records]
    assert min(raw[0], raw[1]) - 0.01 <= records[1]["heading_error_deg"] <= max(raw[0], raw[1]) + 0.01


def test_stills_give_each_picture_its_own_navigation_signal(tmp_path, bright_predictor, capsys, monkeypatch):
    folder = tmp_path / "pictures"
    folder.mkdir()
    lines_drawn = [(60, 140), (140, 60)]  # leaning 34 deg right, then 34 deg left: a jump the filter holds off
    for i, (top, bottom) in enumerate(lines_drawn):
        cv2.imwrite(str(folder / f"p{i}.png"), cv2.cvtColor(frame_with_line(top, bottom), cv2.COLOR_RGB2BGR))
    run_detection(folder, bright_predictor, tmp_path / "seq", progress=False)
    sequence = read_jsonl(tmp_path / "seq" / "lines.jsonl")
    assert sequence[1]["heading_error_deg"] == sequence[0]["heading_error_deg"]  # the second held off as an outlier
    monkeypatch.setattr(Predictor, "from_weights", staticmethod(lambda *args, **kwargs: bright_predictor))
    status, _, err = run_cli(capsys, "detect", folder, "--weights", "any.onnx", "--out", tmp_path / "st", "--stills")
    assert status == 0, err
    for record, (top, bottom) in zip(read_jsonl(tmp_path / "st" / "lines.jsonl"), lines_drawn, strict=True):
        angle, offset = expected_angle_offset(top, bottom)
        assert record["heading_error_deg"] == pytest.approx(angle - 90, abs=1.5)  # its own line, not the last one
        assert record["lateral_offset_px"] == pytest.approx(offset, abs=2.5)


def test_single_image_through_the_cli_with_a_real_checkpoint(tmp_path, capsys, tiny_checkpoint):
    image = tmp_path / "one.jpg"
    cv2.imwrite(str(image), frame_with_line(50, 150))
    status, out, err = run_cli(capsys, "detect", image, "--weights", tiny_checkpoint, "--out", tmp_path / "o", "--json")
    assert status == 0, err
    summary = json.loads(out)
    assert summary["kind"] == "image" and summary["frames"] == 1 and summary["overlay_video"] is None
    (record,) = read_jsonl(tmp_path / "o" / "lines.jsonl")
    assert record["source"] == str(image)
    assert set(record) >= {
        "source",
        "frame",
        "timestamp",
        "width",
        "height",
        "dominant",
        "lines",
        "latency_ms",
        "heading_error_deg",
        "lateral_offset_px",
        "line_lost",
    }
    assert cv2.imread(str(tmp_path / "o" / "masks" / "one.png"), cv2.IMREAD_GRAYSCALE).shape == (H, W)


# --- video and camera ------------------------------------------------------------------


def test_video_every_second_frame(tmp_path, bright_predictor):
    frames = [frame_with_line(80 + 4 * i, 120) for i in range(6)]
    video = write_video(tmp_path / "dive.mp4", frames, fps=10.0)
    summary = run_detection(video, bright_predictor, tmp_path / "out", every=2, progress=False)
    assert summary.kind == "video" and summary.frames == 3
    records = read_jsonl(tmp_path / "out" / "lines.jsonl")
    assert [r["frame"] for r in records] == [0, 2, 4]
    assert [r["timestamp"] for r in records] == pytest.approx([0.0, 0.2, 0.4])
    assert all(r["dominant"] is not None for r in records)
    capture = cv2.VideoCapture(str(tmp_path / "out" / "overlay.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    ok, first = capture.read()
    assert ok and first.shape == (H, W, 3)
    capture.release()
    assert sorted(p.name for p in (tmp_path / "out" / "masks").iterdir()) == ["000000.png", "000002.png", "000004.png"]
    assert not list((tmp_path / "out").glob(".*partial*"))  # temporary names are gone


def test_camera_index_reads_frames_until_max_frames(tmp_path, bright_predictor, monkeypatch):
    video = write_video(tmp_path / "cam.mp4", [frame_with_line(100, 100)] * 5)
    real_capture = cv2.VideoCapture
    opened = []

    def fake_capture(target):  # camera 0 is this video; a test machine has no camera
        opened.append(target)
        return real_capture(str(video)) if isinstance(target, int) else real_capture(target)

    monkeypatch.setattr(cv2, "VideoCapture", fake_capture)
    summary = run_detection("0", bright_predictor, tmp_path / "out", max_frames=3, progress=False)
    assert opened == [0] and summary.kind == "camera" and summary.frames == 3
    records = read_jsonl(tmp_path / "out" / "lines.jsonl")
    assert records[0]["source"] == "camera:0"
    assert all(r["timestamp"] > 1e9 for r in records)  # wall-clock seconds
    assert (tmp_path / "out" / "overlay.mp4").is_file()


# --- ROS bags --------------------------------------------------------------------------


@pytest.mark.parametrize("ros2,compressed,mcap", [(False, False, False), (True, True, False), (True, False, True)])
def test_bag_in_bag_out(tmp_path, bright_predictor, ros2, compressed, mcap):
    import yaml

    frames = [frame_with_line(90, 110)] * 3 + [np.full((H, W, 3), 25, np.uint8)]  # last: no line
    bag = write_bag(tmp_path / ("in" if ros2 else "in.bag"), frames, ros2=ros2, compressed=compressed, mcap=mcap)
    summary = run_detection(bag, bright_predictor, tmp_path / "out", progress=False)
    assert summary.kind == "bag" and summary.topic == "/camera/image" and summary.frames == 4
    records = read_jsonl(tmp_path / "out" / "lines.jsonl")
    assert [r["timestamp"] for r in records] == pytest.approx([1.7e9 + 0.1 * i for i in range(4)])
    assert records[3]["dominant"] is None and records[3]["line_lost"] is False  # held, not yet lost
    out_bag = tmp_path / "out" / ("in_clvit" if ros2 else "in_clvit.bag")
    assert summary.bag == str(out_bag)
    if ros2:  # what ROS 2 Humble reads: metadata version 8, QoS profiles as a YAML string; mcap stays mcap
        info = yaml.safe_load((out_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["version"] == 8
        assert info["storage_identifier"] == ("mcap" if mcap else "sqlite3")
        assert all(
            isinstance(t["topic_metadata"]["offered_qos_profiles"], str) for t in info["topics_with_message_count"]
        )
    topics = read_bag(out_bag)
    ns = "/camera/clvit"  # next to the camera's topic /camera/image
    assert sorted(topics) == sorted(
        f"{ns}/{name}"
        for name in (
            "mask",
            "overlay/compressed",
            "line",
            "navigation/heading_error",
            "navigation/lateral_offset",
            "navigation/line_lost",
        )
    )
    assert all(len(messages) == 4 for messages in topics.values())
    t0, mask_msg = topics[f"{ns}/mask"][0]
    assert t0 == 1_700_000_000_000_000_000 and mask_msg.header.frame_id == "cam"
    assert (mask_msg.width, mask_msg.height, mask_msg.encoding) == (W, H, "mono8")
    mask = mask_msg.data.reshape(H, W)
    assert set(np.unique(mask)) == {0, 255}
    overlay = cv2.imdecode(topics[f"{ns}/overlay/compressed"][0][1].data, cv2.IMREAD_COLOR)
    assert overlay.shape == (H, W, 3)
    marker = topics[f"{ns}/line"][0][1]
    d = records[0]["dominant"]
    assert (marker.type, marker.action, marker.header.frame_id) == (1, 0, "cam")  # LINE_STRIP, ADD
    assert [(p.x, p.y, p.z) for p in marker.points] == [
        pytest.approx((d["x1"], d["y1"], 0), abs=0.1),
        pytest.approx((d["x2"], d["y2"], 0), abs=0.1),
    ]
    assert topics[f"{ns}/line"][3][1].action == 1  # REMOVE: no line in the last frame
    heading = topics[f"{ns}/navigation/heading_error"][0][1].data
    assert heading == pytest.approx(math.radians(records[0]["heading_error_deg"]), abs=1e-3)
    assert topics[f"{ns}/navigation/lateral_offset"][0][1].data == pytest.approx(
        records[0]["lateral_offset_px"], abs=0.1
    )
    assert [m.data for _, m in topics[f"{ns}/navigation/line_lost"]] == [r["line_lost"] for r in records]


def test_bag_topic_choice(tmp_path, capsys, tiny_checkpoint):
    bag = write_bag(
        tmp_path / "in.bag",
        [frame_with_line(90, 110)] * 2,
        ros2=False,
        compressed=False,
        topics=("/camera/image", "/camera2/image"),
    )
    status, _, err = run_cli(
        capsys, "detect", bag, "--topic", "/nope", "--weights", tiny_checkpoint, "--out", tmp_path / "o"
    )
    assert_one_error_line(status, err, "/nope", "available image topics: /camera/image, /camera2/image")
    status, _, err = run_cli(capsys, "detect", bag, "--weights", tiny_checkpoint, "--out", tmp_path / "o")
    assert_one_error_line(status, err, "several image topics", "--topic")
    status, out, err = run_cli(
        capsys,
        "detect",
        bag,
        "--topic",
        "/camera/image",
        "--weights",
        tiny_checkpoint,
        "--out",
        tmp_path / "o",
        "--json",
    )
    assert status == 0, err
    assert json.loads(out)["frames"] == 2 and (tmp_path / "o" / "in_clvit.bag").is_file()
    status, out, err = run_cli(
        capsys,
        "detect",
        bag,
        "--topic",
        "/camera2/image",
        "--weights",
        tiny_checkpoint,
        "--every",
        "2",
        "--out",
        tmp_path / "o2",
        "--json",
        "--no-frame-images",
    )
    assert status == 0, err
    assert [r["frame"] for r in read_jsonl(tmp_path / "o2" / "lines.jsonl")] == [0]
    assert not (tmp_path / "o2" / "masks").exists()
    assert len(read_bag(tmp_path / "o2" / "in_clvit.bag")["/camera2/clvit/mask"]) == 1


def test_bag_without_image_topics(tmp_path, capsys, tiny_checkpoint):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer(tmp_path / "depth.bag") as writer:
        conn = writer.add_connection("/depth", "std_msgs/msg/Float32", typestore=store)
        writer.write(
            conn, 1, store.serialize_ros1(store.types["std_msgs/msg/Float32"](data=1.0), "std_msgs/msg/Float32")
        )
    status, _, err = run_cli(
        capsys, "detect", tmp_path / "depth.bag", "--weights", tiny_checkpoint, "--out", tmp_path / "o"
    )
    assert_one_error_line(status, err, "no image topics", "/depth")


# --- bad inputs ------------------------------------------------------------------------


def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys, tiny_checkpoint):
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\ngarbage")
    cases = [
        (tmp_path / "broken.mp4", "not a readable video"),
        (tmp_path / "missing.mp4", "no such file"),
        (tmp_path / "broken.bag", "not a readable ROS bag"),
        ("97", "camera 97: not available"),
    ]
    for target, fragment in cases:
        status, _, err = run_cli(capsys, "detect", target, "--weights", tiny_checkpoint, "--out", tmp_path / "o")
        assert_one_error_line(status, err, fragment)
    status, _, err = run_cli(
        capsys, "detect", tmp_path / "broken.mp4", "--weights", tmp_path / "nope.safetensors", "--out", tmp_path / "o"
    )
    assert_one_error_line(status, err, "nope.safetensors")


def test_corrupt_file_in_a_folder_is_skipped_and_counted(tmp_path, capsys, tiny_checkpoint):
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(folder / name), frame_with_line(90, 110))
    (folder / "c.png").write_bytes(b"\x89PNG truncated")
    status, out, err = run_cli(
        capsys, "detect", folder, "--weights", tiny_checkpoint, "--out", tmp_path / "o", "--json"
    )
    assert status == 0, err
    assert json.loads(out)["skipped_files"] == [str(folder / "c.png")]
    assert "warning: skipped" in err and "c.png" in err
    assert [r["frame"] for r in read_jsonl(tmp_path / "o" / "lines.jsonl")] == [0, 1]
    assert sorted(p.name for p in (tmp_path / "o" / "masks").iterdir()) == ["a.png", "b.png"]


def test_library_raises_clvit_error_for_bad_every(tmp_path, bright_predictor):
    with pytest.raises(ClvitError, match="every"):
        run_detection(tmp_path, bright_predictor, tmp_path / "o", every=0)


# --- clvit lines -----------------------------------------------------------------------


def test_lines_cli_json_lines_in_given_order_and_bad_mask(tmp_path, capsys):
    masks = tmp_path / "masks"
    masks.mkdir()
    vertical = np.zeros((540, 960), np.uint8)
    cv2.line(vertical, (400, 0), (400, 539), 255, 5)
    horizontal = np.zeros((540, 960), np.uint8)
    cv2.line(horizontal, (0, 200), (959, 200), 255, 5)
    cv2.imwrite(str(masks / "a.png"), vertical)
    cv2.imwrite(str(masks / "b.png"), horizontal)
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((54, 96), np.uint8))
    status, out, err = run_cli(capsys, "lines", tmp_path / "empty.png", masks, "--json", "--draw", tmp_path / "drawn")
    assert status == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    assert [r["source"] for r in records] == [str(tmp_path / "empty.png"), str(masks / "a.png"), str(masks / "b.png")]
    assert records[0]["dominant"] is None and records[0]["lines"] == []
    assert records[1]["dominant"]["angle_deg"] == pytest.approx(90, abs=0.5)
    assert records[1]["dominant"]["offset_px"] == pytest.approx(-80, abs=1.5)
    assert records[2]["dominant"]["angle_deg"] == pytest.approx(0, abs=0.5)
    assert records[2]["dominant"]["offset_px"] == pytest.approx(70, abs=1.5)
    assert cv2.imread(str(tmp_path / "drawn" / "a.png")).shape == (540, 960, 3)

    (tmp_path / "notes.png").write_text("this is not an image")
    status, out, err = run_cli(capsys, "lines", masks / "a.png", tmp_path / "notes.png", "--json")
    assert_one_error_line(status, err, "notes.png", "not a readable mask image")
    assert len(out.splitlines()) == 1  # the mask before the bad one was reported

    status, out, err = run_cli(capsys, "lines", masks / "a.png", "--param", "nope=1")
    assert_one_error_line(status, err, "--param")
    status, out, err = run_cli(capsys, "lines", masks / "a.png", "--param", "merge_angle_deg=8")
    assert status == 0 and "90.00" in out  # the human-readable table
