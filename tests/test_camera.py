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


# --- independent references: the module docstring's ray formula, applied point by point ------


def floor_point(cam: CameraModel, u: float, v: float) -> np.ndarray:
    """The floor point pixel (u, v) sees: X = h (cos p - b sin p) / (sin p + b cos p), Y = -h a / (...)."""
    a, b = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    s, c = math.sin(cam.pitch_rad), math.cos(cam.pitch_rad)
    return np.array([cam.height_m * (c - b * s), -cam.height_m * a]) / (s + b * c)


def line_through(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(heading in [-pi/2, pi/2), signed distance of the line from the origin, left positive)."""
    d = (q - p) / np.linalg.norm(q - p)
    if d[0] < 0 or (d[0] == 0 and d[1] > 0):
        d = -d
    return math.atan2(d[1], d[0]), float(p @ np.array([-d[1], d[0]]))


@pytest.mark.parametrize(
    "pitch_deg,ends",
    [
        (90.0, (100, 500, 900, 40)),
        (60.0, (50, 530, 700, 200)),
        (35.0, (900, 520, 300, 300)),  # given right to left: the heading still points forward
        (10.0, (680, 270, 900, 490)),
        (60.0, (0, 400, 959, 400)),  # straight across: heading -pi/2 exactly, never +pi/2
    ],
)
def test_floor_line_agrees_with_the_ray_formula_point_by_point(pitch_deg, ends):
    cam = camera(pitch_deg)
    x1, y1, x2, y2 = ends
    heading, cross = line_through(floor_point(cam, x1, y1), floor_point(cam, x2, y2))
    line = floor_line(cam, *ends)
    assert line.heading_error_rad == pytest.approx(heading, abs=1e-9)
    assert line.cross_track_m == pytest.approx(cross, abs=1e-9)
    assert -math.pi / 2 <= line.heading_error_rad < math.pi / 2


def test_a_line_straight_across_heads_right_whichever_way_it_is_given():
    cam = camera(90.0)  # v = 200 is 0.7 m ahead; straight across, pointing right (-y)
    for ends in [(0, 200, 960, 200), (960, 200, 0, 200)]:
        line = floor_line(cam, *ends)
        assert line.heading_error_rad == pytest.approx(-math.pi / 2)
        assert line.cross_track_m == pytest.approx(0.7)  # the left normal of "right" is forward


def test_coincident_points_and_a_line_wholly_above_the_horizon_give_none():
    cam = camera(90.0)
    assert floor_line(cam, 300, 200, 300, 200) is None
    assert floor_line(camera(10.0), 100, 0, 900, 240) is None  # both ends above v = 252.4


@pytest.mark.parametrize(
    "heading_deg,ends",
    [
        (-45.0, (680, 270, 900, 490)),  # leaning right, down the image; the foot (580, 170) is above the horizon
        (30.0, (480, 270, 480 - 100 * math.tan(math.radians(30)), 370)),
        (0.0, (400, 100, 400, 500)),
    ],
)
def test_signal_to_floor_line_equals_the_image_line_it_describes(heading_deg, ends):
    """The pixel signal of an image line (clvit.navigation: angle a = heading + 90 deg, offset
    = n . (centre - p), n = (-sin a, cos a)) gives the floor line of the image line itself,
    also at pitch 10 deg where the signal's reference point lies above the horizon."""
    x1, y1, x2, y2 = ends
    a = math.radians(heading_deg + 90.0)
    offset_px = -math.sin(a) * (480 - x1) + math.cos(a) * (270 - y1)
    cam = camera(10.0)
    want = line_through(floor_point(cam, x1, y1), floor_point(cam, x2, y2))
    line = floor_line_from_signal(cam, heading_deg, offset_px, 960, 540)
    assert (line.heading_error_rad, line.cross_track_m) == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize(
    "ends,inside",
    [
        ((100, 100, 800, 400), (100, 100, 800, 400)),  # inside: unchanged
        ((-100, 100, 1100, 100), (0, 100, 959, 100)),  # horizontal, both sides
        ((-100, 0, 1100, 0), (0, 0, 959, 0)),  # along the top row
        ((480, -1000, 480, 2000), (480, 0, 480, 539)),  # vertical, both ends
        ((100, 100, 100, 1000), (100, 100, 100, 539)),  # one end inside
        ((900, 100, 1000, 100), (900, 100, 959, 100)),  # clipped on the right only
        ((-10, -20, 30, 60), (0, 0, 30, 60)),  # (-10, -20) + t (40, 80): x = 0 at t 1/4, y = 0 at 1/4
        ((958.8, 100, 959.3, 100), (958.8, 100, 959, 100)),  # a fraction of a pixel over the edge
        ((1000, 600, 1100, 700), (1000, 600, 1100, 700)),  # wholly outside: the segment itself
        ((-100, -100, -50, -50), (-100, -100, -50, -50)),
        ((0, -5, 10, -5), (0, -5, 10, -5)),  # a row above the image
    ],
)
def test_clip_to_image_keeps_the_part_inside_the_pixel_grid(ends, inside):
    from clvit.camera import _clip_to_image

    clipped = _clip_to_image(np.array(ends, np.float64).reshape(2, 2), 960, 540)
    assert clipped.ravel().tolist() == pytest.approx(list(inside), abs=1e-9)


def test_smallest_camera_and_focal_lengths_below_one_pixel_are_accepted():
    cam = CameraModel(1, 1, 0.5, 0.5, 0.0, 0.0, height_m=1.0, pitch_rad=math.pi / 2)
    assert (cam.width, cam.height, cam.fx, cam.fy) == (1, 1, 0.5, 0.5)


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(width=0), "image size 0x540 must be positive"),
        (dict(height=0), "image size 960x0 must be positive"),
        (dict(cx=math.nan), "cx must be a finite number"),
        (dict(fx=0.0), "focal lengths fx=0, fy=100 must be positive"),
        (dict(fy=0.0), "focal lengths fx=100, fy=0 must be positive"),
        (dict(height_m=-1.0), "impossible mount: height_m -1 must be above the line's plane (> 0)"),
        (
            dict(pitch_rad=math.radians(-30)),
            "impossible mount: pitch -30 deg looks at or above the horizon; it must be in (0, 90] deg down",
        ),
        (dict(distortion=(0.1, 0.2, 0.3)), "3 distortion coefficients; expected one of 4, 5, 8, 12, 14"),
    ],
)
def test_impossible_cameras_give_the_exact_message(change, message):
    values = dict(width=960, height=540, fx=100.0, fy=100.0, cx=480.0, cy=270.0, height_m=1.0, pitch_rad=1.0)
    with pytest.raises(ClvitError) as e:
        CameraModel(**{**values, **change})
    assert str(e.value) == message


