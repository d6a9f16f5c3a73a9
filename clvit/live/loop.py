"""The real-time loop of `clvit follow`: frames in, steering commands out, always on the newest frame.

1. Capture (a thread): reads the source into `LatestFrame`, a slot of one. A frame the detector
   has not taken when the next one arrives is dropped, never queued. Recordings are paced by
   their own clock (a video's frame rate, a bag's message times); `as_fast_as_possible` instead
   hands every frame over in turn, none dropped.
2. Detect (a thread): the newest frame -> model probability (`inference`) -> lines, the one to
   follow (`NavigationFilter.select`: at a junction the continuation, not the branch) and the
   navigation filter (`lines`), handed to the control loop; as in the simulator.
3. Control (the calling thread): the controller turns each result into a command (`control`),
   sent to every output at once; the pictures and values for viewers follow after it. Every
   `tick_s` it checks the watchdogs, and commands neutral (`NEUTRAL`: no surge, sway or yaw,
   zero vertical speed so the autopilot holds depth) and says why while
   - the camera sends no frame for `camera_timeout_s`           -> "camera stalled",
   - the detector raises, or is busy for `detector_timeout_s`   -> "detector failed" / "detector stalled",
   - the line is lost longer than the controller's hold time    -> "line lost" (the controller
     says "stopped"),
   - the line has not been seen since the start or a stall      -> "no line yet" (the
     controller's hold would otherwise drive on blind),
   - the signal has no metres (no camera model)                 -> "no camera model (watch only)".
   The controller restarts from rest after a stall. The end of a recording, `stop()` (Ctrl-C,
   SIGTERM) and any error end with neutral sent to every output.
4. Latency of each frame in ms: `capture` (frame read -> detector takes it: how stale it was),
   `inference`, `lines`, `control` (result -> command sent), `total` (frame read -> command sent).

Outputs are objects with `command(command, failsafe, now_s, force)` (called on every result and
every tick; they rate-limit themselves unless `force`: the fail-safe and the last neutral),
optionally `frame(result)` (after the command) and `close()`.
An output that fails is reported (the first time) and called again next time, so it recovers when
its consumer comes back; the loop goes on.

The controller is injected: anything with `step(signal, dt_s) -> command` and `reset()`
(`LineFollower` wraps clvit.control's law).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from ..control import Command, ControlGains, ControllerState, control_step
from ..errors import ClvitError
from ..lines import Line, LineParams, LineResult
from ..navigation import NavigationFilter, NavigationState, steer
from .sources import media_time_s

NEUTRAL = Command(0.0, 0.0, 0.0, "stopped")


class Controller(Protocol):
    def step(self, signal: NavigationState, dt_s: float) -> Command: ...

    def reset(self) -> None: ...


class LineFollower:
    """clvit.control's law with its state: what `clvit sim` measured."""

    def __init__(self, gains: ControlGains | None = None):
        self.gains = gains or ControlGains()
        self.reset()

    def reset(self) -> None:
        self.state = ControllerState()

    def step(self, signal: NavigationState, dt_s: float) -> Command:
        command, self.state = control_step(signal, self.state, dt_s, self.gains)
        return command


@dataclass
class LoopParams:
    camera_timeout_s: float = 1.0
    detector_timeout_s: float = 2.0
    first_frame_timeout_s: float = 10.0  # opening a camera or stream included
    tick_s: float = 0.05
    as_fast_as_possible: bool = False
    max_frames: int | None = None


@dataclass
class CapturedFrame:
    index: int
    image: np.ndarray  # RGB uint8
    stamp_ns: int  # wall clock at capture, or the bag message's header stamp
    frame_id: str
    captured_s: float  # time.monotonic() when read
    clock_s: float  # the recording's own time (video position, bag time), else captured_s: the controller's dt


@dataclass
class Detection:
    frame: CapturedFrame
    mask: np.ndarray  # uint8 {0, 1}
    lines: LineResult
    followed: Line | None  # the line the signal follows (clvit.navigation.select), None when none
    navigation: NavigationState
    taken_s: float
    inference_ms: float
    lines_ms: float


