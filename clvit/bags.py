"""ROS 1 / ROS 2 bags with the pure-Python `rosbags` library (no ROS install needed): read the
frames of an image topic, write the detections to a new bag a ROS user can replay next to it.

Detections go on their own topics (clvit.ros_topics: names relative to a namespace, by default
`clvit` next to the camera's topic, e.g. /camera/clvit/mask), stamped with the input message's
header and written at the input message's bag time, so `rosbag play in.bag out.bag` (ROS 1) or
`ros2 bag play in/ out/` (ROS 2) lines them up with the camera. A ROS 2 bag is written with
metadata version 8 (which ROS 2 Humble reads) in the input's storage (mcap stays mcap).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import ClvitError, quote_path
from .io import check_image_size, decode_image_bytes
from .ros_topics import DEFAULT_NAMESPACE, RosMessages, resolve_topic

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
HUMBLE_METADATA_VERSION = 8  # version 9 writes offered_qos_profiles as a list, which Humble cannot read


ROS2_STORAGE_SUFFIXES = (".db3", ".mcap")
UNFINISHED_ROS1 = ".bag.active"  # what `rosbag record` writes to until it stops cleanly


def is_bag(path: Path) -> bool:
    """A ROS 1 .bag file (or an unfinished .bag.active), a ROS 2 storage file (.db3, .mcap)
    on its own, or a ROS 2 bag folder (metadata.yaml, or storage files without it: a recording
    that did not finish)."""
    if path.is_file():
        return path.suffix in (".bag", *ROS2_STORAGE_SUFFIXES) or path.name.endswith(UNFINISHED_ROS1)
    return path.is_dir() and ((path / "metadata.yaml").is_file() or bool(_storage_files(path)))


def _storage_files(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.iterdir() if p.suffix in ROS2_STORAGE_SUFFIXES and p.is_file() and not p.name.startswith(".")
    )


def _bag_to_open(path: Path) -> Path:
    """What rosbags opens for `path`: a ROS 2 bag's folder when it has metadata.yaml, else a
    lone storage file itself; ClvitError for a recording that did not finish."""
    if path.name.endswith(UNFINISHED_ROS1):
        raise ClvitError(
            f"{quote_path(path)}: a ROS 1 recording that did not finish (no index); run "
            f"'rosbag reindex {path.name}' and rename it to {path.name[: -len('.active')]}"
        )
    if path.is_file() and path.suffix in ROS2_STORAGE_SUFFIXES:
        return path.parent if (path.parent / "metadata.yaml").is_file() else path
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        files = _storage_files(path)
        if len(files) == 1:
            return files[0]
        raise ClvitError(
            f"{quote_path(path)}: a ROS 2 bag folder without metadata.yaml (a recording that did "
            f"not finish?) and {len(files)} storage files; run 'ros2 bag reindex {path.name}', or "
            "give one of the files"
        )
    return path


@dataclass
class BagFrame:
    image: np.ndarray  # RGB uint8
    bag_time_ns: int
    stamp_ns: int  # header stamp, or the bag time when the header has none
    frame_id: str


class BagSource:
    """The frames of one image topic (sensor_msgs/Image or CompressedImage) of a bag."""

    def __init__(self, path: str | Path, topic: str | None = None):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        path = _bag_to_open(Path(path))
        self.path = path
        if path.is_dir():  # a bag's metadata is outside YAML too: bounded before rosbags parses it
            from .io import load_yaml

            load_yaml(path / "metadata.yaml", "ROS 2 bag metadata")
        try:
            # ROS 2 bags may lack message definitions: decode those with the Humble types
            self.reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as e:  # rosbags raises several reader error classes
            hint = "; a recording that did not finish may need 'ros2 bag reindex'" if path.suffix == ".mcap" else ""
            raise ClvitError(
                f"{quote_path(path)}: not a readable ROS bag "
                f"({str(e).splitlines()[0] if str(e) else type(e).__name__}){hint}"
            ) from None
        self.is_ros2 = self.reader.is2
        self.is_mcap = self.is_ros2 and (path.suffix == ".mcap" or any(path.glob("*.mcap")))
        image_topics = sorted({c.topic for c in self.reader.connections if c.msgtype in IMAGE_TYPES})
        listing = _topic_list(self.reader, image_topics)  # before a close empties the connections
        if topic is None:
            if len(image_topics) != 1:
                self.close()
                what = "no image topics" if not image_topics else "several image topics"
                raise ClvitError(f"{quote_path(path)}: {what} ({listing}); choose one with --topic")
            topic = image_topics[0]
        if topic not in image_topics:
            self.close()
            raise ClvitError(f"{quote_path(path)}: no image topic {topic!r} (available image topics: {listing})")
        self.topic = topic
        self.connections = [c for c in self.reader.connections if c.topic == topic]
        self.total = sum(c.msgcount for c in self.connections)
        if not self.total:
            self.close()
            raise ClvitError(f"{quote_path(path)}: image topic {topic!r} has no messages")
        self.fps = self._camera_rate_hz()

    def _camera_rate_hz(self, messages: int = 200) -> float | None:
        """The image topic's rate from the median interval of its first messages' bag times:
        one late message (or another topic's) does not change it, as it would a rate from the
        whole bag's duration."""
        times = []
        for _, bag_time_ns, _ in self._messages():
            times.append(bag_time_ns)
            if len(times) >= messages:
                break
        intervals = np.diff(np.sort(np.array(times, np.int64)))
        intervals = intervals[intervals > 0]
        return float(1e9 / np.median(intervals)) if len(intervals) else None

    def _messages(self) -> Iterator[tuple]:
        """The topic's (connection, bag time, raw bytes); a damaged bag's read error is a ClvitError."""
        messages = self.reader.messages(connections=self.connections)
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as e:  # rosbags, SQLite and MCAP readers raise their own kinds
                detail = str(e).splitlines()[0][:200] if str(e) else ""
                raise ClvitError(
                    f"{quote_path(self.path)}: damaged bag, reading {self.topic} stopped "
                    f"({type(e).__name__}{': ' + detail if detail else ''})"
                ) from None
            yield item

    def frames(self, every: int = 1) -> Iterator[tuple[int, BagFrame]]:
        """(message index, frame) of every `every`-th message; skipped ones are not decoded."""
        for index, (connection, bag_time_ns, raw) in enumerate(self._messages()):
            if index % every:
                continue
            try:
                msg = self.reader.deserialize(raw, connection.msgtype)
                image = image_message_to_rgb(msg)
            except ClvitError as e:
                raise ClvitError(f"{quote_path(self.path)}: {self.topic} at t={bag_time_ns} ns: {e}") from None
            except Exception as e:
                raise ClvitError(
                    f"{quote_path(self.path)}: {self.topic} at t={bag_time_ns} ns: cannot decode "
                    f"message ({type(e).__name__}: {e})"
                ) from None
            stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            yield index, BagFrame(image, bag_time_ns, stamp_ns or bag_time_ns, msg.header.frame_id)

    def close(self) -> None:
        self.reader.close()


def _topic_list(reader, image_topics: list[str]) -> str:
    if image_topics:
        return ", ".join(image_topics)
    others = sorted({f"{c.topic} [{c.msgtype}]" for c in reader.connections})
    return "none; the bag has " + (", ".join(others) if others else "no topics at all")


_DIRECT = {
    "rgb8": None,
    "bgr8": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "mono8": cv2.COLOR_GRAY2RGB,
    "8UC1": cv2.COLOR_GRAY2RGB,
    "8UC3": cv2.COLOR_BGR2RGB,
    "bayer_rggb8": cv2.COLOR_BayerRGGB2RGB,
    "bayer_bggr8": cv2.COLOR_BayerBGGR2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGBRG2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGRBG2RGB,
}


def image_message_to_rgb(msg) -> np.ndarray:
    """RGB uint8 HxWx3 from a sensor_msgs/Image (8-bit colour/grey/Bayer, 16-bit grey) or a
    sensor_msgs/CompressedImage (JPEG/PNG)."""
    if hasattr(msg, "format"):  # CompressedImage
        return decode_image_bytes(bytes(msg.data), f"compressed image ({msg.format!r})")
    encoding, height, width, step = msg.encoding, msg.height, msg.width, msg.step
    check_image_size(width, height, "image message")
    data = np.frombuffer(bytes(msg.data), np.uint8)
    grey16 = encoding in ("mono16", "16UC1")
    if encoding not in _DIRECT and not grey16:
        raise ClvitError(
            f"image encoding {encoding!r} not supported (use one of {', '.join(list(_DIRECT) + ['mono16', '16UC1'])})"
        )
    channels = (
        2 if grey16 else 4 if encoding in ("rgba8", "bgra8") else 3 if encoding in ("rgb8", "bgr8", "8UC3") else 1
    )
    if step < width * channels or data.size < height * step:
        raise ClvitError(f"image message is truncated ({data.size} bytes for {width}x{height} {encoding})")
    if grey16:
        rows = data[: height * step].reshape(height, step)[:, : width * 2]
        grey = rows.copy().view(">u2" if msg.is_bigendian else "<u2").reshape(height, width)
        grey = cv2.normalize(grey.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
    rows = data[: height * step].reshape(height, step)[:, : width * channels]
    image = rows.reshape(height, width, channels) if channels > 1 else rows.reshape(height, width)
    code = _DIRECT[encoding]
    return np.ascontiguousarray(image) if code is None else cv2.cvtColor(image, code)


class DetectionBagWriter:
    """A new bag (ROS 1 if the input was ROS 1, else ROS 2) with the detection topics. Written
    in a hidden staging folder and moved to `path` on close, also after an error, so the frames
    processed so far survive as a complete, indexed bag. The bag keeps its final name while it
    is written (a ROS 2 bag names its data file after its folder: <name>/<name>.db3)."""

    def __init__(self, path: str | Path, ros2: bool, namespace: str = "/" + DEFAULT_NAMESPACE, mcap: bool = False):
        self.path = Path(path)
        self.ros2 = ros2
        self.staging = self.path.with_name(f".{self.path.name}.partial")
        _remove(self.staging)
        self.staging.mkdir(parents=True)
        self.tmp_path = self.staging / self.path.name
        self.messages = RosMessages(ros2)
        if ros2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.writer = Writer(
                self.tmp_path,
                version=HUMBLE_METADATA_VERSION,
                storage_plugin=StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3,
            )
        else:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(self.tmp_path)
        self.writer.open()
        self.namespace = namespace
        self.connections: dict = {}

    def write(self, frame: BagFrame, mask: np.ndarray, overlay_rgb: np.ndarray, dominant, navigation: dict) -> None:
        """One frame's detections: mask (uint8 {0,1}), overlay (RGB), dominant Line or None,
        navigation fields (NavigationState.to_dict())."""
        header = self.messages.header(frame.stamp_ns, frame.frame_id)
        for topic, msg in self.messages.detection(header, mask, overlay_rgb, dominant, navigation):
            if topic not in self.connections:  # the floor line only appears with a camera model
                self.connections[topic] = self.writer.add_connection(
                    resolve_topic(self.namespace, topic), topic.msgtype, typestore=self.messages.typestore
                )
            self.writer.write(self.connections[topic], frame.bag_time_ns, self.messages.serialize(topic, msg))
        self.messages.seq += 1

    def close(self) -> Path:
        self.writer.close()
        _remove(self.path)
        self.tmp_path.rename(self.path)
        self.staging.rmdir()
        return self.path


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
