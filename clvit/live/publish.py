"""What an operator sees and what a recording keeps: every processed frame on the ROS topics of
clvit.ros_topics (FOLLOW_TOPICS), as ROS 2 messages (CDR, `ros2msg` schemas), logged through one
foxglove-sdk context to any of its sinks:

- `--record out.mcap`: an MCAP file (written as `.out.mcap.partial`, renamed when closed, also
  after an error), readable by the `mcap` library (with mcap-ros2-support) and Foxglove.
- `--foxglove [PORT]`: Foxglove's live WebSocket server on 127.0.0.1.

The live view also has `annotations` (foxglove.ImageAnnotations, protobuf): the mask's outline,
the dominant line and the navigation values drawn over `image/compressed` in Foxglove's Image
panel. It stays out of the recording, which holds ROS 2 messages only (so ROS tools read it too).
Messages are built once per frame whatever the number of sinks; with none, nothing is built.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import ClvitError
from ..ros_topics import CAMERA, FOLLOW_TOPICS, LINE, MASK, RosMessages, Topic, resolve_topic

ANNOTATIONS = "annotations"
MAX_OUTLINE_POINTS = 2000  # per frame: keeps the annotation small however ragged the mask


class FramePublisher:
    name = "record/foxglove"

    def __init__(
        self, namespace: str, record: str | Path | None = None, foxglove_port: int | None = None, jpeg_quality: int = 80
    ):
        import foxglove

        self.messages = RosMessages(ros2=True)
        self.context = foxglove.Context()
        self.namespace, self.jpeg_quality = namespace, jpeg_quality
        self.mcap = self.server = None
        self.record_path = self.tmp_path = None
        if foxglove_port is not None:
            try:
                self.server = foxglove.start_server(
                    name="clvit follow", host="127.0.0.1", port=foxglove_port, context=self.context
                )
            except RuntimeError as e:
                raise ClvitError(
                    f"--foxglove {foxglove_port}: cannot serve on 127.0.0.1 ({str(e).removeprefix('FoxgloveError: ')})"
                ) from None
        if record is not None:
            self.record_path = Path(record)
            self.tmp_path = self.record_path.with_name(f".{self.record_path.name}.partial")
            try:
                self.record_path.parent.mkdir(parents=True, exist_ok=True)
                self.mcap = foxglove.open_mcap(
                    self.tmp_path,
                    allow_overwrite=True,
                    context=self.context,
                    channel_filter=lambda channel: channel.message_encoding == "cdr",
                )
            except (OSError, RuntimeError) as e:
                self.close_server()
                raise ClvitError(f"--record {self.record_path}: cannot write ({e})") from None
        self.channels = {
            topic: foxglove.Channel(
                resolve_topic(namespace, topic),
                message_encoding="cdr",
                context=self.context,
                schema=foxglove.Schema(
                    name=topic.msgtype, encoding="ros2msg", data=self.messages.definition(topic).encode()
                ),
            )
            for topic in FOLLOW_TOPICS
        }
        from foxglove.channels import ImageAnnotationsChannel

        self.annotations = ImageAnnotationsChannel(resolve_topic(namespace, ANNOTATIONS), context=self.context)

    @property
    def port(self) -> int | None:
        return None if self.server is None else self.server.port

    def command(self, command, failsafe, now_s, force=False) -> None:
        pass  # commands are published with their frame

    def frame(self, result) -> None:
        d = result.detection
        m = self.messages
        header = m.header(d.frame.stamp_ns, d.frame.frame_id)
        navigation = d.navigation.to_dict()
        messages: list[tuple[Topic, object]] = [
            (CAMERA, m.jpeg(header, d.frame.image, self.jpeg_quality)),
            (MASK, m.mask(header, d.mask)),
            (LINE, m.line(header, d.followed)),
            *m.navigation(header, navigation),
            *m.command(header, result.command, result.failsafe),
            *m.latency(result.latency_ms),
        ]
        log_time = d.frame.stamp_ns
        for topic, msg in messages:
            self.channels[topic].log(m.serialize(topic, msg), log_time=log_time)
        self.annotations.log(self._annotations(result), log_time=log_time)

    def _annotations(self, result):
        from foxglove.messages import (
            Color,
            ImageAnnotations,
            Point2,
            PointsAnnotation,
            PointsAnnotationType,
            TextAnnotation,
            Timestamp,
        )

        d = result.detection
        stamp = Timestamp(sec=d.frame.stamp_ns // 1_000_000_000, nsec=d.frame.stamp_ns % 1_000_000_000)
        green, red = Color(r=0.0, g=1.0, b=0.47, a=1.0), Color(r=1.0, g=0.16, b=0.16, a=1.0)
        points = []
        contours, _ = cv2.findContours(d.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        budget = MAX_OUTLINE_POINTS
        for contour in sorted(contours, key=len, reverse=True):
            if budget <= 0:
                break
            outline = contour[:budget, 0, :].astype(np.float64)
            budget -= len(outline)
            points.append(
                PointsAnnotation(
                    timestamp=stamp,
                    type=PointsAnnotationType.LineLoop,
                    thickness=2.0,
                    outline_color=green,
                    points=[Point2(x=float(x), y=float(y)) for x, y in outline],
                )
            )
        line = d.followed
        if line is not None:
            points.append(
                PointsAnnotation(
                    timestamp=stamp,
                    type=PointsAnnotationType.LineStrip,
                    thickness=4.0,
                    outline_color=red,
                    points=[Point2(x=line.x1, y=line.y1), Point2(x=line.x2, y=line.y2)],
                )
            )
        nav = d.navigation
        text = (
            "line lost"
            if nav.line_lost
            else f"heading {nav.heading_error_deg:+.1f} deg  offset {nav.lateral_offset_px:+.0f} px"
        )
        if result.failsafe:
            text += f"  NEUTRAL: {result.failsafe}"
        label = TextAnnotation(
            timestamp=stamp,
            position=Point2(x=10.0, y=30.0),
            text=text,
            font_size=24.0,
            text_color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
            background_color=Color(r=0.0, g=0.0, b=0.0, a=0.6),
        )
        return ImageAnnotations(points=points, texts=[label])

    def close_server(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    def close(self) -> None:
        self.close_server()
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
            os.replace(self.tmp_path, self.record_path)
