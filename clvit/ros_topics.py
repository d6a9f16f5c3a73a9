"""The ROS topics clvit writes: one definition of each topic (name, message type, units, frame)
and of its messages, shared by the bags of `clvit detect` and the MCAP recording and live view of
`clvit follow`.

1. Names are relative (`mask`, `line`, ...) and resolved under a namespace (`resolve_topic`), so
   two cameras do not collide and a user remaps them with `--ns`. `default_namespace` puts a
   bag's detections next to its camera: `/cam_left/image_raw/compressed` -> `/cam_left/clvit`.
2. Every value has a standard message type any ROS install decodes (no package to build); images
   and geometry carry a header with the frame's stamp and a frame_id, the image's optical frame
   for image quantities and `base_link` for the vehicle's (REP 103: x forward, y left, z up).
3. `RosMessages` builds them with a rosbags typestore (ROS 2 Humble or ROS 1 Noetic types) and
   serialises them (CDR for ROS 2 and MCAP, ROS 1 serialisation for ROS 1 bags).

Angles are in radians (REP 103). The pixel heading error is measured in the camera's optical
frame (x right, y down, z along the view): positive is a positive rotation about its z axis, i.e.
the line leans to the right as it goes up the image, so its sign is clvit.navigation's
`heading_error_deg`: a line at angle_deg 120 gives +30 deg = +0.5236 rad. std_msgs has no stamped
scalar: the scalar topics are written at the frame's time (bag / MCAP log time = the frame's
stamp), next to the stamped `line` of the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

BASE_FRAME = "base_link"
DEFAULT_NAMESPACE = "clvit"


@dataclass(frozen=True)
class Topic:
    name: str  # relative to the namespace
    msgtype: str
    units: str
    frame: str  # "image" (the camera's optical frame_id), BASE_FRAME, or "" for unstamped messages
    content: str


MASK = Topic("mask", "sensor_msgs/msg/Image", "px", "image", "mono8, 255 = caveline, at the frame's resolution")
OVERLAY = Topic(
    "overlay/compressed",
    "sensor_msgs/msg/CompressedImage",
    "px",
    "image",
    "JPEG: the frame with the mask tinted and the lines drawn",
)
CAMERA = Topic(
    "image/compressed", "sensor_msgs/msg/CompressedImage", "px", "image", "JPEG of the camera frame the detector ran on"
)
LINE = Topic(
    "line",
    "visualization_msgs/msg/ImageMarker",
    "px",
    "image",
    "the line the signal follows (clvit.navigation's choice, in detect and follow alike) as a "
    "LINE_STRIP of two image points (z = 0); action REMOVE when there is none",
)
HEADING = Topic(
    "navigation/heading_error",
    "std_msgs/msg/Float64",
    "rad",
    "",
    "smoothed heading error in the image, + = line leans right going up; NaN when lost",
)
OFFSET = Topic(
    "navigation/lateral_offset",
    "std_msgs/msg/Float64",
    "px",
    "",
    "smoothed lateral offset from the image centre, + = line right of centre; NaN when lost",
)
LOST = Topic("navigation/line_lost", "std_msgs/msg/Bool", "", "", "true while the line is lost")
FLOOR_LINE = Topic(
    "navigation/floor_line",
    "geometry_msgs/msg/PoseStamped",
    "m, rad",
    BASE_FRAME,
    "with a camera model: the line on the floor; position = its point nearest the vehicle, "
    "yaw = heading error (+ = line turns left), cross-track = the position's distance, "
    "+ to the left; not written while lost",
)
CMD_VEL = Topic(
    "cmd_vel",
    "geometry_msgs/msg/TwistStamped",
    "m/s, rad/s",
    BASE_FRAME,
    "the command sent: linear.x surge, linear.y sway (+ left), linear.z 0 (hold depth), "
    "angular.z yaw rate (+ counter-clockwise)",
)
MODE = Topic(
    "control/mode",
    "std_msgs/msg/String",
    "",
    "",
    "follow, hold, stopped, or 'neutral: <reason>' while the fail-safe holds the vehicle",
)
LATENCY_STAGES = ("capture", "inference", "lines", "control", "total")
LATENCY = {
    stage: Topic(
        f"latency/{stage}",
        "std_msgs/msg/Float64",
        "s",
        "",
        f"latency of the {stage} stage of this frame" if stage != "total" else "frame captured -> command sent",
    )
    for stage in LATENCY_STAGES
}

DETECT_TOPICS = (MASK, OVERLAY, LINE, HEADING, OFFSET, LOST)
FOLLOW_TOPICS = (CAMERA, MASK, LINE, HEADING, OFFSET, LOST, FLOOR_LINE, CMD_VEL, MODE, *LATENCY.values())
ALL_TOPICS = tuple(dict.fromkeys(DETECT_TOPICS + FOLLOW_TOPICS))


def resolve_topic(namespace: str, topic: Topic | str) -> str:
    """The absolute name of `topic` under `namespace` ('' or '/' = the root).

    >>> resolve_topic("cam_left/clvit", LINE), resolve_topic("/", "cmd_vel")
    ('/cam_left/clvit/line', '/cmd_vel')
    """
    name = topic.name if isinstance(topic, Topic) else topic
    namespace = namespace.strip("/")
    return f"/{namespace}/{name}" if namespace else f"/{name}"


def default_namespace(image_topic: str | None) -> str:
    """`clvit` under the namespace of a camera's image topic (its transport suffix dropped).

    >>> default_namespace("/cam_left/image_raw/compressed"), default_namespace("/image"), default_namespace(None)
    ('/cam_left/clvit', '/clvit', '/clvit')
    """
    if not image_topic:
        return "/" + DEFAULT_NAMESPACE
    parts = [p for p in image_topic.split("/") if p]
    if parts and parts[-1] in ("compressed", "theora", "compressedDepth", "ffmpeg"):
        parts = parts[:-1]
    return "/" + "/".join(parts[:-1] + [DEFAULT_NAMESPACE])


def check_namespace(namespace: str) -> str:
    """The namespace if ROS accepts it (letters, digits, _ and / separators, no part starting
    with a digit), else ClvitError."""
    from .errors import ClvitError

    parts = [p for p in namespace.strip("/").split("/")] if namespace.strip("/") else []
    for part in parts:
        if not part or not (part[0].isalpha() or part[0] == "_") or not all(c.isalnum() or c == "_" for c in part):
            raise ClvitError(
                f"namespace {namespace!r}: ROS names are letters, digits and _ separated by /, "
                "each part starting with a letter or _"
            )
    return namespace


class RosMessages:
    """clvit's messages built with the ROS 2 Humble (`ros2=True`) or ROS 1 Noetic types."""

    def __init__(self, ros2: bool = True):
        from rosbags.typesys import Stores, get_typestore

        self.ros2 = ros2
        self.typestore = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        self.types = self.typestore.types
        self.seq = 0  # ROS 1 header sequence number

    # --- encoding -------------------------------------------------------------------------
    def serialize(self, topic: Topic, msg) -> bytes:
        if self.ros2:
            return bytes(self.typestore.serialize_cdr(msg, topic.msgtype))
        return bytes(self.typestore.serialize_ros1(msg, topic.msgtype))

    def definition(self, topic: Topic) -> str:
        """The message definition text (ros2msg / ROS 1 msg, with its dependencies) for schemas."""
        return self.typestore.generate_msgdef(topic.msgtype, ros_version=2 if self.ros2 else 1)[0]

    # --- messages -------------------------------------------------------------------------
    def header(self, stamp_ns: int, frame_id: str):
        stamp = self.types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        if self.ros2:
            return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        return self.types["std_msgs/msg/Header"](seq=self.seq, stamp=stamp, frame_id=frame_id)

    def mask(self, header, mask: np.ndarray):
        h, w = mask.shape
        return self.types["sensor_msgs/msg/Image"](
            header=header,
            height=h,
            width=w,
            encoding="mono8",
            is_bigendian=0,
            step=w,
            data=(mask > 0).astype(np.uint8).ravel() * np.uint8(255),
        )

    def jpeg(self, header, image_rgb: np.ndarray, quality: int = 90):
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        return self.types["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg", data=jpeg.ravel())

    def line(self, header, dominant, width_px: float = 4.0):
        """ImageMarker LINE_STRIP through a line's ends (a clvit.lines.Line), or a REMOVE marker
        when there is none, so viewers clear the last one."""
        t = self.types
        marker = t["visualization_msgs/msg/ImageMarker"]
        point, colour = t["geometry_msgs/msg/Point"], t["std_msgs/msg/ColorRGBA"]
        points = (
            []
            if dominant is None
            else [
                point(x=float(dominant.x1), y=float(dominant.y1), z=0.0),
                point(x=float(dominant.x2), y=float(dominant.y2), z=0.0),
            ]
        )
        red = colour(r=1.0, g=0.16, b=0.16, a=1.0)
        return marker(
            header=header,
            ns="clvit",
            id=0,
            type=marker.LINE_STRIP,
            action=marker.ADD if dominant is not None else marker.REMOVE,
            position=point(x=0.0, y=0.0, z=0.0),
            scale=width_px,
            outline_color=red,
            filled=0,
            fill_color=colour(r=0.0, g=0.0, b=0.0, a=0.0),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            points=points,
            outline_colors=[],
        )

    def navigation(self, header, navigation: dict) -> list[tuple[Topic, object]]:
        """The navigation signal (clvit.navigation.NavigationState.to_dict() fields) as one typed
        message per value; with a metric signal (heading_error_rad, cross_track_m) also the floor
        line in base_link."""
        t = self.types
        heading_deg, offset_px = navigation.get("heading_error_deg"), navigation.get("lateral_offset_px")
        heading_rad = math.nan if heading_deg is None else math.radians(heading_deg)
        out = [
            (HEADING, t["std_msgs/msg/Float64"](data=heading_rad)),
            (OFFSET, t["std_msgs/msg/Float64"](data=math.nan if offset_px is None else float(offset_px))),
            (LOST, t["std_msgs/msg/Bool"](data=bool(navigation["line_lost"]))),
        ]
        floor_heading_rad, cross_track_m = navigation.get("heading_error_rad"), navigation.get("cross_track_m")
        if floor_heading_rad is not None and cross_track_m is not None:
            out.append(
                (FLOOR_LINE, self.floor_line(self._restamped(header, BASE_FRAME), floor_heading_rad, cross_track_m))
            )
        return out

    def floor_line(self, header, heading_error_rad: float, cross_track_m: float):
        """PoseStamped: position = the line's point nearest the vehicle (cross-track along the
        line's left normal), orientation = the line's direction (yaw about z)."""
        t = self.types
        s, c = math.sin(heading_error_rad), math.cos(heading_error_rad)
        position = t["geometry_msgs/msg/Point"](x=-cross_track_m * s, y=cross_track_m * c, z=0.0)
        half = heading_error_rad / 2
        orientation = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
        return t["geometry_msgs/msg/PoseStamped"](
            header=header, pose=t["geometry_msgs/msg/Pose"](position=position, orientation=orientation)
        )

    def command(self, header, command, failsafe: str | None = None) -> list[tuple[Topic, object]]:
        """cmd_vel (TwistStamped in base_link) and control/mode of a clvit.control.Command."""
        t = self.types
        vector = t["geometry_msgs/msg/Vector3"]
        twist = t["geometry_msgs/msg/Twist"](
            linear=vector(x=float(command.surge_m_s), y=float(command.sway_m_s), z=0.0),
            angular=vector(x=0.0, y=0.0, z=float(command.yaw_rate_rad_s)),
        )
        mode = f"neutral: {failsafe}" if failsafe else command.mode
        return [
            (CMD_VEL, t["geometry_msgs/msg/TwistStamped"](header=self._restamped(header, BASE_FRAME), twist=twist)),
            (MODE, t["std_msgs/msg/String"](data=mode)),
        ]

    def latency(self, latency_ms: dict) -> list[tuple[Topic, object]]:
        return [
            (LATENCY[stage], self.types["std_msgs/msg/Float64"](data=float(latency_ms[stage]) / 1000.0))
            for stage in LATENCY_STAGES
            if latency_ms.get(stage) is not None
        ]

    def detection(
        self, header, mask: np.ndarray, overlay_rgb: np.ndarray, dominant, navigation: dict
    ) -> list[tuple[Topic, object]]:
        """What `clvit detect` writes per frame (DETECT_TOPICS, plus the floor line when metric)."""
        return [
            (MASK, self.mask(header, mask)),
            (OVERLAY, self.jpeg(header, overlay_rgb)),
            (LINE, self.line(header, dominant)),
            *self.navigation(header, navigation),
        ]

    def _restamped(self, header, frame_id: str):
        if self.ros2:
            return self.types["std_msgs/msg/Header"](stamp=header.stamp, frame_id=frame_id)
        return self.types["std_msgs/msg/Header"](seq=header.seq, stamp=header.stamp, frame_id=frame_id)
