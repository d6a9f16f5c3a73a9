"""`clvit detect`: the caveline in images, folders, videos, a camera or ROS bags."""

from __future__ import annotations

from ._common import (
    add_line_param_flag,
    add_runtime_arguments,
    add_weights_argument,
    line_params_from_args,
    positive_int,
    report,
)


def add_command(sub) -> None:
    d = sub.add_parser(
        "detect",
        help="detect the caveline in images, folders, videos, a camera or ROS bags",
        description="Run a model on every frame of INPUT and write masks/, overlays/, lines.jsonl "
        "(one JSON object per frame, flushed as it goes), overlay.mp4 for videos, cameras and bags, "
        "and for a ROS bag a new bag with the detections on the topics of docs/ros.md (under --ns, by default "
        "clvit next to the image topic: /camera/clvit/mask, ...). Outputs keep each frame's resolution.",
        epilog="examples: clvit detect dive.mp4 --weights best.safetensors --out det/ ; "
        "clvit detect run.bag --topic /camera/image_raw --weights model.onnx --out det/",
    )
    d.add_argument(
        "input",
        metavar="INPUT",
        help="image, folder of images, video file, camera index (e.g. 0), ROS 1 .bag or ROS 2 bag folder",
    )
    add_weights_argument(d)
    d.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_runtime_arguments(d, spin=True)
    d.add_argument(
        "--topic", help="image topic of a bag (sensor_msgs/Image or CompressedImage); needed when the bag has several"
    )
    d.add_argument("--ns", help="ROS namespace of a bag's detection topics (default: clvit next to the image topic)")
    d.add_argument("--every", type=positive_int, default=1, metavar="K", help="process every K-th frame (default 1)")
    d.add_argument(
        "--max-frames", type=positive_int, metavar="N", help="stop after N processed frames (e.g. for a camera)"
    )
    d.add_argument("--threads", type=positive_int, help="CPU threads for the model")
    d.add_argument(
        "--streams",
        type=positive_int,
        metavar="N",
        help="frames in the model at once, the threads shared out among them (openvino only; default: "
        "2 for openvino unless --threads 1, else 1)",
    )
    d.add_argument(
        "--no-frame-images",
        action="store_true",
        help="skip masks/ and overlays/ (lines.jsonl, the video and the bag are still written)",
    )
    d.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the outputs of an earlier run in DIR (without it, such a DIR is refused)",
    )
    d.add_argument(
        "--stills",
        action="store_true",
        help="every frame stands alone: no navigation signal carried from one to the next (for a folder of "
        "unrelated pictures; without it a folder is a sequence in name order, like a video's frames)",
    )
    d.add_argument("--json", action="store_true", help="print a JSON summary on stdout when done")
    add_line_param_flag(d)
    d.set_defaults(handler=run_detect)


def run_detect(args) -> int:
    from ..detect import run_detection
    from ..inference import Predictor, default_streams, leave_cores_to_runtime, runtime_for
    from ..shipped import weights_or_shipped

    weights = weights_or_shipped(args.weights)
    runtime = args.runtime or runtime_for(weights)
    predictor = Predictor.from_weights(
        weights,
        runtime=runtime,
        threads=args.threads,
        spin=not args.no_spin,
        precision=args.precision,
        size=args.input_size,
        streams=args.streams or default_streams(runtime, args.threads),
    )
    leave_cores_to_runtime(predictor)
    summary = run_detection(
        args.input,
        predictor,
        args.out,
        topic=args.topic,
        every=args.every,
        max_frames=args.max_frames,
        line_params=line_params_from_args(args.param),
        save_images=not args.no_frame_images,
        progress=True,
        namespace=args.ns,
        overwrite=args.overwrite,
        stills=args.stills,
    )
    extra = "".join(
        f", {what} {path}" for what, path in (("video", summary.overlay_video), ("bag", summary.bag)) if path
    )
    if summary.skipped_files:
        extra += f"; {len(summary.skipped_files)} unreadable files skipped (named in the warnings above)"
    report(
        args,
        summary.to_dict(),
        f"{summary.frames} frames ({summary.frames_with_line} with a line), mean model "
        f"latency {summary.mean_latency_ms} ms at {summary.model_input}: {summary.lines_jsonl}{extra}",
    )
    return 0
