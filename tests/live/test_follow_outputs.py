"""The outputs of `clvit follow`, each checked against a real reader on 127.0.0.1: a pymavlink
receiver, the `mcap` library with its ROS 2 decoder, and a WebSocket client speaking Foxglove's
protocol. Then the command end to end: a video in, setpoints out, SIGTERM, bad inputs."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import BrightPixels

from clvit.control import Command
from clvit.lines import Line, LineResult
from clvit.live.loop import NEUTRAL, CapturedFrame, Detection, FrameResult
from clvit.navigation import NavigationState
from clvit.ros_topics import FOLLOW_TOPICS, resolve_topic

ROOT = Path(__file__).resolve().parents[2]
W, H = 64, 48


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def receiver(port):
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)


def receive_all(link, seconds):
    """Every message decoded within `seconds` (pymavlink checks each CRC)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        msg = link.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            out.append(msg)
    return out


FOLLOWING = Command(0.4, -0.1, 0.25, "follow")


def frame_result(index=0, command=FOLLOWING, failsafe=None, lost=False):
    image = np.full((H, W, 3), 30, np.uint8)
    mask = np.zeros((H, W), np.uint8)
    mask[:, 30:34] = 1
    line = Line(32.0, 0.0, 32.0, 47.0, 90.0, 0.0, 180.0)
    navigation = (
        NavigationState(None, None, True, metric=True)
        if lost
        else NavigationState(-12.0, 5.0, False, heading_error_rad=0.1, cross_track_m=0.2, metric=True)
    )
    frame = CapturedFrame(index, image, 1_700_000_000_000_000_000 + index * 50_000_000, "cam_optical", 0.0, 0.0)
    followed = None if lost else line
    detection = Detection(frame, mask, LineResult(W, H, followed, []), followed, navigation, 0.0, 10.0, 2.0)
    latency = {"capture": 1.0, "inference": 10.0, "lines": 2.0, "control": 0.5, "total": 13.5}
    return FrameResult(detection, command, failsafe, latency, 0)


# --- MAVLink ----------------------------------------------------------------------------


