"""The bow camera's view of a course: our own perspective projection of the 3-D scene.

Why this approach: a cave lit by the vehicle's lamp shows only a few metres of passage, so the
scene near the camera is a floor, two walls and a ceiling, and the caveline is a thin 3-D
polyline on them. Casting one ray per pixel against those four planes (numpy, vectorised) and
projecting the line's 3-D points through the same pinhole gives exact perspective (the line
narrows and converges with distance, its width is the rope's diameter over the depth) at
about the cost of the 2-D renderer, runs headless on any CPU, and needs no OpenGL stack. The
price is that the walls are flat locally (a bend is drawn straight beyond a few metres, where
the lamp barely reaches) and the line's visibility is tested against that depth map.

Per frame:

1. Camera pose: the camera model's mounting (clvit.camera: pitch, height above the floor)
   turned by the vehicle's yaw, at the bow.
2. Passage: the floor (with the local slope), walls and ceiling as planes aligned with the
   centreline 3 m ahead; every pixel's ray meets the nearest one: depth, surface, texture
   coordinates (world-anchored, so the rock moves past as the vehicle does).
3. Light: the vehicle's lamp at the camera, a cone along the optical axis; irradiance falls
   off with distance squared and with the water's attenuation per colour (there and back),
   times the cosine of incidence; backscatter adds a veil of the water's haze colour that
   grows with the distance the ray travels through lit water, plus lit specks.
4. Caveline and branches: their 3-D points projected, hidden where the depth map is nearer
   (beyond a bend), drawn with width fx * diameter / depth (thinner than a pixel: fainter);
   the ground-truth mask is the same drawing where it covers at least a quarter of a pixel,
   minus markers (arrows, cookies), which cover the line.
5. Camera: slight defocus, the synth renderer's tone curve (a square root), sensor noise,
   auto exposure.

Looks come from the synthetic renderer's site styles (`clvit.data.synth.SITE_STYLES`: rock
colours, water attenuation and haze, line colours and widths), plus HELD_OUT_LOOKS that no
site style has (for detectors trained on the synth sites); the textures are drawn here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraModel
from ..data.synth import SITE_STYLES
from .course import Course

TEXTURE_PX = 256
FINE_TEXEL_M, COARSE_TEXEL_M = 0.01, 0.1
SYNTH_VIEW_DISTANCE_M, SYNTH_FOCAL_PX = 1.5, 800.0  # how a synth line width in px reads as a diameter
LAMP_HALF_WIDTH_RAD = math.radians(35.0)
VIEW_RANGE_M = 14.0
MASK_MIN_COVERAGE = 64  # of 255: a quarter of a pixel
_SHIFT = 4  # OpenCV draws at 1/16 px


@dataclass(frozen=True)
class Look:
    """What the water, the rock and the line look like (colours in linear light)."""

    name: str
    rock_dark: np.ndarray
    rock_light: np.ndarray
    attenuation_per_m: np.ndarray
    haze: np.ndarray
    line_rgb: np.ndarray
    rope_diameter_m: float
    backscatter: float = 0.06  # strength of the lit-water veil


# Looks no synth site style has, for courses a detector trained on the synth sites has not seen:
# dark basalt with a white line in clear blue water; a thin line in murky, brown water.
# (rock dark, rock light, attenuation per m, haze, line colour, rope diameter m, backscatter), sRGB
HELD_OUT_LOOKS = {
    "basalt": (
        (0.16, 0.16, 0.18),
        (0.34, 0.33, 0.35),
        (0.30, 0.10, 0.07),
        (0.10, 0.24, 0.34),
        (0.90, 0.90, 0.88),
        0.008,
        0.05,
    ),
    "murky": (
        (0.42, 0.35, 0.25),
        (0.62, 0.53, 0.40),
        (0.40, 0.30, 0.34),
        (0.46, 0.42, 0.28),
        (0.78, 0.74, 0.60),
        0.006,
        0.20,
    ),
}
LOOK_NAMES = tuple(SITE_STYLES) + tuple(HELD_OUT_LOOKS)


def look_from_style(name: str, rng: np.random.Generator) -> Look:
    """A look from a synth site style (the line's colour and age drawn from the style's) or
    one of HELD_OUT_LOOKS."""
    if name in HELD_OUT_LOOKS:
        dark, light, attenuation, haze, line, diameter_m, backscatter = HELD_OUT_LOOKS[name]
        return Look(
            name,
            np.square(np.asarray(dark, np.float32)),
            np.square(np.asarray(light, np.float32)),
            np.asarray(attenuation, np.float32),
            np.asarray(haze, np.float32),
            np.square(np.asarray(line, np.float32)) * float(rng.uniform(0.7, 1.0)),
            diameter_m,
            backscatter,
        )
    style = SITE_STYLES[name]
    colour = np.square(np.asarray(style.line_colours[int(rng.integers(len(style.line_colours)))], np.float32))
    width_px = float(np.mean(style.line_width_px_at_960))
    return Look(
        name,
        np.square(np.asarray(style.rock_dark, np.float32)),
        np.square(np.asarray(style.rock_light, np.float32)),
        np.asarray(style.water_attenuation_per_m, np.float32),
        np.asarray(style.haze, np.float32),
        colour * float(rng.uniform(*style.line_brightness)),
        width_px * SYNTH_VIEW_DISTANCE_M / SYNTH_FOCAL_PX,
    )


def tileable_noise(rng: np.random.Generator, size_px: int, falloff: float = 1.6) -> np.ndarray:
    """Periodic fractal noise in [0, 1] (white noise with a 1/f^falloff spectrum): it tiles
    without seams, so a small texture covers a whole cave."""
    freq = np.fft.fftfreq(size_px)
    radius = np.hypot(*np.meshgrid(freq, freq))
    radius[0, 0] = 1.0
    spectrum = np.fft.fft2(rng.standard_normal((size_px, size_px))) / radius**falloff
    spectrum[0, 0] = 0.0
    noise = np.real(np.fft.ifft2(spectrum))
    noise = (noise - noise.min()) / max(float(np.ptp(noise)), 1e-9)
    return noise.astype(np.float32)


def _sample(texture: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, texel_m: float) -> np.ndarray:
    """Bilinear texture lookup at surface coordinates in metres, the texture repeating."""
    size = texture.shape[0]
    map_x, map_y = u_m * np.float32(1 / texel_m), v_m * np.float32(1 / texel_m)
    # remap wraps any coordinate but holds them in 16-bit integers: shift by whole tiles first
    map_x -= np.float32(math.floor(float(map_x.min()) / size) * size)
    map_y -= np.float32(math.floor(float(map_y.min()) / size) * size)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


class CourseRenderer:
    """Renders frames of one course through one camera with one look.

    Smooth fields (depth, light, texture coordinates) are computed on a grid of half the
    resolution and enlarged; the texture, the line and the markers are drawn at full size."""

    def __init__(self, course: Course, camera: CameraModel, look: Look, seed: int):
        self.course, self.camera, self.look, self.seed = course, camera, look, seed
        rng = np.random.default_rng([seed, 7])
        self.fine, self.coarse = tileable_noise(rng, TEXTURE_PX, 1.3), tileable_noise(rng, TEXTURE_PX, 2.0)
        w, h = camera.width, camera.height
        self.low_size = (max(8, w // 2), max(8, h // 2))
        lw, lh = self.low_size
        # pixel centres of the low grid, in full-resolution pixels
        u, v = np.meshgrid((np.arange(lw) + 0.5) * (w / lw) - 0.5, (np.arange(lh) + 0.5) * (h / lh) - 0.5)
        ab = camera.normalised(np.column_stack([u.ravel(), v.ravel()]))
        rays = np.column_stack([ab, np.ones(len(ab))]) @ camera.body_from_optical().T
        self.rays_body = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).reshape(lh, lw, 3).astype(np.float32)
        self.noise = np.random.default_rng([seed, 13]).normal(0.0, 1.0, (h + 64, w, 3)).astype(np.float32)

    def pose(self, camera_xy: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera position (3,) and world-from-optical rotation (columns: image right, down, axis)."""
        position = np.array([camera_xy[0], camera_xy[1], self.course.floor_z(camera_xy) + self.camera.height_m])
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return position, yaw @ self.camera.body_from_optical()

    def render(self, camera_xy: np.ndarray, yaw_rad: float, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8 frame, caveline mask uint8 {0, 1}) seen from the camera at camera_xy."""
        rng = np.random.default_rng([self.seed, 11, frame_index])
        size = (self.camera.width, self.camera.height)
        position, rotation = self.pose(camera_xy, yaw_rad)
        c, s = np.float32(math.cos(yaw_rad)), np.float32(math.sin(yaw_rad))
        rb = self.rays_body
        rays = np.stack([c * rb[..., 0] - s * rb[..., 1], s * rb[..., 0] + c * rb[..., 1], rb[..., 2]], -1)
        depth, u_m, v_m, cos_incidence = self._surfaces(position, rays)
        angle = np.arccos(np.clip(rays @ rotation[:, 2].astype(np.float32), -1.0, 1.0))
        spot = np.exp(-np.square(angle / np.float32(LAMP_HALF_WIDTH_RAD)))
        beta = self.look.attenuation_per_m
        d = np.maximum(depth, 0.2)[..., None]
        irradiance = cv2.resize((spot * cos_incidence)[..., None] * np.exp(-2.0 * beta * d) / (d * d), size)
        lit_water = 1.0 - np.exp(-beta * np.minimum(d, 6.0))
        veil = cv2.resize(self.look.backscatter * spot[..., None] * self.look.haze * lit_water, size)
        u_m, v_m = cv2.resize(u_m, size), cv2.resize(v_m, size)
        value = 0.55 * _sample(self.fine, u_m, v_m, FINE_TEXEL_M) + 0.45 * _sample(
            self.coarse, u_m, v_m, COARSE_TEXEL_M
        )
        albedo = self.look.rock_dark + value[..., None] * (self.look.rock_light - self.look.rock_dark)
        image = albedo * irradiance

        coverage, line_mask = self._lines(position, rotation, depth)
        ys, xs = np.nonzero(coverage)
        alpha = coverage[ys, xs, None].astype(np.float32) / 255.0
        under = image[ys, xs]
        image[ys, xs] = under + alpha * (self.look.line_rgb * irradiance[ys, xs] - under)
        self._markers(image, line_mask, position, rotation, irradiance)
        image += veil
        self._specks(image, cv2.resize(spot, size), rng)
        return self._expose(image, rng), line_mask

    # --- steps ---------------------------------------------------------------------------

    def _surfaces(self, position, rays):
        """Depth (m), texture coordinates (m) and cosine of incidence of the surface every ray
        meets (float32 maps of the low grid)."""
        course = self.course
        n = len(course.centreline)
        i = course.nearest_centreline(position[:2])
        j = min(i + 12, n - 1)
        if j - i < 2:
            i, j = max(0, n - 13), n - 1
        origin = course.centreline[i]
        chord = course.centreline[j, :2] - origin[:2]
        chord_m = float(np.linalg.norm(chord))
        t = chord / chord_m
        left = np.array([-t[1], t[0]])
        slope = (course.centreline[j, 2] - origin[2]) / chord_m
        half_width = float(course.width_m[min(i + 6, n - 1)]) / 2
        ceiling = float(course.ceiling_m[min(i + 6, n - 1)])
        along_p = float((position[:2] - origin[:2]) @ t)
        lateral_p = float(np.clip((position[:2] - origin[:2]) @ left, -half_width + 0.1, half_width - 0.1))
        d_along = rays[..., 0] * np.float32(t[0]) + rays[..., 1] * np.float32(t[1])
        d_left = rays[..., 0] * np.float32(left[0]) + rays[..., 1] * np.float32(left[1])
        d_z = rays[..., 2]
        floor_at_p = origin[2] + slope * along_p
        with np.errstate(divide="ignore", invalid="ignore"):
            vertical = d_z - np.float32(slope) * d_along
            candidates = np.stack(
                [
                    np.float32(floor_at_p - position[2]) / vertical,
                    np.float32(floor_at_p + ceiling - position[2]) / vertical,
                    np.float32(half_width - lateral_p) / d_left,
                    np.float32(-half_width - lateral_p) / d_left,
                ]
            )
        candidates[~(candidates > 1e-3)] = np.inf  # behind the camera, parallel, or NaN
        surface = np.argmin(candidates, axis=0)
        depth = np.minimum(np.take_along_axis(candidates, surface[None], 0)[0], np.float32(40.0))
        # texture coordinates: world x, y on floor and ceiling; along the passage and up on
        # walls (shifted, so the walls do not repeat the floor)
        on_wall = surface >= 2
        along_world = np.float32(i * 0.25 + along_p) + depth * d_along
        u_m = np.where(on_wall, along_world + 50.0, np.float32(position[0]) + depth * rays[..., 0])
        v_m = np.where(
            on_wall,
            np.float32(position[2]) + depth * d_z + 20.0 * (surface == 3),
            np.float32(position[1]) + depth * rays[..., 1],
        )
        cos_incidence = np.maximum(np.where(on_wall, np.abs(d_left), np.abs(d_z)), np.float32(0.05))
        return depth, u_m.astype(np.float32), v_m.astype(np.float32), cos_incidence

    def _project(self, points, position, rotation):
        """Pixels (N,2), depth along the axis (N,) and distance (N,) of world points."""
        rel = points - position
        cam = rel @ rotation  # columns of rotation: right, down, axis
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.camera.fx * cam[:, 0] / z + self.camera.cx
            v = self.camera.fy * cam[:, 1] / z + self.camera.cy
        return np.column_stack([u, v]), z, np.linalg.norm(rel, axis=1)

    def _visible_runs(self, points, hidden, position, rotation, depth):
        """The polyline's runs of points in front of the camera and not behind a surface."""
        px, z, dist = self._project(points, position, rotation)
        w, h = self.camera.width, self.camera.height
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h) & (z > 0.15)
        lh, lw = depth.shape  # the depth map is on the low grid
        ui = np.clip(np.nan_to_num(px[:, 0]) * (lw / w), 0, lw - 1).astype(int)
        vi = np.clip(np.nan_to_num(px[:, 1]) * (lh / h), 0, lh - 1).astype(int)
        unoccluded = ~inside | (dist <= depth[vi, ui] * 1.04 + 0.05)
        ok = (z > 0.15) & (dist < VIEW_RANGE_M) & unoccluded & ~hidden
        runs, start = [], None
        for k, good in enumerate(np.append(ok, False)):
            if good and start is None:
                start = k
            elif not good and start is not None:
                if k - start >= 2:
                    runs.append((px[start:k], z[start:k]))
                start = None
        return runs

    def _lines(self, position, rotation, depth):
        """Coverage (uint8, 255 = a full pixel) of the caveline and branches, and the mask."""
        course = self.course
        coverage = np.zeros((self.camera.height, self.camera.width), np.uint8)
        near = np.linalg.norm(course.line[:, :2] - position[:2], axis=1) < VIEW_RANGE_M
        polylines = [(course.line[near], course.line_hidden[near])]
        for branch in course.branches:
            close = np.linalg.norm(branch[:, :2] - position[:2], axis=1) < VIEW_RANGE_M
            polylines.append((branch[close], np.zeros(int(close.sum()), bool)))
        for points, hidden in polylines:
            if len(points) < 2:
                continue
            for px, z in self._visible_runs(points, hidden, position, rotation, depth):
                width_px = self.camera.fx * self.look.rope_diameter_m / ((z[:-1] + z[1:]) / 2)
                thickness = np.maximum(1, np.round(width_px)).astype(int)
                value = np.minimum(255, np.round(16 * np.minimum(1.0, width_px)) * 16).astype(int)  # 16 levels
                key = thickness * 1000 + value
                fixed = np.round(px * (1 << _SHIFT)).astype(np.int32)
                begin = 0
                for k in range(1, len(key) + 1):  # one polyline call per run of equal width
                    if k == len(key) or key[k] != key[begin]:
                        cv2.polylines(
                            coverage,
                            [fixed[begin : k + 1].reshape(-1, 1, 2)],
                            False,
                            int(min(255, value[begin])),
                            int(thickness[begin]),
                            cv2.LINE_AA,
                            _SHIFT,
                        )
                        begin = k
        return coverage, (coverage >= MASK_MIN_COVERAGE).astype(np.uint8)

    def _markers(self, image, mask, position, rotation, irradiance):
        h, w = mask.shape
        for marker in self.course.markers:
            if np.linalg.norm(marker.position[:2] - position[:2]) > 8.0:
                continue
            d = np.append(marker.direction, 0.0)
            n = np.array([-d[1], d[0], 0.0])
            r = marker.size_m / 2
            if marker.kind == "arrow":
                outline = [d * r, -d * r + n * r * 0.8, -d * r * 0.4, -d * r - n * r * 0.8]
            else:
                outline = [
                    r * (math.cos(a) * d + math.sin(a) * n) for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)
                ]
            px, z, _ = self._project(marker.position + np.array(outline), position, rotation)
            if (z <= 0.15).any():
                continue
            cover = np.zeros((h, w), np.uint8)
            cv2.fillPoly(
                cover, [np.round(px * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)], 255, cv2.LINE_AA, _SHIFT
            )
            ys, xs = np.nonzero(cover)
            if not len(ys):
                continue
            alpha = cover[ys, xs, None].astype(np.float32) / 255.0
            colour = np.square(np.asarray(marker.rgb, np.float32)) * irradiance[ys, xs]
            image[ys, xs] += alpha * (colour - image[ys, xs])
            mask[cover > 0] = 0

    def _specks(self, image, spot, rng):
        h, w = spot.shape
        count = int(rng.integers(10, 40))
        ys, xs = rng.integers(0, h, count), rng.integers(0, w, count)
        brightness = rng.uniform(0.02, 0.25, count).astype(np.float32) * spot[ys, xs]
        image[ys, xs] += brightness[:, None]

    def _expose(self, image, rng):
        """Auto exposure (the brightest tenth of the frame at 0.4 before the tone curve), defocus, tone curve, noise."""
        luma = image[::4, ::4].mean(axis=2)
        gain = 0.4 / max(float(np.percentile(luma, 90)), 1e-4)
        image = cv2.GaussianBlur(image * np.float32(gain), (0, 0), 0.6)
        image = np.sqrt(np.clip(image, 0.0, 1.0))
        row = int(rng.integers(0, 65))  # a slice of noise made once: drawing it per frame costs more
        image += np.float32(0.015) * self.noise[row : row + image.shape[0]]
        return (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