@dataclass
class FrameResult:
    """One processed frame, as outputs and the status see it."""

    detection: Detection
    command: Command
    failsafe: str | None
    latency_ms: dict
    dropped: int  # frames dropped so far

    def to_dict(self) -> dict:
        d = self.detection
        out: dict[str, Any] = {"frame": d.frame.index, "stamp_ns": d.frame.stamp_ns}
        out.update(d.navigation.to_dict())
        out["dominant"] = d.lines.dominant.to_dict() if d.lines.dominant is not None else None
        out["followed"] = d.followed.to_dict() if d.followed is not None else None
        out["command"] = self.command.to_dict()
        out["failsafe"] = self.failsafe
        out["latency_ms"] = {k: round(v, 2) for k, v in self.latency_ms.items()}
        out["dropped"] = self.dropped
        return out


@dataclass
class FollowSummary:
    frames: int = 0
    dropped: int = 0
    failsafe_events: list = field(default_factory=list)
    stopped_by: str = "end of input"
    total_latency_ms: list = field(default_factory=list, repr=False)
    fps: float | None = None
    model_input: str = ""  # WxH the model ran at (set by the caller that built the detector)

    def to_dict(self) -> dict:
        lat = np.array(self.total_latency_ms) if self.total_latency_ms else None
        return {
            "frames": self.frames,
            "model_input": self.model_input,
            "dropped": self.dropped,
            "fps": None if self.fps is None else round(self.fps, 2),
            "latency_total_ms_median": None if lat is None else round(float(np.median(lat)), 2),
            "latency_total_ms_p95": None if lat is None else round(float(np.percentile(lat, 95)), 2),
            "failsafe_events": self.failsafe_events,
            "stopped_by": self.stopped_by,
        }


