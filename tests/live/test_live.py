"""The real-time loop of `clvit follow` with stand-in sources, detectors and outputs: newest frame
only, the watchdogs and the fail-safe, stopping, outputs that fail."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from clvit.control import Command, ControlGains
from clvit.detect import Frame
from clvit.errors import ClvitError
from clvit.lines import Line, LineResult
from clvit.live.loop import NEUTRAL, Detection, FollowLoop, LatestFrame, LineFollower, LoopParams
from clvit.navigation import NavigationState

SEEN = NavigationState(0.0, 0.0, False, heading_error_rad=0.1, cross_track_m=0.0, metric=True)
LOST = NavigationState(None, None, True, metric=True)
LINE = Line(10.0, 0.0, 10.0, 31.0, 90.0, 0.0, 30.0)
EVERY_FRAME = LoopParams(tick_s=0.02, as_fast_as_possible=True)  # none dropped, however loaded the machine


class FakeSource:
    """`count` 32x24 frames; kind 'video' is paced at `fps` by the loop, 'camera' by `delays_s`."""

    def __init__(self, count, kind="video", fps=100.0, delays_s=None):
        self.count, self.kind, self.fps, self.delays_s = count, kind, fps, delays_s or {}
        self.closed = False

    def frames(self, every=1):
        for i in range(self.count):
            time.sleep(self.delays_s.get(i, 0.0))
            yield Frame(i, np.full((24, 32, 3), i % 256, np.uint8), f"{i:06d}", "fake", i / self.fps)

    def close(self):
        self.closed = True


class FakeDetector:
    """Takes `work_s` per frame; raises / hangs / loses the line on the frames given."""

    def __init__(self, work_s=0.0, fail_on=(), hang_on=(), lost_from=None, hang_s=0.6):
        self.work_s, self.fail_on, self.hang_on = work_s, fail_on, hang_on
        self.lost_from, self.hang_s = lost_from, hang_s
        self.seen = []

    def __call__(self, frame, taken_s):
        self.seen.append(frame.index)
        if frame.index in self.fail_on:
            raise RuntimeError("model crashed")
        time.sleep(self.hang_s if frame.index in self.hang_on else self.work_s)
        lost = self.lost_from is not None and frame.index >= self.lost_from
        lines = LineResult(32, 24, None if lost else LINE, [] if lost else [LINE])
        return Detection(
            frame, np.zeros((24, 32), np.uint8), lines, lines.dominant, LOST if lost else SEEN, taken_s, 1.0, 0.5
        )


class RecordingOutput:
    name = "recorder"

    def __init__(self, fail_commands=False):
        self.commands, self.frames, self.closed, self.fail_commands = [], [], False, fail_commands

    def command(self, command, failsafe, now_s, force=False):
        self.commands.append((command, failsafe, force))
        if self.fail_commands:
            raise ConnectionRefusedError("peer gone")

    def frame(self, result):
        self.frames.append(result)

    def close(self):
        self.closed = True


def run_loop(source, detector, params=None, controller=None, outputs=None, events=None):
    outputs = outputs if outputs is not None else [RecordingOutput()]
    on_event = events.append if events is not None else lambda _: None
    loop = FollowLoop(
        lambda: source,
        detector,
        controller or LineFollower(),
        outputs,
        params or LoopParams(tick_s=0.02),
        on_event=on_event,
    )
    return loop, loop.run(), outputs


def test_latest_frame_keeps_only_the_newest():
    slot = LatestFrame()
    for i in range(3):
        slot.put(i)
    assert slot.take(0.0) == 2 and slot.dropped == 2
    assert slot.take(0.01) is None


def test_latest_frame_wait_hands_every_frame_over():
    slot, taken = LatestFrame(), []

    def taker():
        for _ in range(5):
            taken.append(slot.take(1.0))
            time.sleep(0.01)

    thread = threading.Thread(target=taker)
    thread.start()
    for i in range(5):
        slot.put(i, wait=True)
    thread.join(2.0)
    assert taken == [0, 1, 2, 3, 4] and slot.dropped == 0


def test_slow_detector_gets_the_newest_frame_and_stale_ones_are_dropped():
    source, detector = FakeSource(40, fps=200.0), FakeDetector(work_s=0.03)
    loop, summary, (out,) = run_loop(source, detector)
    # 40 frames in 0.2 s, 30 ms each: the detector sees about a fifth of them, never a queue of old ones
    assert summary.frames == len(detector.seen) < 20
    assert summary.dropped == 40 - len(detector.seen)
    assert detector.seen == sorted(detector.seen) and detector.seen[-1] == 39
    gaps = np.diff(detector.seen)
    assert gaps.max() > 1  # frames were skipped, not queued
    assert source.closed and out.closed


def test_as_fast_as_possible_drops_nothing():
    source, detector = FakeSource(30, fps=5.0), FakeDetector(work_s=0.002)
    start = time.monotonic()
    _, summary, _ = run_loop(source, detector, EVERY_FRAME)
    assert detector.seen == list(range(30)) and summary.dropped == 0
    assert time.monotonic() - start < 30 / 5.0 / 2  # not paced at 5 fps


def test_video_is_paced_at_its_own_rate():
    start = time.monotonic()
    _, summary, (out,) = run_loop(FakeSource(10, fps=20.0), FakeDetector())
    assert time.monotonic() - start >= 9 / 20.0 - 0.02
    # each frame was read no earlier than its time on the video's clock (a loaded machine may
    # still drop one the detector was too slow to take)
    read_s = [r.detection.frame.captured_s for r in out.frames]
    times_s = [r.detection.frame.clock_s for r in out.frames]
    assert all(b - read_s[0] >= (tb - times_s[0]) - 0.005 for b, tb in zip(read_s, times_s, strict=True))
    assert summary.frames + summary.dropped == 10


def test_following_commands_are_the_controllers_and_the_end_sends_neutral():
    _, summary, (out,) = run_loop(FakeSource(10, fps=50.0), FakeDetector(), EVERY_FRAME)
    assert summary.frames == 10 and summary.failsafe_events == []
    assert all(r.command.mode == "follow" and r.failsafe is None for r in out.frames)
    # heading 0.1 rad on the line (cross-track 0, so no cross-track term): steer = 0.1 rad, and
    # the yaw rate reaches heading_gain * 0.1 within the acceleration limit's 10 steps
    gains = ControlGains()
    assert gains.heading_gain_per_s * 0.1 < gains.max_yaw_accel_rad_s2 * 0.02 * 9
    assert out.frames[-1].command.yaw_rate_rad_s == pytest.approx(gains.heading_gain_per_s * 0.1, abs=1e-9)
    assert out.commands[-1] == (NEUTRAL, "stopping", True)
    assert set(out.frames[0].latency_ms) == {"capture", "inference", "lines", "control", "total"}
    assert all(r.latency_ms["total"] >= r.latency_ms["capture"] >= 0 for r in out.frames)


def test_camera_stall_commands_neutral_then_follows_again():
    events = []
    source = FakeSource(10, kind="camera", delays_s={5: 0.5})  # frame 5 comes 0.5 s late
    _, summary, (out,) = run_loop(source, FakeDetector(), LoopParams(tick_s=0.02, camera_timeout_s=0.2), events=events)
    stalled = [c for c, reason, _ in out.commands if reason and reason.startswith("camera stalled")]
    assert stalled and all(c == NEUTRAL for c in stalled)
    assert [e.split(" (")[0] for e in summary.failsafe_events] == ["camera stalled"]
    assert any(e.startswith("fail-safe: camera stalled") for e in events)
    after = [r for r in out.frames if r.detection.frame.index >= 6]
    assert after and all(r.failsafe is None and r.command.mode == "follow" for r in after)


def test_detector_failure_commands_neutral_and_the_loop_goes_on():
    _, summary, (out,) = run_loop(
        FakeSource(8, kind="camera"), FakeDetector(fail_on={3}), EVERY_FRAME
    )  # every frame: 3 fails
    failed = [(c, reason) for c, reason, force in out.commands if reason and reason.startswith("detector failed")]
    assert failed and failed[0] == (NEUTRAL, "detector failed (RuntimeError: model crashed)")
    assert summary.frames == 7 and 3 not in [r.detection.frame.index for r in out.frames]
    assert out.frames[-1].failsafe is None


def test_detector_stall_commands_neutral():
    _, summary, (out,) = run_loop(
        FakeSource(6, kind="camera", delays_s={i: 0.02 for i in range(6)}),
        FakeDetector(hang_on={2}, hang_s=0.5),
        LoopParams(tick_s=0.02, detector_timeout_s=0.2, camera_timeout_s=5.0),
    )
    assert any(reason and reason.startswith("detector stalled") for _, reason, _ in out.commands)
    assert "detector stalled" in [e.split(" (")[0] for e in summary.failsafe_events]


def test_line_lost_beyond_the_hold_time_commands_neutral():
    gains = ControlGains(hold_heading_s=0.1)
    _, summary, (out,) = run_loop(
        FakeSource(30, fps=50.0), FakeDetector(lost_from=5), controller=LineFollower(gains), params=EVERY_FRAME
    )
    modes = [(r.detection.frame.index, r.command.mode, r.failsafe) for r in out.frames]
    # frames are 20 ms apart on the video's clock (also as fast as possible): lost from frame 5,
    # the hold covers 5 frames (0.1 s), then neutral
    assert [m for m in modes if m[0] < 5] == [(i, "follow", None) for i in range(5)]
    assert [m[1] for m in modes if 5 <= m[0] <= 9] == ["hold"] * 5
    assert all(m[2] == "line lost" for m in modes if m[0] >= 11)
    assert all(r.command == NEUTRAL for r in out.frames if r.failsafe)
    assert summary.failsafe_events == ["line lost"]


def test_no_line_yet_and_no_camera_model_command_neutral():
    # lost from the first frame: the controller's hold would surge on blind; neutral instead
    _, summary, (out,) = run_loop(FakeSource(10, fps=100.0), FakeDetector(lost_from=0), params=EVERY_FRAME)
    assert all(r.command == NEUTRAL and r.failsafe == "no line yet" for r in out.frames)

    class PixelsOnly(FakeDetector):  # what a filter without a camera model gives
        def __call__(self, frame, taken_s):
            d = super().__call__(frame, taken_s)
            d.navigation = NavigationState(0.0, 0.0, False)
            return d

    _, summary, (out,) = run_loop(FakeSource(5, fps=100.0), PixelsOnly())
    assert all(r.command == NEUTRAL and r.failsafe == "no camera model (watch only)" for r in out.frames)
    assert summary.failsafe_events == ["no camera model (watch only)"]


def test_stop_sends_neutral_and_returns():
    source = FakeSource(10_000, fps=100.0)
    out = RecordingOutput()
    loop = FollowLoop(lambda: source, FakeDetector(), LineFollower(), [out], LoopParams(tick_s=0.02))
    threading.Timer(0.3, loop.stop, args=("SIGTERM",)).start()
    summary = loop.run()
    assert summary.stopped_by == "SIGTERM" and 0 < summary.frames < 10_000
    assert out.commands[-1] == (NEUTRAL, "stopping", True) and out.closed and source.closed


def test_an_output_that_fails_never_stops_the_loop():
    events = []
    bad, good = RecordingOutput(fail_commands=True), RecordingOutput()
    _, summary, _ = run_loop(FakeSource(10, fps=100.0), FakeDetector(), EVERY_FRAME, outputs=[bad, good], events=events)
    assert summary.frames == 10 and len(good.frames) == 10
    assert [e for e in events if e.startswith("warning")] == ["warning: recorder: peer gone (the loop goes on)"]


def test_a_source_that_never_sends_a_frame_is_an_error():
    class Silent(FakeSource):
        def frames(self, every=1):
            time.sleep(5)
            yield from ()

    with pytest.raises(ClvitError, match="no frame within 0.3 s"):
        run_loop(Silent(0), FakeDetector(), LoopParams(first_frame_timeout_s=0.3))


def test_a_source_that_cannot_open_is_an_error_and_no_command_is_sent():
    def cannot_open():
        raise ClvitError("camera 7: not available")

    out = RecordingOutput()
    loop = FollowLoop(cannot_open, FakeDetector(), LineFollower(), [out], LoopParams())
    with pytest.raises(ClvitError, match="camera 7"):
        loop.run()
    assert [c for c, reason, _ in out.commands] == [NEUTRAL]  # only the neutral of the way out


def test_line_follower_is_clvit_control_step():
    from clvit.control import ControllerState, control_step

    follower = LineFollower()
    expected, state = control_step(SEEN, ControllerState(), 0.1)
    assert follower.step(SEEN, 0.1) == expected
    assert follower.step(SEEN, 0.1) == control_step(SEEN, state, 0.1)[0]
    follower.reset()
    assert follower.step(SEEN, 0.1) == expected
    assert isinstance(expected, Command)


class StandInPredictor:
    """Its probability map is the frame's red channel / 255."""

    class meta:
        threshold = 0.5

    def probability(self, image):
        return image[..., 0].astype(np.float32) / 255


