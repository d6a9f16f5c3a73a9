"""Camera model: image lines to floor lines, checked against hand-computed geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clvit.camera import CameraModel, floor_line, floor_line_from_signal, load_camera
from clvit.errors import ClvitError


def camera(pitch_deg: float, height_m: float = 1.0, f: float = 100.0, **kw) -> CameraModel:
    return CameraModel(
        width=960,
        height=540,
        fx=f,
        fy=f,
        cx=480.0,
        cy=270.0,
        height_m=height_m,
        pitch_rad=math.radians(pitch_deg),
        **kw,
    )


def test_straight_down_metres_are_pixels_times_height_over_focal_length():
    cam = camera(90.0, height_m=2.0, f=200.0)
    # 100 px right of the centre and 50 px above it: 100 * 2 / 200 = 1 m right, 0.5 m ahead
    ((x, y),) = cam.image_to_floor([[580.0, 220.0]])
    assert (x, y) == pytest.approx((0.5, -1.0))
    line = floor_line(cam, 580, 0, 580, 540)  # vertical image line at u = 580
    assert line.heading_error_rad == pytest.approx(0.0, abs=1e-9)
    assert line.cross_track_m == pytest.approx(-1.0)


def test_straight_down_leaning_line():
    cam = camera(90.0)
    # through the centre and (580, 170): 1 m ahead and 1 m right -> heads 45 deg to the right
    line = floor_line(cam, 480, 270, 580, 170)
    assert line.heading_error_rad == pytest.approx(-math.pi / 4)
    assert line.cross_track_m == pytest.approx(0.0, abs=1e-9)
    # the same line shifted 50 px left: the perpendicular distance is 0.5 m * cos 45, to the left
    line = floor_line(cam, 430, 270, 530, 170)
    assert line.cross_track_m == pytest.approx(0.5 * math.cos(math.pi / 4))


def test_pitch_45_centre_and_one_focal_length_below():
    cam = camera(45.0)
    points = cam.image_to_floor([[480.0, 270.0], [480.0, 370.0], [580.0, 270.0]])
    assert points[0] == pytest.approx((1.0, 0.0))  # h / tan 45
    assert points[1] == pytest.approx((0.0, 0.0), abs=1e-12)  # 45 + 45 deg: straight below
    # a = 1 at the centre row: the ray (cos p, -1, -sin p) reaches z = -1 at t = 1/sin p
    assert points[2] == pytest.approx((1.0, -math.sqrt(2)))


def test_pitched_camera_line_parallel_to_travel():
    """A floor line parallel to x at Y = +0.5 m, pitch 30 deg, h = 0.8: project two of its
    points by hand and recover it."""
    pitch, h, f = math.radians(30.0), 0.8, 400.0
    cam = camera(30.0, height_m=h, f=f)

    def project(X, Y):  # camera at (0, 0, h); right, down and optical axes in the vehicle frame
        rel = np.array([X, Y, -h])
        right, down = np.array([0, -1, 0]), np.array([-math.sin(pitch), 0, -math.cos(pitch)])
        axis = np.array([math.cos(pitch), 0, -math.sin(pitch)])
        z = rel @ axis
        return 480 + f * (rel @ right) / z, 270 + f * (rel @ down) / z

    line = floor_line(cam, *project(1.0, 0.5), *project(4.0, 0.5))
    assert line.heading_error_rad == pytest.approx(0.0, abs=1e-9)
    assert line.cross_track_m == pytest.approx(0.5)


def test_signal_round_trip_and_scaling():
    # vertical image line 60 px right of centre in a 480x270 frame = 120 px at 960x540
    cam = camera(90.0)
    line = floor_line_from_signal(cam, 0.0, 60.0, 480, 270)
    assert line.cross_track_m == pytest.approx(-1.2, abs=0.01)  # 120 px * 1 m / 100 px (cx moves 0.25 px)
    assert line.heading_error_rad == pytest.approx(0.0, abs=1e-9)


def test_line_above_the_horizon_has_no_floor_line():
    cam = camera(10.0)  # the horizon is at v = 270 - 100 tan 10 = 252.4
    assert floor_line(cam, 0, 100, 960, 100) is None
    assert floor_line(cam, 480, 0, 480, 540) is not None


def test_distortion_is_removed():
    # with k1 = 0 the distortion path must agree with the pinhole path
    plain, zero = camera(60.0), camera(60.0, distortion=(0.0, 0.0, 0.0, 0.0, 0.0))
    pts = [[520.0, 300.0], [430.0, 320.0]]  # within |a|, |b| < 1, where the model converges
    assert zero.image_to_floor(pts) == pytest.approx(plain.image_to_floor(pts))
    barrel = camera(60.0, distortion=(-0.2, 0.0, 0.0, 0.0, 0.0))
    assert not np.allclose(barrel.image_to_floor(pts), plain.image_to_floor(pts))


ROS_YAML = """\
image_width: 960
image_height: 540
camera_name: bow
camera_matrix:
  rows: 3
  cols: 3
  data: [700.0, 0.0, 481.0, 0.0, 702.0, 269.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.01, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
mount:
  height_m: 0.8
  pitch_deg: 35
"""

FLAT_YAML = "width: 480\nheight: 270\nfx: 350\nfy: 350\ncx: 240\ncy: 135\nmount: {height_m: 1.2, pitch_rad: 0.5}\n"


def test_both_file_layouts(tmp_path):
    (tmp_path / "ros.yaml").write_text(ROS_YAML)
    cam = load_camera(tmp_path / "ros.yaml")
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (960, 540, 700.0, 702.0, 481.0, 269.0)
    assert cam.distortion == (-0.1, 0.01, 0.0, 0.0, 0.0)
    assert cam.height_m == 0.8 and cam.pitch_rad == pytest.approx(math.radians(35))
    (tmp_path / "flat.yaml").write_text(FLAT_YAML)
    cam = load_camera(tmp_path / "flat.yaml")
    assert (cam.width, cam.fx, cam.height_m, cam.pitch_rad, cam.distortion) == (480, 350.0, 1.2, 0.5, ())


@pytest.mark.parametrize(
    "text,problem",
    [
        (None, "no such camera file"),
        ("width: [1, 2\n", "not valid YAML"),
        ("- 1\n- 2\n", "expected a YAML mapping"),
        (FLAT_YAML.replace("fx: 350\n", ""), "missing 'fx'"),
        (FLAT_YAML.replace("fx: 350", "fx: abc"), "expected a number"),
        (FLAT_YAML.replace("mount: {height_m: 1.2, pitch_rad: 0.5}\n", ""), "missing 'mount'"),
        (FLAT_YAML.replace("pitch_rad: 0.5", "pitch_rad: 0.0"), "horizon"),
        (FLAT_YAML.replace("pitch_rad: 0.5", "pitch_rad: -0.3"), "horizon"),
        (ROS_YAML.replace("pitch_deg: 35", "pitch_deg: 95"), "horizon"),
        (FLAT_YAML.replace("height_m: 1.2", "height_m: 0"), "impossible mount"),
        (FLAT_YAML.replace("fx: 350", "fx: -350"), "focal"),
        (ROS_YAML.replace("0.0, 0.0, 1.0]", "0.0]"), "expected 9 numbers"),
        (ROS_YAML.replace("camera_matrix:\n", "camera_matrix: 3\nold:\n"), "malformed"),
    ],
)
def test_bad_camera_files_name_the_file_and_the_problem(tmp_path, text, problem):
    path = tmp_path / "cam.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ClvitError) as e:
        load_camera(path)
    assert str(e.value).startswith(str(path)) and problem in str(e.value)
