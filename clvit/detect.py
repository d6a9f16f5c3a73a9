"""Frames in (image, folder, video, camera, ROS bag) -> masks, lines, overlays and the navigation
signal out.

    >>> from clvit.detect import run_detection
    >>> from clvit.inference import Predictor
    >>> predictor = Predictor.from_weights("best.safetensors")                # doctest: +SKIP
    >>> summary = run_detection("dive.mp4", predictor, "out/")                # doctest: +SKIP

Outputs in the folder, every picture at the frame's own resolution:

- masks/<name>.png      the binary mask (255 = caveline)
- overlays/<name>.jpg   the frame, mask tinted, the followed line drawn, heading and offset printed
- lines.jsonl           one JSON object per frame, appended and flushed frame by frame so an
                        interrupted run keeps what it has done
- overlay.mp4           for a video, camera or bag input
- <bag>_clvit.bag / <bag>_clvit/   for a ROS 1 / ROS 2 bag input (see clvit.bags)

<name> is the image's stem for images and folders, the zero-padded frame number otherwise.

Each frame goes through three stages, each in its own thread, so that decoding and writing
overlap with the model instead of waiting for it:

1. Read (`read_ahead`): the source decodes frames ahead of the model, at most `READ_AHEAD`.
2. Infer (the calling thread): the model's probability map (`clvit.inference.Predictor`), with
   as many frames in the model at once as the predictor has streams.
3. Write (`InOrderWorker`, at most `WRITE_BEHIND` frames queued): the lines to steer by and the
   followed line (`clvit.navigation.steer`, which `clvit follow` and `clvit sim` use), the navigation
   filter, the overlay, masks/, overlays/, the video, the bag and lines.jsonl, frame after frame
   in input order. The outputs are those of running the stages one after the other.

An error in any stage stops the run with it (the CLI's one `error:` line) after the frames
before it are written; so does Ctrl-C. What is written is whole: lines.jsonl line by line, the
pictures and the video renamed into place.

A folder that already holds these outputs (an earlier run) is refused unless `overwrite=True`
(`--overwrite`), which first removes the earlier run's outputs: a re-run that fails part-way
never leaves old results mixed with new ones, nor erases them unasked. Other files in the
folder are left alone.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .errors import ClvitError, quote_path
from .io import IMAGE_SUFFIXES, MAX_IMAGE_PIXELS, check_image_size, list_images, make_folder, read_image, write_image
from .lines import Line, LineParams, LineResult
from .navigation import NavigationFilter, NavigationParams, NavigationState, steer

VIDEO_FOURCC = "mp4v"


@dataclass
class Frame:
    index: int  # position in the input, counting skipped frames
    image: np.ndarray  # RGB uint8 HxWx3
    name: str  # file name stem for outputs
    source: str
    timestamp_s: float | None = None
    bag_frame: object | None = None  # clvit.bags.BagFrame for bag inputs


# --- inputs ----------------------------------------------------------------------------


class FrameSource:
    """Base: `kind`, `total` (frames, or None when unknown), `frames(every)`, `close()`."""

    kind = "?"
    total: int | None = None
    fps: float | None = None

    def frames(self, every: int = 1) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class ImageSource(FrameSource):
    """One image, or a folder's images. In a folder an unreadable file (a broken download, a
    macOS '._' file) is skipped with a warning and counted in `skipped`; a lone image is not."""

    def __init__(self, paths: list[Path], kind: str):
        self.paths, self.kind, self.total = paths, kind, len(paths)
        self.skipped: list[str] = []

    def frames(self, every: int = 1) -> Iterator[Frame]:
        from tqdm import tqdm

        used: set[str] = set()
        for index, path in enumerate(self.paths):
            if index % every:
                continue
            try:
                image = read_image(path)
            except ClvitError as e:
                if self.kind != "folder":
                    raise
                self.skipped.append(str(path))
                tqdm.write(f"warning: skipped {e}", file=sys.stderr)  # the message names the file
                continue
            name = path.stem if path.stem not in used else f"{path.stem}_{path.suffix.lstrip('.')}"
            used.add(name)
            yield Frame(index, image, name, str(path))


class CaptureSource(FrameSource):
    """A video file or a camera, through cv2.VideoCapture."""

    def __init__(self, target: str | int, label: str, kind: str):
        self.kind, self.label = kind, label
        # OpenCV and FFmpeg print their own warnings for a missing camera or a broken file;
        # the ClvitError below says it in one line
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        log_level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            self.capture = cv2.VideoCapture(target)
        finally:
            cv2.utils.logging.setLogLevel(log_level)
        if not self.capture.isOpened():
            if kind == "camera":
                raise ClvitError(f"camera {target}: not available (no such device, or it is busy)")
            raise ClvitError(f"{quote_path(label)}: not a readable video (unknown format, corrupt, or no codec)")
        width, height = (int(self.capture.get(p) or 0) for p in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT))
        if width * height > MAX_IMAGE_PIXELS:  # a size of 0 is unknown until the first frame
            self.capture.release()
            check_image_size(width, height, label, "video frame")
        count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.total = count if kind == "video" and count > 0 else None
        fps = self.capture.get(cv2.CAP_PROP_FPS) or 0.0
        self.fps = fps if 0 < fps < 1000 else None

    def frames(self, every: int = 1) -> Iterator[Frame]:
        index = 0
        while True:
            if index % every:
                if not self.capture.grab():  # skipped frames are not decoded
                    return
                index += 1
                continue
            ok, bgr = self.capture.read()
            if not ok or bgr is None:
                if index == 0:
                    raise ClvitError(f"{quote_path(self.label)}: no frame could be read")
                return
            if self.kind == "camera":
                timestamp = time.time()
            else:
                position_ms = self.capture.get(cv2.CAP_PROP_POS_MSEC)
                timestamp = index / self.fps if self.fps else position_ms / 1000.0
            yield Frame(index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"{index:06d}", self.label, round(timestamp, 6))
            index += 1

    def close(self) -> None:
        self.capture.release()


class RosbagSource(FrameSource):
    kind = "bag"

    def __init__(self, path: Path, topic: str | None):
        from .bags import BagSource

        self.bag = BagSource(path, topic)
        self.total, self.topic, self.is_ros2 = self.bag.total, self.bag.topic, self.bag.is_ros2
        self.path = self.bag.path
        self.fps = self.bag.fps  # the camera's rate, from the image topic's own messages

    def frames(self, every: int = 1) -> Iterator[Frame]:
        for index, bag_frame in self.bag.frames(every):
            yield Frame(index, bag_frame.image, f"{index:06d}", str(self.path), bag_frame.stamp_ns / 1e9, bag_frame)

    def close(self) -> None:
        self.bag.close()


def open_source(input: str | os.PathLike, topic: str | None = None) -> FrameSource:
    """Pick the reader for INPUT: digits = camera index, a ROS bag (.bag file, ROS 2 bag folder),
    an image file, a folder of images, otherwise a video file."""
    from .bags import is_bag

    text = str(input)
    if text.isdigit() and not Path(text).exists():
        return CaptureSource(int(text), f"camera:{text}", "camera")
    path = Path(text)
    if not path.exists():
        raise ClvitError(f"{quote_path(path)}: no such file or folder")
    if is_bag(path):
        return RosbagSource(path, topic)
    if topic is not None:
        raise ClvitError(f"{quote_path(path)}: --topic is for ROS bags, and this is not one")
    if path.is_dir():
        images = list_images(path)
        if not images:
            raise ClvitError(
                f"{quote_path(path)}: no images in this folder ({', '.join(IMAGE_SUFFIXES)}) and not a ROS 2 bag"
            )
        return ImageSource(images, "folder")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return ImageSource([path], "image")
    return CaptureSource(str(path), str(path), "video")


# --- pictures --------------------------------------------------------------------------

MASK_TINT_RGB = (0, 255, 120)
DOMINANT_RGB = (255, 40, 40)
OTHER_LINE_RGB = (255, 210, 0)


def draw_overlay(
    image_rgb: np.ndarray,
    mask: np.ndarray,
    result: LineResult,
    navigation: NavigationState | None = None,
    followed: Line | None = None,
) -> np.ndarray:
    """The frame with the mask tinted, the other lines thin, the followed line (by default the
    dominant one) thick, and the heading error / lateral offset (or 'line lost') printed top
    left. RGB uint8, same size."""
    overlay = image_rgb.copy()
    if overlay.ndim == 2:
        overlay = cv2.cvtColor(overlay, cv2.COLOR_GRAY2RGB)
    on = mask > 0
    overlay[on] = (0.45 * np.array(MASK_TINT_RGB) + 0.55 * overlay[on]).astype(np.uint8)
    h, w = overlay.shape[:2]
    scale = max(0.35, min(w, h) / 540)  # line and text sizes follow the frame size
    thick = followed if followed is not None else result.dominant
    for line in result.lines:
        if line is thick:
            continue
        cv2.line(
            overlay,
            (round(line.x1), round(line.y1)),
            (round(line.x2), round(line.y2)),
            OTHER_LINE_RGB,
            max(1, round(2 * scale)),
            cv2.LINE_AA,
        )
    if thick is not None:
        d = thick
        cv2.line(
            overlay,
            (round(d.x1), round(d.y1)),
            (round(d.x2), round(d.y2)),
            DOMINANT_RGB,
            max(2, round(4 * scale)),
            cv2.LINE_AA,
        )
    if navigation is not None and not navigation.line_lost:
        text = f"heading {navigation.heading_error_deg:+.1f} deg  offset {navigation.lateral_offset_px:+.0f} px"
    elif navigation is not None:
        text = "line lost"
    elif result.dominant is not None:
        text = f"angle {result.dominant.angle_deg:.1f} deg  offset {result.dominant.offset_px:+.0f} px"
    else:
        text = "no line"
    origin = (round(10 * scale), round(30 * scale))
    font_scale, thickness = 0.8 * scale, max(1, round(2 * scale))
    cv2.putText(overlay, text, origin, cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(overlay, text, origin, cv2.FONT_HERSHEY_SIMPLEX, font_scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return overlay


class OverlayVideo:
    """An mp4 of overlays, written under a temporary name and renamed when closed (also after
    an error, so the frames done so far form a playable video)."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps = path, fps
        self.tmp_path = path.with_name(f".{path.stem}.partial{path.suffix}")
        self.writer = None
        self.size = None

    def write(self, overlay_rgb: np.ndarray) -> None:
        h, w = overlay_rgb.shape[:2]
        if self.writer is None:
            self.size = (w, h)
            self.writer = cv2.VideoWriter(
                str(self.tmp_path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), self.fps, self.size
            )
            if not self.writer.isOpened():
                raise ClvitError(f"{quote_path(self.path)}: OpenCV cannot write {VIDEO_FOURCC} video here")
        if (w, h) != self.size:  # a bag may change resolution; a video cannot
            overlay_rgb = cv2.resize(overlay_rgb, self.size, interpolation=cv2.INTER_AREA)
        self.writer.write(cv2.cvtColor(overlay_rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> Path | None:
        if self.writer is None:
            return None
        self.writer.release()
        os.replace(self.tmp_path, self.path)
        return self.path


# --- stages in threads -----------------------------------------------------------------

READ_AHEAD = 4  # frames decoded ahead of the model: enough to ride out a slow decode, little memory
WRITE_BEHIND = 4  # frames waiting for their outputs

_END = object()


class _Failed:
    def __init__(self, error: BaseException):
        self.error = error


def _put_unless(stop: threading.Event, into: queue.Queue, item) -> bool:
    """Put `item`, waiting for room, unless `stop` is set first; True when it went in."""
    while not stop.is_set():
        try:
            into.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False


def read_ahead(items: Iterable, depth: int = READ_AHEAD) -> Iterator:
    """`items`, iterated in a thread of its own up to `depth` items ahead of the caller (the
    next frames decode while the caller works on this one). An error while iterating is raised
    in the caller after the items before it; closing the iterator (or leaving a loop over it)
    stops the thread.

        >>> list(read_ahead(range(5), depth=2))
        [0, 1, 2, 3, 4]
    """
    ahead: queue.Queue = queue.Queue(depth)
    stop = threading.Event()

    def produce() -> None:
        iterator = iter(items)
        try:
            for item in iterator:
                if not _put_unless(stop, ahead, item):
                    return
            _put_unless(stop, ahead, _END)
        except BaseException as e:  # raised in the caller
            _put_unless(stop, ahead, _Failed(e))
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=produce, name="clvit-read", daemon=True)
    thread.start()
    try:
        while True:
            item = ahead.get()
            if item is _END:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item
    finally:
        stop.set()
        thread.join()


class InOrderWorker:
    """`work(items)` in a thread of its own, `items` being what is `put`, in order, with at most
    `depth` waiting (work that opens and closes its own resources, as a SQLite bag must in one
    thread, does so around its loop). An error in `work` ends it and is raised by the next
    `put`; `close()` lets it finish the items put so far and returns that error (None if none).

        >>> done = []
        >>> worker = InOrderWorker(lambda items: done.extend(items), depth=2)
        >>> for i in range(5):
        ...     worker.put(i)
        >>> worker.close(), done
        (None, [0, 1, 2, 3, 4])
    """

    def __init__(self, work: Callable[[Iterator], None], depth: int = WRITE_BEHIND, name: str = "clvit-write"):
        self.error: BaseException | None = None
        self._queue: queue.Queue = queue.Queue(depth)
        self._ended = False
        self._thread = threading.Thread(target=self._run, args=(work,), name=name, daemon=True)
        self._thread.start()

    def _items(self) -> Iterator:
        while (item := self._queue.get()) is not _END:
            yield item
        self._ended = True

    def _run(self, work: Callable[[Iterator], None]) -> None:
        try:
            work(self._items())
        except BaseException as e:
            self.error = e
        finally:
            while not self._ended:  # drop what comes after an error, so `put` never waits forever
                self._ended = self._queue.get() is _END

    def put(self, item) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def close(self) -> BaseException | None:
        self._queue.put(_END)
        self._thread.join()
        return self.error


# --- the loop --------------------------------------------------------------------------


@dataclass
class DetectSummary:
    input: str
    kind: str
    out: str
    frames: int = 0
    frames_with_line: int = 0
    mean_latency_ms: float | None = None
    lines_jsonl: str = ""
    overlay_video: str | None = None
    bag: str | None = None
    topic: str | None = None
    skipped_files: list = field(default_factory=list)  # unreadable files of a folder input
    fps: float | None = None  # once running: first frame written to the last (start-up left out)
    model_input: str = ""  # WxH the model ran at (frames are resized to it)
    latencies_ms: list = field(default_factory=list, repr=False)
    written_s: list = field(default_factory=list, repr=False)  # perf_counter when each frame was written

    def to_dict(self) -> dict:
        return {
            "input": self.input,
            "kind": self.kind,
            "out": self.out,
            "frames": self.frames,
            "frames_with_line": self.frames_with_line,
            "mean_latency_ms": self.mean_latency_ms,
            "lines_jsonl": self.lines_jsonl,
            "overlay_video": self.overlay_video,
            "bag": self.bag,
            "topic": self.topic,
            "skipped_files": self.skipped_files,
            "fps": None if self.fps is None else round(self.fps, 2),
            "model_input": self.model_input,
        }


def run_detection(
    input: str | os.PathLike,
    predictor,
    out_dir: str | os.PathLike,
    *,
    topic: str | None = None,
    every: int = 1,
    max_frames: int | None = None,
    line_params: LineParams | None = None,
    nav_params: NavigationParams | None = None,
    save_images: bool = True,
    progress: bool = True,
    namespace: str | None = None,
    overwrite: bool = False,
    stills: bool = False,
) -> DetectSummary:
    """Detect the caveline in every `every`-th frame of INPUT with `predictor`
    (clvit.inference.Predictor) and write the outputs listed in the module docstring to
    `out_dir`. A bag's detections go under `namespace` (default: clvit.ros_topics.default_namespace
    of the image topic). Raises ClvitError for bad input; what was processed before stays written.
    An `out_dir` holding an earlier run's outputs is refused unless `overwrite`.

    Frames are a sequence (a folder's images in name order): the navigation signal is smoothed
    from frame to frame and a sudden jump is held off as an outlier. With `stills` every frame
    stands alone, its signal that of its own followed line (a folder of unrelated pictures)."""
    from .progress import progress_bar

    if every < 1:
        raise ClvitError(f"--every {every}: must be 1 or more")
    if namespace:
        from .ros_topics import check_namespace

        check_namespace(namespace)
    out = Path(out_dir)
    earlier = earlier_outputs(out)
    if earlier and not overwrite:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in earlier)
        raise ClvitError(
            f"{quote_path(out)}: holds the outputs of an earlier run ({names}); choose another "
            "--out, or pass --overwrite to replace them"
        )
    source = open_source(input, topic)
    for path in earlier:
        _remove_output(path)
    make_folder(out)
    line_params = replace(line_params or LineParams(), probability_threshold=predictor.meta.threshold)
    navigation = NavigationFilter(nav_params)
    summary = DetectSummary(
        str(input),
        source.kind,
        str(out),
        lines_jsonl=str(out / "lines.jsonl"),
        topic=getattr(source, "topic", None),
        model_input=predictor.input_size_text,
    )
    video = open_bag = None
    if source.kind in ("video", "camera", "bag"):
        video = OverlayVideo(out / "overlay.mp4", (source.fps or 30.0) / every)
    if source.kind == "bag":
        from .bags import DetectionBagWriter
        from .ros_topics import default_namespace

        name = source.path.stem if source.path.is_file() else source.path.name
        bag_out = out / (f"{name}_clvit" + ("" if source.is_ros2 else ".bag"))

        def open_bag():  # in the thread that writes it: SQLite keeps to the thread that opened it
            return DetectionBagWriter(
                bag_out,
                ros2=source.is_ros2,
                mcap=source.bag.is_mcap,
                namespace=namespace or default_namespace(source.topic),
            )

    total = source.total
    if total is not None:
        total = (total + every - 1) // every
        if max_frames is not None:
            total = min(total, max_frames)
    bar = progress_bar(total=total, unit="frame", desc="detect", enabled=progress)
    try:
        with open(out / "lines.jsonl", "w") as jsonl:  # appended frame by frame, on purpose
            outputs = _FrameOutputs(
                out, line_params, navigation, save_images, video, open_bag, jsonl, summary, bar, stills
            )
            writer = InOrderWorker(outputs.run)
            frames = read_ahead(itertools.islice(source.frames(every), max_frames))
            inferred = predictor.probabilities_stream(frames, lambda frame: frame.image)
            try:
                for frame, probability in inferred:
                    writer.put((frame, probability, predictor.last_latency_ms))
            finally:
                inferred.close()  # waits for the frames still in the model
                frames.close()  # stops the reader before the source closes
                error = writer.close()  # the frames inferred so far are written, also on an error or Ctrl-C
            if error is not None:
                raise error
    finally:
        bar.close()
        source.close()
    summary.skipped_files = list(getattr(source, "skipped", []))
    if summary.skipped_files and not summary.frames:
        raise ClvitError(f"{quote_path(input)}: none of its {len(summary.skipped_files)} images could be read")
    if summary.latencies_ms:
        summary.mean_latency_ms = round(float(np.mean(summary.latencies_ms)), 2)
    if len(summary.written_s) > 1:
        summary.fps = (len(summary.written_s) - 1) / max(summary.written_s[-1] - summary.written_s[0], 1e-9)
    return summary


