"""Pictures of a run: the top-down plot of course and track, and the MP4 of the camera view.

Both are drawn with OpenCV (no plotting library needed); the video's overlay is clvit.detect's
(mask tinted, lines, navigation signal) with the controller's command added below it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..detect import OverlayVideo, draw_overlay
from ..io import write_image
from .course import Course

MODE_BGR = {"follow": (80, 200, 60), "hold": (0, 200, 240), "stopped": (40, 40, 230)}
PLOT_MAX_SIDE_PX = 1000


class RunVideo:
    """on_frame callback of clvit.sim.run.run_course that writes the annotated camera view."""

    def __init__(self, path: Path, fps: float):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.video = OverlayVideo(Path(path), fps)

    def __call__(self, image, perceived, lines, signal, command) -> None:
        mask = perceived > 0.5 if np.issubdtype(perceived.dtype, np.floating) else perceived > 0
        frame = draw_overlay(image, mask.astype(np.uint8), lines, signal)
        h, w = frame.shape[:2]
        scale = max(0.35, min(w, h) / 540)
        text = f"{command.mode} {command.surge_m_s:.2f} m/s {command.yaw_rate_rad_s:+.2f} rad/s"
        if signal.cross_track_m is not None:
            text += f" y {signal.cross_track_m:+.2f} m"
        origin = (round(10 * scale), h - round(12 * scale))
        for colour, extra in (((0, 0, 0), 2), ((255, 255, 255), 0)):
            cv2.putText(
                frame,
                text,
                origin,
                cv2.FONT_HERSHEY_SIMPLEX,
                0.8 * scale,
                colour,
                max(1, round(2 * scale)) + extra,
                cv2.LINE_AA,
            )
        self.video.write(frame)

    def close(self):
        return self.video.close()


def write_top_down(path: Path, course: Course, track) -> None:
    """Passage walls (grey), main line (white; gaps dark), branches (blue), markers, the camera's
    track coloured by controller mode (green follow, yellow hold, red stopped), interventions (red
    crosses)."""
    centre, left = course.centreline[:, :2], None
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    walls = [centre + left * course.width_m[:, None] / 2, centre - left * course.width_m[:, None] / 2]
    everything = np.concatenate(walls + [course.line[:, :2]] + [b[:, :2] for b in course.branches])
    lo, hi = everything.min(axis=0) - 1.0, everything.max(axis=0) + 1.0
    scale = PLOT_MAX_SIDE_PX / max(hi - lo)
    w, h = (int((hi - lo)[0] * scale) + 1, int((hi - lo)[1] * scale) + 1)
    canvas = np.full((h, w, 3), 30, np.uint8)

    def px(points):  # world (x right, y up) -> image (y down)
        p = np.asarray(points, np.float64).reshape(-1, 2)
        return np.column_stack([(p[:, 0] - lo[0]) * scale, (hi[1] - p[:, 1]) * scale]).round().astype(np.int32)

    for wall in walls:
        cv2.polylines(canvas, [px(wall)], False, (120, 120, 120), 2, cv2.LINE_AA)
    for branch in course.branches:
        cv2.polylines(canvas, [px(branch[:, :2])], False, (220, 140, 60), 1, cv2.LINE_AA)
    line_px = px(course.line[:, :2])
    cv2.polylines(canvas, [line_px], False, (255, 255, 255), 1, cv2.LINE_AA)
    for i in np.flatnonzero(course.line_hidden):
        cv2.circle(canvas, tuple(int(v) for v in line_px[i]), 1, (70, 70, 70), -1)
    for marker in course.markers:
        cv2.circle(canvas, tuple(int(v) for v in px(marker.position[:2])[0]), 3, (0, 140, 255), -1)
    points = px(track.xy) if track.xy else np.zeros((0, 2), np.int32)
    for a, b, mode in zip(points[:-1], points[1:], track.modes[1:], strict=True):
        if np.abs(a - b).max() < 0.5 * scale:  # not across an intervention's jump
            cv2.line(
                canvas,
                tuple(int(v) for v in a),
                tuple(int(v) for v in b),
                MODE_BGR.get(mode, (200, 200, 200)),
                2,
                cv2.LINE_AA,
            )
    for x, y in px(track.interventions_xy) if track.interventions_xy else []:
        cv2.drawMarker(canvas, (int(x), int(y)), (40, 40, 230), cv2.MARKER_TILTED_CROSS, 14, 2)
    write_image(path, cv2.cvtColor(canvas, cv2.COLOR_BGR2RGB))
