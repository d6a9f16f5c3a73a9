"""End-to-end latency (frame read -> command sent) and frames per second of `clvit follow` on a
960x540 video with clvit-light in ONNX Runtime, with no output and with each output, the runs
interleaved so that every configuration sees the same load. Then the outputs' own cost per frame,
timed in-process on the same frames (wall and CPU time of the calls).

    python bench/follow_latency.py --frames 150 --fps 30 --repeats 2 --threads 2

The model has random weights (seed 0): its speed does not depend on them, but its mask is not a
trained model's, so the `lines` stage sees noise rather than a caveline.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
W, H = 960, 540


def make_inputs(folder: Path, frames: int, fps: float) -> tuple[Path, Path, Path]:
    import torch

    from clvit.checkpoint import ModelMeta
    from clvit.export import export_onnx
    from clvit.models import create_model

    onnx_path = folder / "clvit-light-960x540.onnx"
    if not onnx_path.exists():
        torch.manual_seed(0)
        export_onnx(
            create_model("clvit-light").eval(),
            onnx_path,
            (W, H),
            meta=ModelMeta(model="clvit-light", width=W, height=H),
        )
    video = folder / "line-960x540.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    rng = np.random.default_rng(0)
    for i in range(frames):
        image = rng.integers(10, 60, (H, W, 3), dtype=np.uint8)
        x = int(W / 2 + 120 * np.sin(i / 20))
        cv2.line(image, (x, 0), (x + 60, H - 1), (230, 230, 230), 5)
        writer.write(image)
    writer.release()
    camera = folder / "cam.yaml"
    camera.write_text(
        "width: 960\nheight: 540\nfx: 700.0\nfy: 700.0\ncx: 479.5\ncy: 269.5\nmount: {height_m: 0.8, pitch_deg: 45}\n"
    )
    return onnx_path, video, camera


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mavlink_receiver(port: int, stop: threading.Event) -> threading.Thread:
    from pymavlink import mavutil

    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")

    def drain():
        while not stop.is_set():
            link.recv_match(blocking=True, timeout=0.1)
        link.close()

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    return thread


def foxglove_client(port: int, stop: threading.Event) -> threading.Thread:
    """A viewer subscribed to every channel, reading everything sent."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    def view():
        for _ in range(100):  # the server starts with the run
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
                break
            except OSError:
                time.sleep(0.1)
        else:
            return
        channels = []
        with ws:
            while not stop.is_set():
                try:
                    data = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the run ended and the server went away
                    return
                if isinstance(data, str):
                    message = json.loads(data)
                    if message.get("op") == "advertise":
                        new = [c["id"] for c in message["channels"]]
                        ws.send(
                            json.dumps(
                                {
                                    "op": "subscribe",
                                    "subscriptions": [
                                        {"id": len(channels) + i, "channelId": cid} for i, cid in enumerate(new)
                                    ],
                                }
                            )
                        )
                        channels += new

    thread = threading.Thread(target=view, daemon=True)
    thread.start()
    return thread


def run_follow(args, onnx_path, video, camera, outputs: list[str], helpers) -> dict:
    stop = threading.Event()
    extra = []
    for output in outputs:
        if output == "mavlink":
            port = free_port()
            mavlink_receiver(port, stop)
            extra += ["--mavlink", f"udpout:127.0.0.1:{port}"]
        elif output == "record":
            extra += ["--record", str(Path(helpers) / "run.mcap")]
        elif output == "foxglove":
            port = free_port(socket.SOCK_STREAM)
            extra += ["--foxglove", str(port)]
            foxglove_client(port, stop)
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=str(args.threads))
    command = [
        sys.executable,
        "-m",
        "clvit",
        "follow",
        str(video),
        "--weights",
        str(onnx_path),
        "--threads",
        str(args.threads),
        "--camera",
        str(camera),
        "--json",
        "--first-frame-timeout",
        "60",
        "--detector-timeout",
        "10",
        *extra,
    ]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    stop.set()
    if done.returncode != 0:
        raise SystemExit(f"follow failed: {done.stderr[-2000:]}")
    records = [json.loads(line) for line in done.stdout.splitlines()]
    frames = [r for r in records if "frame" in r][args.skip :]
    summary = records[-1]["summary"]
    total = np.array([r["latency_ms"]["total"] for r in frames])
    stages = {k: float(np.median([r["latency_ms"][k] for r in frames])) for k in frames[0]["latency_ms"]}
    return {
        "outputs": "+".join(outputs) or "none",
        "frames": len(frames),
        "fps": summary["fps"],
        "dropped": summary["dropped"],
        "total_ms_median": float(np.median(total)),
        "total_ms_p95": float(np.percentile(total, 95)),
        "stages_ms_median": stages,
        "command": " ".join(
            [
                "clvit",
                "follow",
                "VIDEO",
                "--weights",
                "MODEL",
                "--threads",
                str(args.threads),
                "--camera",
                "cam.yaml",
                "--json",
                *[e if not e.startswith(("udpout", "/")) and not e.isdigit() else "..." for e in extra],
            ]
        ),
    }