def test_flat_layout_reads_its_distortion(tmp_path):
    path = tmp_path / "cam.yaml"
    path.write_text(FLAT_YAML.replace("mount:", "distortion: [0.1, -0.02, 0, 0]\nmount:"))
    assert load_camera(path).distortion == (0.1, -0.02, 0.0, 0.0)


@pytest.mark.parametrize(
    "text,message",
    [
        (FLAT_YAML.replace("fx: 350", "fx: '350'"), "fx '350': expected a number"),
        (FLAT_YAML.replace("mount:", "distortion: 3\nmount:"), "distortion: expected a list of numbers"),
        (FLAT_YAML.replace("mount:", "distortion: [0, 0, x, 0]\nmount:"), "distortion 'x': expected a number"),
        (
            FLAT_YAML.replace("mount: {height_m: 1.2, pitch_rad: 0.5}", "mount: 3"),
            "mount: expected a mapping with height_m and pitch_deg (or pitch_rad)",
        ),
        (FLAT_YAML.replace("height_m: 1.2", "height_m: high"), "mount.height_m 'high': expected a number"),
        (FLAT_YAML.replace("pitch_rad: 0.5", "pitch_deg: steep"), "mount.pitch_deg 'steep': expected a number"),
        (FLAT_YAML.replace("pitch_rad: 0.5", "pitch_rad: steep"), "mount.pitch_rad 'steep': expected a number"),
        (FLAT_YAML.replace(", pitch_rad: 0.5", ""), "missing 'pitch_deg (or pitch_rad)'"),
        (FLAT_YAML.replace("width: 480", "width: 480.5"), "image size 480.5x270: expected whole numbers of pixels"),
        (FLAT_YAML.replace("height: 270", "height: true"), "image size 480xTrue: expected whole numbers of pixels"),
        (ROS_YAML.replace("0.0, 0.0, 1.0]", "0.0]"), "camera_matrix.data: expected 9 numbers, got 7"),
        (ROS_YAML.replace("702.0", "tall"), "camera_matrix.data 'tall': expected a number"),
        (ROS_YAML.replace("  data: [-0.1", "  data: [z"), "distortion 'z': expected a number"),
        (
            ROS_YAML.replace("camera_matrix:\n", "camera_matrix: 3\nold:\n"),
            "malformed camera file (expected the ROS camera_info or the flat layout)",
        ),
    ],
)
def test_bad_camera_files_give_the_exact_message(tmp_path, text, message):
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(ClvitError) as e:
        load_camera(path)
    assert str(e.value) == f"{path}: {message}"


