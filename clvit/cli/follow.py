"""`clvit follow`: a live camera in, steering commands and a live view out."""

from __future__ import annotations

import argparse
import json
import sys

from ._common import add_runtime_arguments, add_weights_argument, port_number, positive_int, positive_number


def _target(text: str) -> tuple[int, int]:
    try:
        system, component = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SYSTEM:COMPONENT, e.g. 1:1, got {text!r}") from None
    return system, component


def _namespace(text: str) -> str:
    from ..errors import ClvitError
    from ..ros_topics import check_namespace

    try:
        return check_namespace(text)
    except ClvitError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_command(sub) -> None:
    f = sub.add_parser(
        "follow",
        help="follow the caveline live: camera in; MAVLink, a Foxglove view and an MCAP recording out",
        description="Run the detector on the newest frame of SOURCE (stale frames are dropped), turn the "
        "navigation signal into velocity commands with the controller 'clvit sim' uses, and send them. "
        "Fail-safe: a stalled camera or detector, or a line lost beyond the controller's hold time, "
        "commands neutral (no surge, sway or yaw; depth held); Ctrl-C and SIGTERM send neutral before "
        "exit. clvit never arms the vehicle or changes its mode. Without --camera the signal has no "
        "metres and the commands stay neutral (watch only). See docs/follow.md.",
        epilog="example: clvit follow 0 --weights model.onnx --camera cam.yaml --mavlink udpout:127.0.0.1:14550 "
        "--foxglove --record dive.mcap",
    )
    f.add_argument(
        "source",
        metavar="SOURCE",
        help="camera index (0) or device (/dev/video0), stream URL (rtsp://..., or a GStreamer "
        "pipeline if OpenCV has GStreamer), video file, or ROS 1 .bag / ROS 2 bag folder",
    )
    add_weights_argument(f)
    add_runtime_arguments(f, spin=True)
    f.add_argument("--threads", type=positive_int, help="CPU threads for the model")
    f.add_argument(
        "--camera",
        metavar="CAM.yaml",
        help="camera file (intrinsics + mount, see docs/follow.md): "
        "the signal in metres and radians the controller needs",
    )
    f.add_argument("--control", metavar="GAINS.yaml", help="controller gains (flat YAML of clvit.control.ControlGains)")
    f.add_argument("--topic", help="image topic of a bag (needed when it has several)")
    f.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="a video or bag: every frame in turn, none dropped, instead of at its own rate",
    )
    f.add_argument("--max-frames", type=positive_int, metavar="N", help="stop after N frames read")
    f.add_argument(
        "--frame-id",
        default="camera_optical_frame",
        help="frame_id of the camera's messages (a bag's own frame_id wins); default camera_optical_frame",
    )
    f.add_argument("--ns", type=_namespace, default="/clvit", help="ROS namespace of the topics (default /clvit)")
    f.add_argument(
        "--mavlink",
        metavar="URL",
        help="send commands over MAVLink: udpout:HOST:PORT, tcp:HOST:PORT, udpin:HOST:PORT or a serial device[,BAUD]",
    )
    f.add_argument(
        "--mavlink-rate",
        type=positive_number,
        default=10.0,
        metavar="HZ",
        help="most setpoints per second (default 10)",
    )
    f.add_argument(
        "--mavlink-target",
        type=_target,
        default=(1, 1),
        metavar="SYS:COMP",
        help="the autopilot's system and component id (default 1:1)",
    )
    f.add_argument(
        "--foxglove",
        type=port_number,
        nargs="?",
        const=8765,
        metavar="PORT",
        help="live view: Foxglove WebSocket server on 127.0.0.1 (default port 8765)",
    )
    f.add_argument("--record", metavar="OUT.mcap", help="record the topics (ROS 2 messages) to an MCAP file")
    f.add_argument(
        "--camera-timeout",
        type=positive_number,
        default=1.0,
        metavar="S",
        help="no frame for S seconds -> neutral (default 1)",
    )
    f.add_argument(
        "--detector-timeout",
        type=positive_number,
        default=2.0,
        metavar="S",
        help="detector busy on one frame for S seconds -> neutral (default 2)",
    )
    f.add_argument(
        "--first-frame-timeout",
        type=positive_number,
        default=10.0,
        metavar="S",
        help="no first frame within S seconds (opening included) is an error (default 10)",
    )
    f.add_argument(
        "--json",
        action="store_true",
        help='JSON Lines on stdout: one object per processed frame, then {"summary": ...}',
    )
    f.set_defaults(handler=run_follow)


