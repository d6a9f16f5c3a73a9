"""`clvit sim`: closed-loop caveline following in simulated caves, detector x metric."""

from __future__ import annotations

import json

from ._common import add_input_size_argument, add_runtime_arguments, positive_int


def add_command(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="follow the line in simulated caves and measure how far each detector gets",
        description="Closed loop: a simulated vehicle renders its bow camera's view of a generated "
        "cave passage, detects the caveline, turns it into the navigation signal with the camera "
        "model and steers by the controller (the code the vehicle runs). Every detector drives the "
        "same courses; prints one table (detector x metric). Ctrl-C keeps the runs that finished. "
        "Metric names: docs/sim.md. Rendered caves are a stand-in for real ones.",
        epilog="Example: clvit sim --courses 10 --length-m 100 --seed 0 "
        "--detector runs/best.safetensors,classic,oracle --json --out sim-out",
    )
    p.add_argument("--courses", type=int, default=10, help="courses per detector (default: %(default)s)")
    p.add_argument(
        "--length-m", type=float, default=100.0, help="length of each course in metres (default: %(default)s)"
    )
    p.add_argument("--seed", type=int, default=0, help="course i uses seed+i (default: %(default)s)")
    p.add_argument(
        "--detector",
        default="oracle,classic",
        help="comma-separated: oracle (rendered truth), classic (threshold), blind (never a line), "
        "or model files: .safetensors, .onnx, or .xml (an OpenVINO IR) (default: %(default)s)",
    )
    p.add_argument(
        "--looks",
        default="florida,mexico,spain",
        help="looks the courses take in turn (by seed): the synth site styles florida, mexico, spain, "
        "or basalt, murky, which no site style has (default: %(default)s)",
    )
    p.add_argument("--size", default="480x270", help="camera frames WIDTHxHEIGHT (default: %(default)s)")
    p.add_argument(
        "--camera",
        metavar="CAM.yaml",
        default=None,
        help="camera model (ROS camera_info or flat YAML with a mount section); its intrinsics are "
        "scaled to --size. Default: 70 deg wide, 0.8 m above the floor, pitched 35 deg down",
    )
    p.add_argument("--control", metavar="GAINS.yaml", default=None, help="controller gains (see docs/sim.md)")
    p.add_argument("--fps", type=float, default=5.0, help="camera rate in Hz, 5-10 (default: %(default)s)")
    p.add_argument(
        "--latency-ms",
        type=float,
        default=None,
        help="fixed perception latency, for reproducible runs (default: measured per frame)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="keep DIR/results.json, a top-down plot (.png) and a camera video (.mp4) per run",
    )
    add_runtime_arguments(p)
    add_input_size_argument(p)
    p.add_argument("--threads", type=positive_int, help="CPU threads for a model detector")
    p.add_argument("--json", action="store_true", help="print the results as JSON instead of the table")
    p.set_defaults(handler=run_sim_command)


def run_sim_command(args) -> int:
    from pathlib import Path

    from ..camera import load_camera
    from ..control import ControlGains, load_gains
    from ..errors import ClvitError
    from ..io import parse_size, write_json
    from ..sim import SimParams, default_camera, run_suite
    from ..sim.metrics import format_table

    width, height = parse_size(args.size)
    detectors = [d.strip() for d in args.detector.split(",") if d.strip()]
    looks = [look.strip() for look in args.looks.split(",") if look.strip()]
    if not detectors:
        raise ClvitError("--detector: give at least one detector")
    if not 5.0 <= args.fps <= 10.0:
        raise ClvitError(f"--fps {args.fps:g}: the bow camera runs at 5 to 10 Hz")
    if args.latency_ms is not None and not 0 <= args.latency_ms <= 5000:
        raise ClvitError(f"--latency-ms {args.latency_ms:g}: expected 0 to 5000")
    camera = load_camera(args.camera).scaled_to(width, height) if args.camera else default_camera(width, height)
    gains = load_gains(args.control) if args.control else ControlGains()
    results = run_suite(
        detectors,
        args.courses,
        args.length_m,
        args.seed,
        looks=looks,
        out=args.out,
        camera=camera,
        gains=gains,
        params=SimParams(fps=args.fps, latency_ms=args.latency_ms),
        progress=True,
        runtime=args.runtime,
        precision=args.precision,
        threads=args.threads,
        input_size=args.input_size,
    )
    if args.out:
        write_json(Path(args.out) / "results.json", results)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(format_table({name: d["summary"] for name, d in results["detectors"].items()}))
    return 130 if results["interrupted"] else 0