def earlier_outputs(out: Path) -> list[Path]:
    """The outputs of an earlier run_detection in `out` (see the module docstring)."""
    if not out.is_dir():
        return []
    fixed = [out / name for name in ("lines.jsonl", "masks", "overlays", "overlay.mp4")]
    bags = sorted(p for p in out.iterdir() if p.name.endswith(("_clvit", "_clvit.bag")))
    return [p for p in fixed if p.exists()] + bags


def _remove_output(path: Path) -> None:
    import shutil

    try:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    except OSError as e:
        raise ClvitError(f"{quote_path(path)}: cannot remove the earlier run's output ({e.strerror})") from None


class _FrameOutputs:
    """Stage 3: each frame's probability map -> steering, overlay and every output, in order."""

    def __init__(self, out, line_params, navigation, save_images, video, open_bag, jsonl, summary, bar, stills=False):
        self.out, self.line_params, self.navigation, self.save_images = out, line_params, navigation, save_images
        self.stills = stills
        self.video, self.open_bag, self.jsonl, self.summary, self.bar = video, open_bag, jsonl, summary, bar
        self.bag_writer = None

    def run(self, items: Iterator[tuple[Frame, np.ndarray, float]]) -> None:
        try:
            if self.open_bag is not None:
                self.bag_writer = self.open_bag()
            for item in items:
                self.write(item)
        finally:  # also after an error: the frames so far form a playable video and an indexed bag
            if self.video is not None:
                video_path = self.video.close()
                self.summary.overlay_video = str(video_path) if video_path else None
            if self.bag_writer is not None:
                self.summary.bag = str(self.bag_writer.close())

    def write(self, item: tuple[Frame, np.ndarray, float]) -> None:
        frame, probability, latency_ms = item
        start = time.perf_counter()
        if self.stills:  # nothing carried over from the frame before
            self.navigation.reset()
        steering = steer(probability, self.line_params, self.navigation)
        postprocess_ms = (time.perf_counter() - start) * 1000
        state = steering.navigation
        overlay = draw_overlay(frame.image, steering.mask, steering.lines, state, steering.followed)
        record = {"source": frame.source, "frame": frame.index, "timestamp": frame.timestamp_s}
        record.update(steering.lines.to_dict())
        record["followed"] = steering.followed.to_dict() if steering.followed is not None else None
        record.update(latency_ms=round(latency_ms, 2), postprocess_ms=round(postprocess_ms, 2))
        record.update(state.to_dict())
        if self.save_images:
            write_image(self.out / "masks" / f"{frame.name}.png", steering.mask * 255)
            write_image(self.out / "overlays" / f"{frame.name}.jpg", overlay)
            record.update(mask=f"masks/{frame.name}.png", overlay=f"overlays/{frame.name}.jpg")
        if self.video is not None:
            self.video.write(overlay)
        if self.bag_writer is not None:
            self.bag_writer.write(frame.bag_frame, steering.mask, overlay, steering.followed, state.to_dict())
            record["topic"] = self.summary.topic
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        summary = self.summary
        summary.frames += 1
        summary.frames_with_line += record["dominant"] is not None
        summary.latencies_ms.append(record["latency_ms"])
        summary.written_s.append(time.perf_counter())
        self.bar.update(1)