def test_detector_finds_the_line_and_takes_a_flooded_mask_for_none():
    from clvit.live.loop import CapturedFrame, Detector

    detector = Detector(StandInPredictor())
    image = np.zeros((108, 192, 3), np.uint8)
    image[:, 94:99] = 255  # a vertical line through the centre (x 94..98)
    d = detector(CapturedFrame(0, image, 0, "cam", 0.0, 0.0), 0.0)
    assert d.lines.dominant is not None and abs(d.lines.dominant.angle_deg - 90) < 1
    assert d.navigation.heading_error_deg == pytest.approx(0.0, abs=1) and d.mask.sum() == 108 * 5
    assert d.followed == d.lines.dominant  # nothing followed yet: the dominant line
    flooded = np.full((108, 192, 3), 255, np.uint8)  # everything "caveline": the model failing
    assert detector(CapturedFrame(1, flooded, 0, "cam", 0.0, 0.0), 0.0).lines.dominant is None


def test_a_bag_replays_at_its_recorded_rate_with_its_stamps(tmp_path):
    from test_detect import frame_with_line, write_bag

    from clvit.live.sources import open_live_source

    t0_ns = 1_700_000_000_000_000_000
    bag = write_bag(tmp_path / "dive", [frame_with_line(90, 110)] * 5, ros2=True, compressed=True, t0_ns=t0_ns)
    detector, out = FakeDetector(), RecordingOutput()
    loop = FollowLoop(lambda: open_live_source(str(bag)), detector, LineFollower(), [out], LoopParams(tick_s=0.02))
    start = time.monotonic()
    summary = loop.run()
    assert time.monotonic() - start >= 0.4 - 0.02  # five messages 100 ms apart
    assert summary.frames == 5 and summary.dropped == 0
    assert [r.detection.frame.stamp_ns for r in out.frames] == [t0_ns + i * 100_000_000 for i in range(5)]
    assert {r.detection.frame.frame_id for r in out.frames} == {"cam"}