def run_follow(args) -> int:
    import signal

    from ..camera import load_camera
    from ..control import load_gains
    from ..errors import ClvitError
    from ..inference import Predictor, leave_cores_to_runtime
    from ..live.loop import Detector, FollowLoop, LineFollower, LoopParams
    from ..live.sources import check_file_source, open_live_source
    from ..navigation import NavigationFilter
    from ..shipped import weights_or_shipped

    camera = load_camera(args.camera) if args.camera else None
    gains = load_gains(args.control) if args.control else None
    check_file_source(args.source, args.topic)
    predictor = Predictor.from_weights(
        weights_or_shipped(args.weights),
        runtime=args.runtime,
        threads=args.threads,
        spin=not args.no_spin,
        precision=args.precision,
        size=args.input_size,
    )
    leave_cores_to_runtime(predictor)
    if camera is None:
        sys.stderr.write("warning: no --camera: the signal has no metres, so the commands stay neutral (watch only)\n")
    outputs = []
    try:
        if args.mavlink:
            from ..live.mavlink import MavlinkOutput

            outputs.append(MavlinkOutput(args.mavlink, args.mavlink_rate, *args.mavlink_target))
        if args.foxglove is not None or args.record:
            from ..live.publish import FramePublisher

            publisher = FramePublisher(args.ns, record=args.record, foxglove_port=args.foxglove)
            outputs.append(publisher)
            if publisher.port is not None:
                sys.stderr.write(f"foxglove: ws://127.0.0.1:{publisher.port}\n")
    except ClvitError:
        for output in outputs:
            output.close()
        raise

    status = _Status(args.json)
    loop = FollowLoop(
        lambda: open_live_source(args.source, args.topic),
        Detector(predictor, navigation=NavigationFilter(camera=camera)),
        LineFollower(gains),
        outputs,
        LoopParams(
            camera_timeout_s=args.camera_timeout,
            detector_timeout_s=args.detector_timeout,
            first_frame_timeout_s=args.first_frame_timeout,
            as_fast_as_possible=args.as_fast_as_possible,
            max_frames=args.max_frames,
        ),
        frame_id=args.frame_id,
        on_frame=status.frame,
    )
    previous = {
        sig: signal.signal(sig, lambda number, _: loop.stop(signal.Signals(number).name))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        try:
            summary = loop.run()
        except ClvitError as e:
            raise ClvitError(f"{args.source}: {e}" if args.source not in str(e) else str(e)) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary.model_input = predictor.input_size_text
    status.done(summary)
    return 0


class _Status:
    """A status line on stderr once a second; with --json a JSON line per frame on stdout."""

    def __init__(self, json_lines: bool):
        import time

        self.json_lines, self.clock, self.last_s = json_lines, time.monotonic, 0.0

    def frame(self, result) -> None:
        if self.json_lines:
            sys.stdout.write(json.dumps(result.to_dict()) + "\n")
            sys.stdout.flush()
        now = self.clock()
        if now - self.last_s < 1.0:
            return
        self.last_s = now
        nav, c, lat = result.detection.navigation, result.command, result.latency_ms
        signal = (
            "line lost"
            if nav.line_lost
            else f"heading {nav.heading_error_deg:+.1f} deg offset {nav.lateral_offset_px:+.0f} px"
        )
        state = f"NEUTRAL ({result.failsafe})" if result.failsafe else c.mode
        sys.stderr.write(
            f"frame {result.detection.frame.index}: {signal} | surge {c.surge_m_s:.2f} m/s sway "
            f"{c.sway_m_s:+.2f} m/s yaw {c.yaw_rate_rad_s:+.2f} rad/s {state} | latency ms "
            + " ".join(f"{k} {v:.0f}" for k, v in lat.items())
            + f" | dropped {result.dropped}\n"
        )

    def done(self, summary) -> None:
        if self.json_lines:
            sys.stdout.write(json.dumps({"summary": summary.to_dict()}) + "\n")
        else:
            s = summary.to_dict()
            sys.stderr.write(
                f"follow: {s['frames']} frames ({s['fps']} fps, model at {s['model_input']}), {s['dropped']} "
                f"dropped, latency median {s['latency_total_ms_median']} ms p95 {s['latency_total_ms_p95']} ms; "
                f"stopped by {s['stopped_by']}\n"
            )