def time_outputs(video: Path, repeats: int = 40) -> dict:
    """Wall and CPU ms per frame of each output's calls, in this process, on 960x540 frames."""
    from clvit.control import Command
    from clvit.lines import Line, LineResult
    from clvit.live.loop import CapturedFrame, Detection, FrameResult
    from clvit.live.mavlink import MavlinkOutput
    from clvit.live.publish import FramePublisher
    from clvit.navigation import NavigationState

    capture = cv2.VideoCapture(str(video))
    ok, bgr = capture.read()
    capture.release()
    image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    mask = np.zeros((H, W), np.uint8)
    cv2.line(mask, (480, 0), (540, H - 1), 1, 12)
    line = Line(480.0, 0.0, 540.0, 539.0, 83.6, 0.0, 5000.0)
    nav = NavigationState(-6.4, 0.0, False, heading_error_rad=0.1, cross_track_m=0.05, metric=True)

    def result(i):
        frame = CapturedFrame(i, image, time.time_ns(), "camera_optical_frame", 0.0, 0.0)
        return FrameResult(
            Detection(frame, mask, LineResult(W, H, line, [line]), line, nav, 0.0, 1.0, 1.0),
            Command(0.4, 0.0, 0.1, "follow"),
            None,
            {"capture": 1.0, "inference": 1.0, "lines": 1.0, "control": 1.0, "total": 4.0},
            0,
        )

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        stop = threading.Event()
        port = free_port()
        mavlink_receiver(port, stop)
        cases = {
            "mavlink (command)": lambda: MavlinkOutput(f"udpout:127.0.0.1:{port}", rate_hz=1e6),
            "record (frame)": lambda: FramePublisher("/clvit", record=Path(tmp) / "t.mcap"),
            "foxglove, a viewer subscribed (frame)": lambda: FramePublisher("/clvit", foxglove_port=0),
        }
        for name, make in cases.items():
            output = make()
            if "viewer" in name:
                foxglove_client(output.port, stop)
                time.sleep(1.0)
            walls, cpus = [], []
            for i in range(repeats):
                r = result(i)
                wall, cpu = time.perf_counter(), time.thread_time()
                if "mavlink" in name:
                    output.command(r.command, None, time.monotonic())
                else:
                    output.frame(r)
                walls.append((time.perf_counter() - wall) * 1000)
                cpus.append((time.thread_time() - cpu) * 1000)
            output.close()
            out[name] = {"wall_ms_median": float(np.median(walls[5:])), "cpu_ms_median": float(np.median(cpus[5:]))}
        stop.set()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip", type=int, default=3, help="warm-up frames left out of the statistics")
    parser.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "clvit-follow-bench"))
    parser.add_argument("--save", help="write the runs as JSON here")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    onnx_path, video, camera = make_inputs(work, args.frames, args.fps)
    configs = [[], ["mavlink"], ["record"], ["foxglove"], ["mavlink", "record", "foxglove"]]
    runs = []
    load = [os.getloadavg()[0]]
    for _ in range(args.repeats):
        for outputs in configs:
            runs.append(run_follow(args, onnx_path, video, camera, outputs, work))
            load.append(os.getloadavg()[0])
            print(json.dumps(runs[-1]), flush=True)
    calls = time_outputs(video)
    report = {
        "runs": runs,
        "output_calls": calls,
        "load_average_1min": load,
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    print(json.dumps(calls, indent=1))
    print("load average (1 min) during the runs:", [round(v, 1) for v in load])
    print(
        "| outputs | frames | fps | dropped | total ms median | total ms p95 | capture | inference | lines | control |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        s = r["stages_ms_median"]
        print(
            f"| {r['outputs']} | {r['frames']} | {r['fps']} | {r['dropped']} | {r['total_ms_median']:.1f} | "
            f"{r['total_ms_p95']:.1f} | {s['capture']:.1f} | {s['inference']:.1f} | {s['lines']:.1f} "
            f"| {s['control']:.1f} |"
        )
    if args.save:
        Path(args.save).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
