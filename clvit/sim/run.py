"""The closed loop, and the suite of courses x detectors.

One run of a course (`run_course`), every physics step of `SimParams.physics_dt_s`:

1. the vehicle's true place against the course: progress along the main line, cross-track
   and heading error at the camera's foot point (the truth the metrics use);
2. at the camera's rate: render the view, detect (the perception under test), find the
   dominant line (clvit.lines.lines_to_steer_by: a flooded mask counts as none),
   filter it into the navigation signal with the camera model (clvit.navigation), run the
   controller (clvit.control) - the same code as on the vehicle;
3. the command takes effect `latency` later (fixed, or the perception's measured time);
4. an intervention (clvit.sim.metrics) puts the vehicle back on the line;
5. the vehicle moves (clvit.sim.vehicle) under the command and the current.

Detectors: `oracle` (the rendered ground-truth mask: the loop's share of any failure),
`classic` (clvit.experiments.demo's top-hat threshold), `blind` (never a line: the lost-line behaviour),
or a weights file (.safetensors checkpoint or .onnx export) of any registered model.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import CameraModel
from ..control import Command, ControlGains, ControllerState, control_step
from ..errors import ClvitError
from ..lines import LineParams
from ..navigation import NavigationFilter, steer
from ..progress import progress_bar
from .course import Course, make_course
from .metrics import CROSS_TRACK_LIMIT_M, UNSEEN_LIMIT_S, CourseLog, public, summarise
from .render import LOOK_NAMES, CourseRenderer, look_from_style
from .vehicle import VehicleParams, VehicleState, step_vehicle

BUILTIN_DETECTORS = ("oracle", "classic", "blind")
LOOKS = ("florida", "mexico", "spain")  # the default: the synth site styles
LINE_PARAMS = LineParams()  # the post-processing the follower uses, at its defaults


@dataclass(frozen=True)
class SimParams:
    fps: float = 5.0  # camera rate
    physics_dt_s: float = 0.05
    latency_ms: float | None = None  # None: the perception's measured time per frame
    time_limit_factor: float = 3.0  # give up after this many times the cruise time of the course


def default_camera(width: int = 480, height: int = 270) -> CameraModel:
    """The simulator's bow camera: 70 deg horizontal field of view, 0.8 m above the floor,
    pitched 35 deg down."""
    f = (width / 2) / math.tan(math.radians(35.0))
    return CameraModel(
        width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, height_m=0.8, pitch_rad=math.radians(35.0)
    )


@dataclass
class Detector:
    """A named perception: frame (RGB uint8) and the rendered truth mask -> mask or probability map."""

    name: str
    run: Callable[[np.ndarray, np.ndarray], np.ndarray]
    runs_on: str | None = None  # a model's runtime and precision, e.g. "openvino bf16"


def make_detector(
    spec: str,
    runtime: str | None = None,
    precision: str = "auto",
    threads: int | None = None,
    input_size: tuple[int, int] | None = None,
) -> Detector:
    """`oracle`, `classic`, `blind`, or a path to a .safetensors / .onnx / .xml model, run by
    `runtime` / `precision` / `threads` at `input_size` (clvit.inference.Predictor.from_weights)."""
    if spec == "oracle":
        return Detector(spec, lambda image, truth: truth)
    if spec == "classic":
        from ..experiments.demo import classic_caveline_mask

        return Detector(spec, lambda image, truth: classic_caveline_mask(image))
    if spec == "blind":
        return Detector(spec, lambda image, truth: np.zeros_like(truth))
    path = Path(spec)
    if path.suffix not in (".safetensors", ".onnx", ".xml"):
        raise ClvitError(
            f"detector {spec!r}: expected {', '.join(BUILTIN_DETECTORS)}, or a .safetensors, .onnx or .xml model file"
        )
    from ..inference import Predictor

    predictor = Predictor.from_weights(path, runtime=runtime, threads=threads, precision=precision, size=input_size)
    return Detector(
        path.stem, lambda image, truth: predictor.probability(image), f"{predictor.runtime} {predictor.precision}"
    )


@dataclass
class Track:
    """The run's path, for the top-down plot: camera foot points, controller modes, interventions."""

    xy: list = field(default_factory=list)
    modes: list = field(default_factory=list)
    interventions_xy: list = field(default_factory=list)


