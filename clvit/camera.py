"""A calibrated, mounted camera: from a caveline in pixels to the line on the floor in metres.

1. `load_camera`: read a camera file (YAML): the intrinsics a calibration tool writes plus
   how the camera is mounted (height above the line's plane, pitch down), checked on load.
2. `CameraModel.scaled_to`: the same camera for frames of another size (intrinsics scale).
3. `CameraModel.floor_homography`: the 3x3 map from undistorted normalised image coordinates
   to the floor plane, from the mounting alone (`image_to_floor` applies it to pixels, with
   the distortion removed by cv2.undistortPoints).
4. `floor_line`: an image line (a `clvit.lines.Line`, or angle/offset) -> `FloorLine`: the
   line's heading and cross-track error in the vehicle frame.

Frames and signs (REP 103): the vehicle frame has x forward, y left, z up, its origin on the
line's plane straight below the camera; angles are counter-clockwise positive, in radians.
`heading_error_rad` is the direction of the line (taken pointing forward) in that frame, in
[-pi/2, pi/2): positive when the line turns left, i.e. the vehicle should yaw left (positive
yaw rate). `cross_track_m` is the signed perpendicular distance from the origin to the line:
positive when the line lies to the left. (The pixel signal of `clvit.navigation` is the
other way round: positive there means "steer right" on screen.)

Mounting: the camera's optical axis lies in the vehicle's x-z plane, pitched down by `pitch`
from the horizontal; 90 deg looks straight down. The ray through pixel (u, v) has normalised
coordinates a = (u - cx) / fx, b = (v - cy) / fy; in the vehicle frame it points along

    a * (0, -1, 0) + b * (-sin p, 0, -cos p) + (cos p, 0, -sin p)      (image right, down, axis)

and meets the plane z = -h at X = h (cos p - b sin p) / (sin p + b cos p), Y = -h a / (sin p +
b cos p), so rays with sin p + b cos p <= 0 (at or above the horizon) never reach it.

Hand-worked examples (h = 1 m, fx = fy = 100 px, centre (480, 270)):

- pitch 90 deg (straight down): X = -h b, Y = -h a, so metres = pixels * h / f. A vertical
  image line at u = 580 is 1 m to the right: heading 0, cross-track -1.0 m.
- pitch 45 deg: the centre pixel sees the floor at X = h / tan 45 = 1 m; the pixel fy below
  the centre (b = 1) sees X = 0, the point straight below the camera.

Camera files (both are YAML; `mount` is required in both):

    # ROS camera_info, as camera_calibration writes it       # flat
    image_width: 960                                       width: 960
    image_height: 540                                      height: 540
    camera_matrix: {rows: 3, cols: 3,                      fx: 700.0
      data: [700, 0, 480, 0, 700, 270, 0, 0, 1]}           fy: 700.0
    distortion_model: plumb_bob                            cx: 480.0
    distortion_coefficients: {rows: 1, cols: 5,            cy: 270.0
      data: [0, 0, 0, 0, 0]}                               distortion: [0, 0, 0, 0, 0]
    mount: {height_m: 0.8, pitch_deg: 35}                  mount: {height_m: 0.8, pitch_deg: 35}

`pitch_rad` may stand for `pitch_deg`. Distortion uses OpenCV's coefficient order (k1, k2,
p1, p2[, k3, ...]); ROS's `plumb_bob` and `rational_polynomial` are that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from .errors import ClvitError

_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)  # what cv2.undistortPoints accepts


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    height_m: float  # camera above the line's plane
    pitch_rad: float  # optical axis below the horizontal; pi/2 looks straight down
    distortion: tuple[float, ...] = ()

    def __post_init__(self):
        check_camera(self)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled_to(self, width: int, height: int) -> CameraModel:
        """The camera for frames resized to width x height (the intrinsics scale with them)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        # pixel centres stay pixel centres: x' + 0.5 = (x + 0.5) * s
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def body_from_optical(self) -> np.ndarray:
        """Rotation whose columns are the image's right, down and optical axes in the vehicle
        frame (x forward, y left, z up)."""
        s, c = math.sin(self.pitch_rad), math.cos(self.pitch_rad)
        return np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])

    def floor_homography(self) -> np.ndarray:
        """H with (X w, Y w, w) = H (a, b, 1) for normalised image coordinates (a, b)."""
        s, c, h = math.sin(self.pitch_rad), math.cos(self.pitch_rad), self.height_m
        return np.array([[0.0, -h * s, h * c], [-h, 0.0, 0.0], [0.0, c, s]])

    def normalised(self, points_px: np.ndarray) -> np.ndarray:
        """Pixels (N,2) -> undistorted normalised coordinates (N,2)."""
        points = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
        if any(self.distortion):
            return cv2.undistortPoints(points, self.matrix, np.array(self.distortion)).reshape(-1, 2)
        return np.column_stack([(points[:, 0, 0] - self.cx) / self.fx, (points[:, 0, 1] - self.cy) / self.fy])

    def image_to_floor(self, points_px: np.ndarray) -> np.ndarray:
        """Pixels (N,2) -> floor points (N,2) X forward, Y left in metres; NaN where the pixel
        sees no floor (at or above the horizon)."""
        ab = self.normalised(points_px)
        mapped = np.column_stack([ab, np.ones(len(ab))]) @ self.floor_homography().T
        w = mapped[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(w > 1e-12, mapped[:, :2] / w, np.nan)


@dataclass(frozen=True)
class FloorLine:
    heading_error_rad: float
    cross_track_m: float


def floor_line(camera: CameraModel, x1: float, y1: float, x2: float, y2: float) -> FloorLine | None:
    """The floor line through two image points (pixels of camera.width x camera.height).
    None when the line's visible part lies wholly at or above the horizon, or the points
    coincide."""
    ab = camera.normalised(_clip_to_image(np.array([[x1, y1], [x2, y2]], np.float64), camera.width, camera.height))
    homogeneous = np.column_stack([ab, np.ones(2)])
    H = camera.floor_homography()
    if not ((homogeneous @ H.T)[:, 2] > 1e-9).any():
        return None
    image_line = np.cross(homogeneous[0], homogeneous[1])
    if np.linalg.norm(image_line[:2]) < 1e-12:
        return None
    # a line l (l . p = 0) maps through a point map H to H^-T l
    A, B, C = np.linalg.solve(H.T, image_line)
    norm = math.hypot(A, B)
    if norm < 1e-12:  # the horizon itself
        return None
    direction = np.array([B, -A]) / norm
    if direction[0] < 0 or (direction[0] == 0 and direction[1] > 0):
        direction = -direction  # forward along the line; straight across points right
    heading = math.atan2(direction[1], direction[0])
    nearest = -C * np.array([A, B]) / (norm * norm)  # the line's point nearest the origin
    left_normal = np.array([-direction[1], direction[0]])
    return FloorLine(heading, float(nearest @ left_normal))


def _clip_to_image(ends: np.ndarray, width: int, height: int) -> np.ndarray:
    """The part of segment ends[0] -> ends[1] inside the image (Liang-Barsky), or the segment
    itself when none is: distortion models hold only over the image."""
    start, delta = ends[0], ends[1] - ends[0]
    t0, t1 = 0.0, 1.0
    for p, q in (
        (-delta[0], start[0]),
        (delta[0], width - 1 - start[0]),
        (-delta[1], start[1]),
        (delta[1], height - 1 - start[1]),
    ):
        if p == 0:
            if q < 0:
                return ends
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
    if t1 - t0 <= 1e-9:
        return ends
    return np.array([start + t0 * delta, start + t1 * delta])


def floor_line_from_signal(
    camera: CameraModel, heading_error_deg: float, lateral_offset_px: float, width: int, height: int
) -> FloorLine | None:
    """floor_line for the pixel signal of clvit.navigation (heading error, lateral offset)."""
    camera = camera.scaled_to(width, height)
    a = math.radians(heading_error_deg + 90.0)  # the image line's angle, clvit.lines convention
    normal = np.array([-math.sin(a), math.cos(a)])
    centre = np.array([width / 2, height / 2])
    point = centre - lateral_offset_px * normal  # offset = n . (c - p)
    along = np.array([math.cos(a), math.sin(a)]) * math.hypot(width, height)
    return floor_line(camera, *(point - along), *(point + along))


# --- loading ---------------------------------------------------------------------------------


def check_camera(camera: CameraModel) -> None:
    """Raise ClvitError for values no real mounted camera has."""
    if camera.width < 1 or camera.height < 1:
        raise ClvitError(f"image size {camera.width}x{camera.height} must be positive")
    for name in ("fx", "fy", "cx", "cy", "height_m", "pitch_rad"):
        if not math.isfinite(getattr(camera, name)):
            raise ClvitError(f"{name} must be a finite number")
    if camera.fx <= 0 or camera.fy <= 0:
        raise ClvitError(f"focal lengths fx={camera.fx:g}, fy={camera.fy:g} must be positive")
    if camera.height_m <= 0:
        raise ClvitError(f"impossible mount: height_m {camera.height_m:g} must be above the line's plane (> 0)")
    if not 0 < camera.pitch_rad <= math.pi / 2:
        raise ClvitError(
            f"impossible mount: pitch {math.degrees(camera.pitch_rad):g} deg looks at or "
            "above the horizon; it must be in (0, 90] deg down"
        )
    if len(camera.distortion) not in _DISTORTION_LENGTHS:
        raise ClvitError(
            f"{len(camera.distortion)} distortion coefficients; expected one of "
            f"{', '.join(map(str, _DISTORTION_LENGTHS[1:]))}"
        )


def load_camera(path: str | Path) -> CameraModel:
    """Read a camera file (ROS camera_info or flat layout, see the module docstring)."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such camera file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ClvitError(f"{path}: cannot read camera file ({e})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ClvitError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise ClvitError(f"{path}: expected a YAML mapping with the camera's intrinsics and mount")
    try:
        if "camera_matrix" in doc:  # ROS camera_info
            k = _numbers(doc["camera_matrix"]["data"], "camera_matrix.data", 9)
            fx, cx, fy, cy = k[0], k[2], k[4], k[5]
            width, height = doc["image_width"], doc["image_height"]
            distortion = (doc.get("distortion_coefficients") or {}).get("data") or []
        else:
            fx, fy, cx, cy = (_number(doc[key], key) for key in ("fx", "fy", "cx", "cy"))
            width, height = doc["width"], doc["height"]
            distortion = doc.get("distortion") or []
        mount = doc["mount"]
        if not isinstance(mount, dict):
            raise ClvitError("mount: expected a mapping with height_m and pitch_deg (or pitch_rad)")
        height_m = _number(mount["height_m"], "mount.height_m")
        if "pitch_deg" in mount:
            pitch_rad = math.radians(_number(mount["pitch_deg"], "mount.pitch_deg"))
        else:
            pitch_rad = _number(mount["pitch_rad"], "mount.pitch_rad")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (width, height)):
            raise ClvitError(f"image size {width!r}x{height!r}: expected whole numbers of pixels")
        return CameraModel(
            width=width,
            height=height,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            height_m=height_m,
            pitch_rad=pitch_rad,
            distortion=tuple(_numbers(distortion, "distortion")),
        )
    except KeyError as e:
        missing = e.args[0]
        if missing == "pitch_rad":
            missing = "pitch_deg (or pitch_rad)"
        raise ClvitError(f"{path}: missing {missing!r}") from None
    except (TypeError, AttributeError):
        raise ClvitError(f"{path}: malformed camera file (expected the ROS camera_info or the flat layout)") from None
    except ClvitError as e:
        raise ClvitError(f"{path}: {e}") from None


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ClvitError(f"{name} {value!r}: expected a number")
    return float(value)


def _numbers(values, name: str, count: int | None = None) -> list[float]:
    if not isinstance(values, (list, tuple)):
        raise ClvitError(f"{name}: expected a list of numbers")
    if count is not None and len(values) != count:
        raise ClvitError(f"{name}: expected {count} numbers, got {len(values)}")
    return [_number(v, name) for v in values]