def test_mavlink_setpoints_are_body_velocities_rate_limited_and_decoded(tmp_path):
    from clvit.live.mavlink import MavlinkOutput

    port = free_port()
    link = receiver(port)
    out = MavlinkOutput(f"udpout:127.0.0.1:{port}", rate_hz=10.0, target_system=1, target_component=1)
    out.command(Command(0.4, 0.1, 0.25, "follow"), None, 100.0)
    out.command(Command(0.5, 0.0, 0.0, "follow"), None, 100.05)  # within 0.1 s: not sent
    out.command(Command(0.3, -0.2, -0.5, "follow"), None, 100.1)
    out.command(NEUTRAL, "stopping", 100.12, force=True)  # the fail-safe is never held back
    messages = receive_all(link, 0.5)
    out.close()
    link.close()
    types = [m.get_type() for m in messages]
    assert set(types) == {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"}  # no arming, no mode change
    heartbeat = messages[types.index("HEARTBEAT")]
    assert heartbeat.type == 18 and heartbeat.autopilot == 8  # ONBOARD_CONTROLLER, AUTOPILOT_INVALID
    setpoints = [m for m in messages if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    # REP 103 (y left, yaw counter-clockwise) -> body NED (y right, z down): vy and yaw rate flip sign
    assert [(m.vx, m.vy, m.vz, m.yaw_rate) for m in setpoints] == [
        pytest.approx((0.4, -0.1, 0.0, -0.25)),
        pytest.approx((0.3, 0.2, 0.0, 0.5)),
        (0.0, 0.0, 0.0, 0.0),
    ]
    for m in setpoints:
        assert (m.coordinate_frame, m.type_mask, m.target_system, m.target_component) == (8, 1479, 1, 1)


def test_mavlink_peer_gone_never_raises():
    from clvit.live.mavlink import MavlinkOutput

    port = free_port()  # nobody listens: every send meets "connection refused"
    out = MavlinkOutput(f"udpout:127.0.0.1:{port}", rate_hz=100.0)
    for i in range(20):
        out.command(Command(0.1, 0.0, 0.0, "follow"), None, i * 0.02)
    out.close()

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    out = MavlinkOutput(f"tcp:127.0.0.1:{server.getsockname()[1]}", rate_hz=100.0)
    peer, _ = server.accept()
    out.command(Command(0.1, 0.0, 0.0, "follow"), None, 0.0)
    assert peer.recv(1024)  # it arrived
    peer.close()
    server.close()
    for i in range(1, 30):  # the TCP peer is gone
        out.command(Command(0.1, 0.0, 0.0, "follow"), None, i * 0.02)
    out.close()


def test_mavlink_url_that_cannot_be_bound_is_a_clvit_error():
    from clvit.errors import ClvitError
    from clvit.live.mavlink import MavlinkOutput

    with pytest.raises(ClvitError, match="udpin:192.0.2.1:14550: cannot open"):
        MavlinkOutput("udpin:192.0.2.1:14550")  # an address this machine does not have


# --- MCAP -------------------------------------------------------------------------------


def test_record_writes_ros2_messages_the_mcap_library_reads(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from clvit.live.publish import FramePublisher

    path = tmp_path / "dive.mcap"
    publisher = FramePublisher("/rov/clvit", record=path)
    publisher.frame(frame_result(0))
    publisher.frame(frame_result(1, NEUTRAL, "camera stalled", lost=True))
    publisher.close()
    assert path.is_file() and not list(tmp_path.glob(".*partial"))
    decoded = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((schema, message, msg))
    assert set(decoded) == {resolve_topic("/rov/clvit", t) for t in FOLLOW_TOPICS}  # ROS 2 messages only
    for topic in FOLLOW_TOPICS:
        schema = decoded[resolve_topic("/rov/clvit", topic)][0][0]
        assert (schema.name, schema.encoding) == (topic.msgtype, "ros2msg")
    ns = "/rov/clvit"
    cmd = decoded[f"{ns}/cmd_vel"]
    assert [m.log_time for _, m, _ in cmd] == [1_700_000_000_000_000_000, 1_700_000_000_050_000_000]
    twist, header = cmd[0][2].twist, cmd[0][2].header
    assert (twist.linear.x, twist.linear.y, twist.linear.z, twist.angular.z) == pytest.approx((0.4, -0.1, 0.0, 0.25))
    assert header.frame_id == "base_link" and header.stamp.sec == 1_700_000_000
    assert cmd[1][2].twist.linear.x == 0.0
    assert [msg.data for _, _, msg in decoded[f"{ns}/control/mode"]] == ["follow", "neutral: camera stalled"]
    assert [msg.data for _, _, msg in decoded[f"{ns}/navigation/line_lost"]] == [False, True]
    heading = [msg.data for _, _, msg in decoded[f"{ns}/navigation/heading_error"]]
    assert heading[0] == pytest.approx(math.radians(-12.0)) and math.isnan(heading[1])
    # the floor line: heading 0.1 rad, 0.2 m to the left. Its point nearest the vehicle lies on
    # the left normal of its direction (cos 0.1, sin 0.1): 0.2 * (-sin 0.1, cos 0.1)
    ((_, _, pose),) = decoded[f"{ns}/navigation/floor_line"]  # none while lost
    assert (pose.pose.position.x, pose.pose.position.y) == pytest.approx((-0.2 * math.sin(0.1), 0.2 * math.cos(0.1)))
    q = pose.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.1) and pose.header.frame_id == "base_link"
    marker = decoded[f"{ns}/line"][0][2]
    assert [(p.x, p.y) for p in marker.points] == [(32.0, 0.0), (32.0, 47.0)]
    assert marker.header.frame_id == "cam_optical"
    assert decoded[f"{ns}/line"][1][2].action == 1  # REMOVE when lost
    image = decoded[f"{ns}/image/compressed"][0][2]
    assert cv2.imdecode(np.frombuffer(bytes(image.data), np.uint8), cv2.IMREAD_COLOR).shape == (H, W, 3)
    mask = decoded[f"{ns}/mask"][0][2]
    assert np.frombuffer(bytes(mask.data), np.uint8).reshape(H, W)[:, 30:34].min() == 255
    assert decoded[f"{ns}/latency/total"][0][2].data == pytest.approx(0.0135)


# --- Foxglove ---------------------------------------------------------------------------


def test_foxglove_server_on_loopback_sends_every_channel_and_survives_the_client_leaving():
    from websockets.sync.client import connect

    from clvit.live.publish import FramePublisher
    from clvit.ros_topics import RosMessages

    publisher = FramePublisher("/clvit", foxglove_port=0)
    try:
        port = publisher.port
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
            channels = {}
            end = time.monotonic() + 5
            while len(channels) < len(FOLLOW_TOPICS) + 1 and time.monotonic() < end:
                message = json.loads(ws.recv(timeout=5))
                if message["op"] == "advertise":
                    channels.update({c["id"]: c for c in message["channels"]})
            topics = {c["topic"]: c for c in channels.values()}
            assert set(topics) == {resolve_topic("/clvit", t) for t in FOLLOW_TOPICS} | {"/clvit/annotations"}
            assert topics["/clvit/cmd_vel"]["schemaName"] == "geometry_msgs/msg/TwistStamped"
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": i, "channelId": cid} for i, cid in enumerate(channels)],
                    }
                )
            )
            time.sleep(0.3)  # the server registers the subscriptions
            publisher.frame(frame_result(0))
            by_subscription, end = {}, time.monotonic() + 5
            while len(by_subscription) < len(channels) and time.monotonic() < end:
                data = ws.recv(timeout=5)
                if isinstance(data, bytes) and data[0] == 1:  # message data
                    subscription, log_time = struct.unpack_from("<IQ", data, 1)
                    by_subscription[subscription] = (log_time, data[13:])
            ids = list(channels)
            received = {channels[ids[s]]["topic"]: payload for s, payload in by_subscription.items()}
            assert set(received) == set(topics)
            log_time, payload = received["/clvit/cmd_vel"]
            assert log_time == 1_700_000_000_000_000_000
            twist = RosMessages().typestore.deserialize_cdr(payload, "geometry_msgs/msg/TwistStamped").twist
            assert (twist.linear.x, twist.angular.z) == pytest.approx((0.4, 0.25))
        for i in range(1, 4):  # the viewer closed: publishing goes on
            publisher.frame(frame_result(i))
    finally:
        publisher.close()


