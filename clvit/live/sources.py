"""Where `clvit follow` gets its frames: a camera (index or device path), a stream URL that OpenCV
opens (RTSP/HTTP through FFmpeg; a GStreamer pipeline with an OpenCV built with GStreamer), a
video file, or a ROS bag. The readers are clvit.detect's; this module picks one and says how a
recording is paced: a video by its frame rate, a bag by its recorded message times, a camera or
stream by itself.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..detect import CaptureSource, Frame, FrameSource, open_source
from ..errors import ClvitError


def is_stream_url(text: str) -> bool:
    """rtsp://, http://, udp://... or a GStreamer pipeline ('... ! appsink')."""
    return "://" in text or " ! " in text


def check_file_source(text: str, topic: str | None = None) -> None:
    """Refuse a file SOURCE's mistakes (missing, an image, a wrong --topic) now, before a model
    loads for seconds; cameras and streams are left to open when the loop starts."""
    if not (is_stream_url(text) or text.startswith("/dev/") or (text.isdigit() and not Path(text).exists())):
        open_live_source(text, topic).close()


def open_live_source(text: str, topic: str | None = None) -> FrameSource:
    """The reader for SOURCE; ClvitError when it cannot be opened."""
    if is_stream_url(text):
        return CaptureSource(text, text, "stream")
    if text.startswith("/dev/"):
        if not os.path.exists(text):
            raise ClvitError(f"camera {text}: no such device")
        return CaptureSource(text, text, "camera")
    source = open_source(text, topic)
    if source.kind in ("image", "folder"):
        source.close()
        what = "an image" if source.kind == "image" else "a folder of images"
        raise ClvitError(f"{Path(text)}: {what}; follow needs a camera, stream, video or ROS bag")
    return source


def media_time_s(source: FrameSource, frame: Frame) -> float | None:
    """The frame's time on the recording's own clock (None for live sources, which pace themselves)."""
    if source.kind == "bag":
        return frame.bag_frame.bag_time_ns / 1e9
    if source.kind == "video":
        return frame.timestamp_s
    return None