def test_follow_refuses_images(tmp_path):
    import cv2

    from clvit.live.sources import open_live_source

    cv2.imwrite(str(tmp_path / "f.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ClvitError, match="an image; follow needs a camera, stream, video or ROS bag"):
        open_live_source(str(tmp_path / "f.png"))


def test_detector_keeps_the_followed_line_at_a_junction():
    import cv2

    from clvit.live.loop import CapturedFrame, Detector

    detector = Detector(StandInPredictor())
    line_only = np.zeros((108, 192, 3), np.uint8)
    cv2.line(line_only, (96, 0), (96, 107), (255, 255, 255), 2)
    junction = line_only.copy()
    cv2.line(junction, (96, 60), (191, 0), (255, 255, 255), 4)  # a stronger branch leaving up-right
    first = detector(CapturedFrame(0, line_only, 0, "cam", 0.0, 0.0), 0.0)
    second = detector(CapturedFrame(1, junction, 0, "cam", 0.1, 0.1), 0.0)
    assert abs(first.followed.angle_deg - 90) < 2
    assert second.lines.dominant is not second.followed  # the branch is the stronger line ...
    assert abs(second.followed.angle_deg - 90) < 2  # ... but the follower keeps its own


def test_stop_waits_for_a_busy_detector_and_the_capture_to_finish():
    # A thread still inside the runtime when the interpreter exits aborts the process (seen in CI
    # as SIGABRT after SIGTERM), so run() returns only once both threads are done.
    source = FakeSource(10_000, kind="camera")
    detector = FakeDetector(work_s=0.4)
    loop = FollowLoop(lambda: source, detector, LineFollower(), [RecordingOutput()], LoopParams(tick_s=0.02))
    before = set(threading.enumerate())
    threading.Timer(0.3, loop.stop, args=("SIGTERM",)).start()
    loop.run()
    assert [t.name for t in set(threading.enumerate()) - before if t.name.startswith("clvit-")] == []
    assert source.closed