def test_foxglove_port_in_use_is_a_clvit_error():
    from clvit.errors import ClvitError
    from clvit.live.publish import FramePublisher

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        with pytest.raises(ClvitError, match=f"--foxglove {busy.getsockname()[1]}: cannot serve"):
            FramePublisher("/clvit", foxglove_port=busy.getsockname()[1])
    finally:
        busy.close()


# --- clvit follow, end to end -------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A bright-pixel model (ONNX), a camera file, and a 20 fps video of a vertical line right of centre."""
    from clvit.checkpoint import ModelMeta
    from clvit.export import export_onnx

    root = tmp_path_factory.mktemp("follow")
    export_onnx(BrightPixels(), root / "bright.onnx", (96, 64), meta=ModelMeta(model="bright", width=96, height=64))
    w, h = 192, 108
    writer = cv2.VideoWriter(str(root / "line.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (w, h))
    for _ in range(200):
        image = np.full((h, w, 3), 25, np.uint8)
        cv2.line(image, (120, 0), (120, h - 1), (255, 255, 255), 4)
        writer.write(image)
    writer.release()
    # straight down, 1 m up, f = 100 px: metres = pixels / 100 (clvit.camera's hand-worked example)
    (root / "cam.yaml").write_text(
        "width: 192\nheight: 108\nfx: 100.0\nfy: 100.0\ncx: 95.5\ncy: 53.5\nmount: {height_m: 1.0, pitch_deg: 90}\n"
    )
    return root


def follow(*args, timeout=120, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "clvit", "follow", *map(str, args)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_follow_steers_by_mavlink_and_sigterm_sends_neutral(scene):
    port = free_port()
    link = receiver(port)
    proc = follow(
        scene / "line.mp4",
        "--weights",
        scene / "bright.onnx",
        "--camera",
        scene / "cam.yaml",
        "--mavlink",
        f"udpout:127.0.0.1:{port}",
        "--mavlink-rate",
        "20",
        "--json",
    )
    messages, end = [], time.monotonic() + 60
    while time.monotonic() < end:
        msg = link.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=0.1)
        if msg is not None:
            messages.append(msg)
            if sum(m.vx > 0 for m in messages) >= 10:
                break
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    messages += [m for m in receive_all(link, 0.5) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    link.close()
    assert proc.returncode == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    assert records[-1]["summary"]["stopped_by"] == "SIGTERM"
    assert records[-1]["summary"]["model_input"] == "96x64"  # bright.onnx's size
    frames = [r for r in records if "frame" in r]
    # the line is 24.5 px right of the camera centre: 0.245 m to the right (cross-track -0.245, REP 103)
    assert frames[-1]["cross_track_m"] == pytest.approx(-0.245, abs=0.03)
    assert frames[-1]["heading_error_rad"] == pytest.approx(0.0, abs=0.03)
    following = [m for m in messages if m.vx > 0]
    assert following and all(m.yaw_rate > 0 for m in following[3:])  # turn right: NED yaw rate positive
    last = messages[-1]
    assert (last.vx, last.vy, last.vz, last.yaw_rate) == (0.0, 0.0, 0.0, 0.0)
    assert set(frames[0]["latency_ms"]) == {"capture", "inference", "lines", "control", "total"}


def test_follow_records_and_outlives_a_vanished_mavlink_peer(scene, tmp_path):
    from mcap.reader import make_reader

    proc = follow(
        scene / "line.mp4",
        "--weights",
        scene / "bright.onnx",
        "--camera",
        scene / "cam.yaml",
        "--as-fast-as-possible",
        "--max-frames",
        "30",
        "--mavlink",
        f"udpout:127.0.0.1:{free_port()}",
        "--record",
        tmp_path / "out.mcap",
        "--ns",
        "rov1",
    )
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    with open(tmp_path / "out.mcap", "rb") as f:
        counts = {}
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/rov1/cmd_vel"] == 30 and counts["/rov1/image/compressed"] == 30


@pytest.mark.parametrize(
    "make_args,fragment",
    [
        (lambda s, p: ["/dev/video99"], "camera /dev/video99: no such device"),
        (lambda s, p: ["99"], "camera 99: not available"),
        (lambda s, p: [f"http://127.0.0.1:{p}/stream.mjpg", "--first-frame-timeout", "2"], "no frame within 2 s"),
        (
            lambda s, p: [s / "line.mp4", "--mavlink", "udpin:192.0.2.1:14550"],
            "--mavlink udpin:192.0.2.1:14550: cannot open",
        ),
        (lambda s, p: [s / "line.mp4", "--foxglove", str(p)], "cannot serve on 127.0.0.1 (Failed to bind port"),
        (lambda s, p: [s / "line.mp4", "--input-size", "480x270"], "bright.onnx: exported to run at"),
    ],
)
def test_follow_bad_input_is_one_error_line(scene, make_args, fragment, capsys):
    from clvit.cli import main

    silent = socket.socket()  # accepts connections, never says a word: a stream that sends nothing
    silent.bind(("127.0.0.1", 0))
    silent.listen(4)
    accepted = []
    threading.Thread(target=lambda: accepted.append(silent.accept()[0]), daemon=True).start()
    try:
        status = main(
            ["follow", *map(str, make_args(scene, silent.getsockname()[1])), "--weights", str(scene / "bright.onnx")]
        )
    finally:
        for connection in [*accepted, silent]:  # the stream ends, so its reader gives up too
            connection.close()
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert status == 2, err
    assert len(errors) == 1 and fragment in errors[0], err
    assert "Traceback" not in err
