"""The ROS topic layer: names, the one table in docs/ros.md, namespaces in `clvit detect`, and
bags of the earlier layout still readable."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from test_detect import bright_predictor, frame_with_line, read_bag, write_bag  # noqa: F401 (a fixture)

from clvit.errors import ClvitError
from clvit.ros_topics import ALL_TOPICS, BASE_FRAME, RosMessages, check_namespace, default_namespace, resolve_topic

ROOT = Path(__file__).resolve().parents[1]


def test_docs_table_lists_every_topic_with_its_type_units_and_frame():
    text = (ROOT / "docs" / "ros.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and re.fullmatch(r"`[a-z_/]+`", cells[0]):
            rows[cells[0].strip("`")] = cells
    assert set(rows) == {t.name for t in ALL_TOPICS}
    for topic in ALL_TOPICS:
        _, msgtype, _, units, frame, _ = rows[topic.name]
        assert msgtype == topic.msgtype.replace("/msg/", "/")
        assert units == (topic.units or "—")
        assert (BASE_FRAME in frame) == (topic.frame == BASE_FRAME)
        assert ("image" in frame) == (topic.frame == "image")


def test_names_are_relative_and_ros_conventional():
    for topic in ALL_TOPICS:
        assert not topic.name.startswith("/")
        if topic.msgtype == "sensor_msgs/msg/CompressedImage":
            assert topic.name.endswith("/compressed")  # image_transport lists it
        assert "deg" not in topic.units  # REP 103: radians


def test_two_cameras_do_not_collide():
    left, right = default_namespace("/cam_left/image_raw"), default_namespace("/cam_right/image_raw/compressed")
    assert resolve_topic(left, "mask") == "/cam_left/clvit/mask"
    assert resolve_topic(right, "mask") == "/cam_right/clvit/mask"


@pytest.mark.parametrize("bad", ["2cam", "a//b", "cam-1", "c am"])
def test_invalid_namespace_is_refused(bad):
    with pytest.raises(ClvitError, match="namespace"):
        check_namespace(bad)


def test_floor_line_pose_by_hand():
    # heading pi/2 (the line runs to the left), 1 m to its left: the direction is +y, its left
    # normal is -x, so the nearest point is (-1, 0) and the yaw quaternion is (0, 0, sin 45, cos 45)
    m = RosMessages()
    pose = m.floor_line(m.header(0, BASE_FRAME), math.pi / 2, 1.0).pose
    assert (pose.position.x, pose.position.y) == pytest.approx((-1.0, 0.0))
    assert (pose.orientation.z, pose.orientation.w) == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))


def test_ros1_messages_serialise_too():
    m = RosMessages(ros2=False)
    header = m.header(1_500_000_000, "cam")
    for topic, msg in m.navigation(
        header,
        {
            "heading_error_deg": 10.0,
            "lateral_offset_px": -3.0,
            "line_lost": False,
            "heading_error_rad": 0.1,
            "cross_track_m": 0.2,
        },
    ):
        assert m.typestore.deserialize_ros1(m.serialize(topic, msg), topic.msgtype) == msg
    marker = m.line(header, None)
    assert m.typestore.deserialize_ros1(m.serialize(ALL_TOPICS[2], marker), ALL_TOPICS[2].msgtype).action == 1


def test_detect_ns_and_old_layout_bags_are_still_input(tmp_path, bright_predictor):  # noqa: F811 (the fixture)
    from clvit.detect import run_detection

    old = write_bag(
        tmp_path / "old_clvit.bag",
        [frame_with_line(90, 110)] * 2,
        ros2=False,
        compressed=True,
        topics=("/clvit/overlay",),
    )  # what earlier versions wrote, an image topic still
    summary = run_detection(old, bright_predictor, tmp_path / "out", namespace="rov1/front", progress=False)
    assert summary.frames == 2 and summary.topic == "/clvit/overlay"
    topics = read_bag(tmp_path / "out" / "old_clvit_clvit.bag")
    assert "/rov1/front/line" in topics and all(t.startswith("/rov1/front/") for t in topics)
    with pytest.raises(ClvitError, match="namespace"):
        run_detection(old, bright_predictor, tmp_path / "out2", namespace="9lives", progress=False)