class LatestFrame:
    """A slot of one frame: `put` replaces what the taker has not taken (counted in `dropped`),
    or with `wait` blocks until it was taken; `take` returns the newest frame or None."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item = None
        self.dropped = 0
        self.closed = False

    def put(self, item, wait: bool = False) -> None:
        with self._cond:
            if wait:
                self._cond.wait_for(lambda: self._item is None or self.closed)
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify_all()

    def take(self, timeout_s: float):
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self.closed, timeout_s)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    @property
    def pending(self) -> bool:
        return self._item is not None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class Detector:
    """A frame -> mask, lines and the smoothed navigation signal (with a camera model, in metres).
    As in the simulator, a mask covering more than clvit.lines.MAX_MASK_SHARE of the frame is no
    line (clvit.lines.lines_to_steer_by; the whole step is clvit.navigation.steer, as in `clvit detect`)."""

    def __init__(self, predictor, line_params: LineParams | None = None, navigation: NavigationFilter | None = None):
        self.predictor = predictor
        self.line_params = replace(line_params or LineParams(), probability_threshold=predictor.meta.threshold)
        self.navigation = navigation or NavigationFilter()

    def __call__(self, frame: CapturedFrame, taken_s: float) -> Detection:
        start = time.perf_counter()
        probability = self.predictor.probability(frame.image)
        inferred = time.perf_counter()
        steering = steer(probability, self.line_params, self.navigation)  # at a junction: not the branch
        done = time.perf_counter()
        return Detection(
            frame,
            steering.mask,
            steering.lines,
            steering.followed,
            steering.navigation,
            taken_s,
            (inferred - start) * 1000,
            (done - inferred) * 1000,
        )


class FollowLoop:
    def __init__(
        self,
        open_source: Callable[[], Any],
        detector: Callable[[CapturedFrame, float], Detection],
        controller: Controller,
        outputs: list,
        params: LoopParams | None = None,
        frame_id: str = "camera_optical_frame",
        on_frame: Callable[[FrameResult], None] | None = None,
        on_event: Callable[[str], None] | None = None,
    ):
        self.open_source, self.detector, self.controller = open_source, detector, controller
        self.outputs, self.params, self.frame_id = outputs, params or LoopParams(), frame_id
        self.on_frame, self.on_event = on_frame, on_event or (lambda text: sys.stderr.write(text + "\n"))
        self.slot = LatestFrame()
        self.results: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._stop_reason = ""
        self.capture_error: BaseException | None = None
        self.capture_done = threading.Event()
        self.last_frame_s: float | None = None
        self.detector_busy_since: float | None = None
        self._failed_outputs: set[int] = set()
        self._last_command = NEUTRAL  # repeated on ticks between results
        self._followed = False  # the line was seen since the start or the last stall

    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to stop (from a signal handler or another thread); it sends neutral and returns."""
        self._stop_reason = reason
        self._stop.set()
        self.slot.close()

    # --- threads ------------------------------------------------------------------------
    def _capture(self) -> None:
        source = None
        try:
            source = self.open_source()
            pace = not self.params.as_fast_as_possible
            clock: tuple[float, float] | None = None
            for index, frame in enumerate(source.frames()):
                if self._stop.is_set():
                    break
                media_s = media_time_s(source, frame)
                if pace and media_s is not None:
                    if clock is None:
                        clock = (time.monotonic(), media_s)
                    delay = clock[0] + (media_s - clock[1]) - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                bag = frame.bag_frame
                stamp_ns = bag.stamp_ns if bag is not None else time.time_ns()
                frame_id = bag.frame_id if bag is not None and bag.frame_id else self.frame_id
                now = time.monotonic()
                captured = CapturedFrame(
                    index, frame.image, stamp_ns, frame_id, now, media_s if media_s is not None else now
                )
                self.last_frame_s = captured.captured_s
                self.slot.put(captured, wait=self.params.as_fast_as_possible)
                if self.params.max_frames is not None and index + 1 >= self.params.max_frames:
                    break
        except BaseException as e:  # reported by the control loop
            self.capture_error = e
        finally:
            if source is not None:
                source.close()
            self.capture_done.set()

    def _detect(self) -> None:
        while not self._stop.is_set():
            frame = self.slot.take(0.1)
            if frame is None:
                if self.capture_done.is_set() and not self.slot.pending:
                    self.results.put(None)  # end of input
                    return
                continue
            taken = time.monotonic()
            self.detector_busy_since = taken
            try:
                self.results.put(self.detector(frame, taken))
            except Exception as e:  # the fail-safe handles it; the next frame may work
                self.results.put(e)
            finally:
                self.detector_busy_since = None

    # --- control ------------------------------------------------------------------------
    def _send(self, command: Command, failsafe: str | None, now_s: float, force: bool = False) -> None:
        for i, output in enumerate(self.outputs):
            try:
                output.command(command, failsafe, now_s, force)
            except Exception as e:  # a consumer gone never stops the loop
                self._output_failed(i, output, e)

    def _publish(self, result: FrameResult) -> None:
        for i, output in enumerate(self.outputs):
            if hasattr(output, "frame"):
                try:
                    output.frame(result)
                except Exception as e:
                    self._output_failed(i, output, e)

    def _output_failed(self, i: int, output, error: Exception) -> None:
        if i not in self._failed_outputs:
            self._failed_outputs.add(i)
            self.on_event(f"warning: {getattr(output, 'name', type(output).__name__)}: {error} (the loop goes on)")

    def run(self) -> FollowSummary:
        p, summary = self.params, FollowSummary()
        capture = threading.Thread(target=self._capture, name="clvit-capture", daemon=True)
        detect = threading.Thread(target=self._detect, name="clvit-detect", daemon=True)
        capture.start()
        detect.start()
        failsafe: str | None = None
        last_detection_s: float | None = None
        first_s = None
        start_s = time.monotonic()
        try:
            while self.last_frame_s is None:  # bad input fails here, before any command
                if self.capture_error is not None:
                    raise self.capture_error
                if self.capture_done.is_set():
                    raise ClvitError("the source gave no frame")
                if time.monotonic() - start_s > p.first_frame_timeout_s:
                    raise ClvitError(
                        f"no frame within {p.first_frame_timeout_s:g} s (the camera or stream "
                        "opened but sends nothing, or could not be reached)"
                    )
                if self._stop.wait(0.02):
                    summary.stopped_by = self._stop_reason
                    return summary
            self._send(NEUTRAL, "starting", time.monotonic())
            while not self._stop.is_set():
                try:
                    item = self.results.get(timeout=p.tick_s)
                except queue.Empty:
                    item = False
                now = time.monotonic()
                if item is None:  # the detector saw the input end
                    break
                if isinstance(item, Exception):
                    failsafe = self._failsafe(failsafe, f"detector failed ({type(item).__name__}: {item})", summary)
                    self._send(NEUTRAL, failsafe, now, force=True)
                    continue
                if item is False:  # a tick: watchdogs, and the outputs' keep-alive
                    stalled = self._stalled(now)
                    if stalled:
                        failsafe = self._failsafe(failsafe, stalled, summary)
                        self.controller.reset()
                        self._followed = False
                        last_detection_s = None
                        self._send(NEUTRAL, failsafe, now, force=True)
                    elif self.capture_error is not None:
                        raise self.capture_error
                    else:
                        self._send(self._last_command if failsafe is None else NEUTRAL, failsafe, now)
                    continue
                detection: Detection = item
                captured = detection.frame.captured_s
                clock = detection.frame.clock_s
                dt_s = 0.0 if last_detection_s is None else max(0.0, clock - last_detection_s)
                last_detection_s = clock
                command = self.controller.step(detection.navigation, dt_s)
                reason = self._refusal(detection.navigation, command)
                if reason:
                    failsafe = self._failsafe(failsafe, reason, summary)
                elif failsafe is not None:
                    self.on_event(f"fail-safe over ({failsafe}): following")
                    failsafe = None
                sent = NEUTRAL if failsafe else command
                self._last_command = sent
                self._send(sent, failsafe, time.monotonic())
                sent_s = time.monotonic()
                latency = {
                    "capture": (detection.taken_s - captured) * 1000,
                    "inference": detection.inference_ms,
                    "lines": detection.lines_ms,
                    "control": (sent_s - detection.taken_s) * 1000 - detection.inference_ms - detection.lines_ms,
                    "total": (sent_s - captured) * 1000,
                }
                result = FrameResult(detection, sent, failsafe, latency, self.slot.dropped)
                self._publish(result)
                summary.frames += 1
                summary.total_latency_ms.append(latency["total"])
                first_s = first_s or sent_s
                if summary.frames > 1:
                    summary.fps = (summary.frames - 1) / max(sent_s - first_s, 1e-9)
                if self.on_frame is not None:
                    self.on_frame(result)
            if self._stop.is_set():
                summary.stopped_by = self._stop_reason
        except KeyboardInterrupt:
            summary.stopped_by = "interrupt"
        finally:
            self._stop.set()
            self.slot.close()
            self._send(NEUTRAL, "stopping", time.monotonic(), force=True)
            # Wait for both threads: one left inside the runtime or the video decoder while the
            # interpreter exits aborts the process ("terminate called without an active exception").
            wait_s = max(p.detector_timeout_s, p.camera_timeout_s) + 1.0
            for thread in (detect, capture):
                thread.join(wait_s)
                if thread.is_alive():
                    self.on_event(f"warning: {thread.name} did not finish within {wait_s:g} s")
            for output in self.outputs:
                try:
                    output.close()
                except Exception as e:
                    self.on_event(f"warning: {getattr(output, 'name', type(output).__name__)}: {e}")
            summary.dropped = self.slot.dropped
        return summary

    def _refusal(self, signal: NavigationState, command: Command) -> str | None:
        """Why the controller's command must not go out: no metric signal at all, no line seen yet
        (its hold would drive blind from the start), or the line lost beyond the hold."""
        if not signal.metric:
            return "no camera model (watch only)"
        self._followed = self._followed or command.mode == "follow"
        if not self._followed:
            return "no line yet"
        return "line lost" if command.mode == "stopped" else None

    def _stalled(self, now: float) -> str | None:
        p = self.params
        ended = self.capture_done.is_set() and self.capture_error is None  # no more frames to wait for
        if not ended and self.last_frame_s is not None and now - self.last_frame_s > p.camera_timeout_s:
            return f"camera stalled (no frame for {now - self.last_frame_s:.1f} s)"
        busy = self.detector_busy_since
        if busy is not None and now - busy > p.detector_timeout_s:
            return f"detector stalled (busy for {now - busy:.1f} s)"
        return None

    def _failsafe(self, current: str | None, reason: str, summary: FollowSummary) -> str:
        if current is None or current.split(" (")[0] != reason.split(" (")[0]:
            self.on_event(f"fail-safe: {reason}: commanding neutral")
            summary.failsafe_events.append(reason)
        return reason