def test_unreadable_and_unparsable_camera_files(tmp_path):
    import yaml

    with pytest.raises(ClvitError, match=r": cannot read camera file \("):
        load_camera(tmp_path)  # a folder
    path = tmp_path / "cam.yaml"
    path.write_bytes(b"width: \xff\n")
    with pytest.raises(ClvitError, match=r"cam\.yaml: cannot read camera file \(.*codec"):
        load_camera(path)
    bad = "width: [1, 2\n"
    with pytest.raises(yaml.YAMLError) as reference:
        yaml.safe_load(bad)
    path.write_text(bad)
    with pytest.raises(ClvitError) as e:
        load_camera(path)
    assert str(e.value) == f"{path}: not valid YAML ({str(reference.value).splitlines()[0]})"


def test_body_from_optical_columns_are_the_image_axes_in_the_vehicle_frame():
    p = math.radians(30.0)
    rotation = camera(30.0).body_from_optical()
    right, down, axis = rotation.T
    assert right == pytest.approx([0.0, -1.0, 0.0])  # image right is the vehicle's right (-y)
    assert down == pytest.approx([-math.sin(p), 0.0, -math.cos(p)])
    assert axis == pytest.approx([math.cos(p), 0.0, -math.sin(p)])  # forward, pitched down
    assert rotation @ rotation.T == pytest.approx(np.eye(3)) and np.linalg.det(rotation) == pytest.approx(1.0)


def test_scaled_to_keeps_pixel_centres_on_pixel_centres():
    cam = CameraModel(960, 540, 700.0, 702.0, 481.0, 269.0, height_m=0.8, pitch_rad=0.6, distortion=(0.1, 0, 0, 0))
    assert cam.scaled_to(960, 540) is cam
    small = cam.scaled_to(480, 180)  # x by 1/2, y by 1/3: x' + 0.5 = (x + 0.5) s
    assert (small.width, small.height) == (480, 180)
    assert (small.fx, small.fy) == pytest.approx((350.0, 234.0))
    assert (small.cx, small.cy) == pytest.approx((481.5 / 2 - 0.5, 269.5 / 3 - 0.5))
    assert (small.height_m, small.pitch_rad, small.distortion) == (0.8, 0.6, (0.1, 0, 0, 0))


def test_a_pixel_exactly_on_the_horizon_sees_no_floor_and_warns_nothing():
    # pitch atan(1/8): the ray through b = -1/8 (v = 270 - 12.5) is horizontal, w = cos p b + sin p = 0
    cam = camera(math.degrees(math.atan(0.125)))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        points = cam.image_to_floor([[480.0, 257.5], [480.0, 200.0], [480.0, 400.0]])
    assert np.isnan(points[:2]).all() and points[2] == pytest.approx(floor_point(cam, 480.0, 400.0))


def test_integer_pixels_work_with_distortion_too():
    cam = camera(60.0, distortion=(-0.2, 0.0, 0.0, 0.0, 0.0))
    assert cam.image_to_floor([[520, 300]]) == pytest.approx(cam.image_to_floor([[520.0, 300.0]]))