def run_course(
    course: Course,
    detector: Detector,
    look: str = "mexico",
    *,
    camera: CameraModel | None = None,
    gains: ControlGains | None = None,
    vehicle: VehicleParams | None = None,
    params: SimParams | None = None,
    seed: int = 0,
    on_frame=None,
) -> tuple[dict, Track]:
    """Drive one course with one detector; returns (metrics dict, track). `on_frame(image,
    perception output, lines result, navigation state, command)` is called for every frame
    (the video writer)."""
    camera, gains = camera or default_camera(), gains or ControlGains()
    vehicle, params = vehicle or VehicleParams(), params or SimParams()
    renderer = CourseRenderer(course, camera, look_from_style(look, np.random.default_rng([seed, 3])), seed)
    navigation = NavigationFilter(camera=camera)
    log, track = CourseLog(course.length_m, course.junction_s_m), Track()
    frame_period_s = 1.0 / params.fps
    steps_per_frame = max(1, round(frame_period_s / params.physics_dt_s))
    time_limit_s = params.time_limit_factor * course.length_m / max(gains.surge_m_s, 0.05) + 20.0

    def put_on_line(s_m: float):
        xy, direction = course.line_point(s_m)
        state = VehicleState(
            xy[0] - vehicle.bow_m * math.cos(direction),
            xy[1] - vehicle.bow_m * math.sin(direction),
            direction,
            surge_m_s=gains.surge_m_s,
        )
        return state, ControllerState(Command(gains.surge_m_s, 0.0, 0.0, "follow"))

    state, controller = put_on_line(0.0)
    applied, pending = controller.command, deque()
    t_s, s_m, unseen_s, step, frame_index = 0.0, 0.0, 0.0, 0, 0
    while True:
        camera_xy = state.camera_xy(vehicle)
        s_m, cross_track_m, line_direction = course.locate(camera_xy, s_m)
        if s_m >= course.length_m:
            log.finished = True
            break
        if t_s > time_limit_s:
            break
        if step % steps_per_frame == 0:
            image, truth = renderer.render(camera_xy, state.yaw_rad, frame_index)
            start = time.perf_counter()
            perceived = detector.run(image, truth)
            steering = steer(perceived, LINE_PARAMS, navigation)
            latency_ms = params.latency_ms if params.latency_ms is not None else (time.perf_counter() - start) * 1000
            lines, signal = steering.lines, steering.navigation
            unseen_s = 0.0 if steering.followed is not None else unseen_s + frame_period_s
            command, controller = control_step(signal, controller, frame_period_s, gains)
            pending.append((t_s + latency_ms / 1000, command))
            heading_error = (line_direction - state.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            log.frame(cross_track_m, math.degrees(heading_error), signal.line_lost, latency_ms)
            track.xy.append(camera_xy)
            track.modes.append(command.mode)
            if on_frame is not None:
                on_frame(image, perceived, lines, signal, command)
            frame_index += 1
            if unseen_s > UNSEEN_LIMIT_S or abs(cross_track_m) > CROSS_TRACK_LIMIT_M:
                log.intervention(s_m)
                track.interventions_xy.append(camera_xy)
                state, controller = put_on_line(s_m)
                applied, unseen_s = controller.command, 0.0
                pending.clear()
                navigation.reset()
        while pending and pending[0][0] <= t_s + 1e-9:
            applied = pending.popleft()[1]
        state = step_vehicle(state, applied, course.current_m_s, params.physics_dt_s, vehicle)
        t_s += params.physics_dt_s
        step += 1
    log.distance_m = min(s_m, course.length_m)
    log.sim_seconds = t_s
    return log.result(), track


def course_plan(courses: int, length_m: float, seed: int, looks=LOOKS) -> list[tuple[int, str]]:
    """(course seed, look) of each course of a suite: seeds seed, seed+1, ...; the look follows
    the course's seed, so a course is the same course in any suite."""
    return [(seed + i, looks[(seed + i) % len(looks)]) for i in range(courses)]


def run_suite(
    detectors: list[str],
    courses: int = 10,
    length_m: float = 100.0,
    seed: int = 0,
    *,
    looks=LOOKS,
    out: str | Path | None = None,
    camera: CameraModel | None = None,
    gains: ControlGains | None = None,
    params: SimParams | None = None,
    progress: bool = False,
    runtime: str | None = None,
    precision: str = "auto",
    threads: int | None = None,
    input_size: tuple[int, int] | None = None,
) -> dict:
    """Every detector on the same courses. With `out`, each run keeps a top-down plot and an MP4
    of the camera view. Ctrl-C stops after the run in progress is dropped; what finished is
    returned (`interrupted`: true)."""
    from .pictures import RunVideo, write_top_down

    if courses < 1 or not length_m > 0:
        raise ClvitError(
            f"--courses {courses} and --length-m {length_m:g}: need at least one course of positive length"
        )
    for look in looks:
        if look not in LOOK_NAMES:
            raise ClvitError(f"look {look!r}: choose from {', '.join(LOOK_NAMES)}")
    # fail on a bad name before any work
    made = [make_detector(spec, runtime, precision, threads, input_size) for spec in detectors]
    camera, params = camera or default_camera(), params or SimParams()
    out = Path(out) if out is not None else None
    per_course: dict[str, list[dict]] = {d.name: [] for d in made}
    plan = course_plan(courses, length_m, seed, looks)
    interrupted = False
    # a bar on a terminal, one line per finished run otherwise
    report = progress_bar(desc="sim", total=len(plan) * len(made), unit="run", enabled=progress, every=1)
    try:
        for course_seed, look in plan:
            course = make_course(course_seed, length_m)
            for detector in made:
                video = None
                if out is not None:
                    video = RunVideo(out / f"{detector.name}_course{course_seed}.mp4", params.fps)
                started = time.perf_counter()
                try:
                    result, track = run_course(
                        course,
                        detector,
                        look,
                        camera=camera,
                        gains=gains,
                        params=params,
                        seed=course_seed,
                        on_frame=video,
                    )
                finally:
                    if video is not None:
                        video.close()
                result.update(
                    course_seed=course_seed,
                    look=look,
                    length_m=length_m,
                    wall_seconds=round(time.perf_counter() - started, 1),
                )
                if out is not None:
                    write_top_down(out / f"{detector.name}_course{course_seed}.png", course, track)
                per_course[detector.name].append(result)
                report.set_postfix(
                    last=f"{detector.name} course {course_seed} ({look}) "
                    f"{result['interventions']} interventions in {result['distance_m']:.0f} m"
                )
                report.update(1)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        report.close()
    return {
        "courses": courses,
        "length_m": length_m,
        "seed": seed,
        "looks": list(looks),
        "camera": {
            "width": camera.width,
            "height": camera.height,
            "height_m": camera.height_m,
            "pitch_deg": round(math.degrees(camera.pitch_rad), 2),
        },
        "latency_ms": params.latency_ms,
        "fps": params.fps,
        "interrupted": interrupted,
        "detectors": {
            d.name: {
                "summary": summarise(per_course[d.name]),
                "courses": [public(r) for r in per_course[d.name]],
                **({"runs_on": d.runs_on} if d.runs_on else {}),
            }
            for d in made
        },
    }
