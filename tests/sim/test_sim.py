"""The closed-loop simulator: course, renderer against the camera model, the loop, the metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clvit.errors import ClvitError
from clvit.lines import detect_lines
from clvit.navigation import NavigationFilter, NavigationParams
from clvit.sim import SimParams, default_camera, make_course, make_detector, run_course
from clvit.sim.metrics import CourseLog
from clvit.sim.render import CourseRenderer, look_from_style

CAMERA = default_camera(320, 180)
FIXED = SimParams(latency_ms=100.0)


def test_course_is_reproducible_from_seed_and_length():
    a, b, c = make_course(3, 40.0), make_course(3, 40.0), make_course(4, 40.0)
    assert np.array_equal(a.line, b.line) and np.array_equal(a.centreline, b.centreline)
    assert a.junction_s_m == b.junction_s_m and np.array_equal(a.current_m_s, b.current_m_s)
    assert not np.array_equal(a.line[:100], c.line[:100]) or not np.array_equal(a.tie_offs, c.tie_offs)


def test_course_line_stays_inside_the_passage_and_starts_on_it():
    for seed in range(5):
        course = make_course(seed, 60.0)
        assert course.line_length_m >= 60.0
        assert np.allclose(course.line[0, :2], course.centreline[0, :2])
        for point in course.line[::10]:
            i = course.nearest_centreline(point[:2])
            assert np.linalg.norm(point[:2] - course.centreline[i, :2]) < course.width_m[i] / 2


def test_a_branch_leaves_a_straight_stretch_of_the_main_line():
    """A branch tied at a tie-off, where the main line turns, can leave as the main line's mirror
    image; tied mid-stretch it leaves a line that runs straight on. Checked from the geometry:
    the junction lies inside a stretch (>= 30 % of it from either tie-off), the branch starts
    on the main line there and leaves it 35-70 deg off the stretch's direction."""
    junctions = 0
    for seed in range(12):
        course = make_course(seed, 100.0)
        for s_m, branch in zip(course.junction_s_m, course.branches, strict=True):
            junctions += 1
            k = int(np.searchsorted(course.tie_s_m, s_m)) - 1
            lo, hi = course.tie_s_m[k], course.tie_s_m[k + 1]
            assert lo + 0.3 * (hi - lo) <= s_m <= hi - 0.3 * (hi - lo)
            a, b = course.tie_offs[k, :2], course.tie_offs[k + 1, :2]
            stretch = (b - a) / np.linalg.norm(b - a)
            start = branch[0, :2]
            off = start - a
            assert abs(stretch[0] * off[1] - stretch[1] * off[0]) < 0.01  # on the stretch's straight line
            leaves = (branch[-1, :2] - start) / np.linalg.norm(branch[-1, :2] - start)
            assert 35.0 - 1e-6 <= math.degrees(math.acos(np.clip(stretch @ leaves, -1, 1))) <= 70.0 + 1e-6
    assert junctions >= 12  # about one per 50 m


def test_locate_hand_case():
    course = make_course(0, 20.0)
    a, b = course.tie_offs[0, :2], course.tie_offs[1, :2]  # the first stretch is straight
    along = (b - a) / np.linalg.norm(b - a)
    point = a + 1.0 * along - 0.2 * np.array([-along[1], along[0]])  # 1 m along, 0.2 m right of it
    s, cross, direction = course.locate(point, 0.0)
    assert s == pytest.approx(1.0) and direction == pytest.approx(math.atan2(along[1], along[0]))
    assert cross == pytest.approx(0.2)  # the line lies 0.2 m to the left


@pytest.mark.parametrize("offset_m,yaw_deg", [(0.3, 0.0), (-0.3, 0.0), (0.0, 12.0), (0.0, -12.0)])
def test_rendered_view_gives_the_true_signal(offset_m, yaw_deg):
    """Render the straight start of a course from a known pose; the camera model's reading of
    the oracle mask agrees with the pose (up to the line's height above the floor)."""
    course = make_course(0, 20.0)
    renderer = CourseRenderer(course, CAMERA, look_from_style("mexico", np.random.default_rng(0)), 0)
    xy, direction = course.line_point(2.0)
    left = np.array([-math.sin(direction), math.cos(direction)])
    _, mask = renderer.render(xy - offset_m * left, direction + math.radians(yaw_deg), 0)
    signal = NavigationFilter(NavigationParams(smoothing=1.0), camera=CAMERA).update(
        detect_lines(mask).dominant, CAMERA.width, CAMERA.height
    )
    # camera right of the line by offset: the line is offset to the left; turned left by
    # yaw: the line heads yaw to the right
    assert signal.cross_track_m == pytest.approx(offset_m, abs=0.08)
    assert math.degrees(signal.heading_error_rad) == pytest.approx(-yaw_deg, abs=4.0)


def test_oracle_follows_a_10_m_course_without_intervention():
    result, _ = run_course(make_course(0, 10.0), make_detector("oracle"), camera=CAMERA, params=FIXED)
    assert result["finished"] and result["interventions"] == 0
    assert result["distance_m"] == pytest.approx(10.0, abs=0.3)
    assert result["cross_track_p95_m"] < 0.3
    assert result["metres_before_first_intervention"] == result["distance_m"]


def test_oracle_keeps_the_main_line_at_a_junction():
    """Course 5 (20 m) has a junction at 8.4 m whose branch the lines step finds stronger than
    the main line; following the dominant line the vehicle takes it and needs an intervention."""
    course = make_course(5, 20.0)
    assert len(course.junction_s_m) == 1
    result, _ = run_course(course, make_detector("oracle"), camera=CAMERA, params=FIXED, seed=5)
    assert (result["junctions"], result["junctions_right_line"], result["interventions"]) == (1, 1, 0)


def test_blind_detector_needs_interventions():
    result, _ = run_course(make_course(0, 10.0), make_detector("blind"), camera=CAMERA, params=FIXED)
    # it holds heading 3 s (1.5 m), stops, and is put back after 5 s unseen: every 1-2 m
    assert result["interventions"] >= 4 and result["lost_time_share"] > 0.9
    assert result["metres_before_first_intervention"] < 3.0


def test_run_is_deterministic():
    course = make_course(2, 6.0)
    a, _ = run_course(course, make_detector("oracle"), camera=CAMERA, params=FIXED, seed=2)
    b, _ = run_course(course, make_detector("oracle"), camera=CAMERA, params=FIXED, seed=2)
    a.pop("_samples"), b.pop("_samples")
    assert a == b


def test_metrics_hand_case():
    log = CourseLog(length_m=20.0, junction_s_m=[5.0, 12.0])
    for k in range(20):
        log.frame(cross_track_m=(-1) ** k * k / 100, heading_error_deg=2.0, lost=k in (3, 4, 9), latency_ms=10.0)
    log.intervention(14.0)  # inside the second junction's window (11-16 m)
    log.distance_m = 20.0
    r = log.result()
    assert r["interventions"] == 1 and r["interventions_per_100m"] == pytest.approx(5.0)
    assert r["metres_before_first_intervention"] == 14.0
    assert r["cross_track_mean_m"] == pytest.approx(0.095)  # mean of 0..19 cm
    assert r["recoveries"] == 2 and r["lost_time_share"] == pytest.approx(3 / 20)
    assert (r["junctions"], r["junctions_right_line"]) == (2, 1)


@pytest.mark.parametrize("look", ["florida", "basalt", "murky"])
def test_every_look_shows_the_line(look):
    course = make_course(0, 10.0)
    renderer = CourseRenderer(course, CAMERA, look_from_style(look, np.random.default_rng(0)), 0)
    xy, direction = course.line_point(2.0)
    image, mask = renderer.render(xy, direction, 0)
    assert image.shape == (180, 320, 3) and image.dtype == np.uint8
    line = mask > 0
    assert 0.002 < line.mean() < 0.05  # a thin line, not nothing, not a flood
    assert image[line].mean() > image[~line].mean()  # brighter than the rock around it


def test_unknown_look_name():
    from clvit.sim import run_suite

    with pytest.raises(ClvitError, match="look 'lava'"):
        run_suite(["oracle"], 1, 5.0, looks=["lava"])


def test_classic_detector_is_the_demo_threshold():
    from clvit.experiments.demo import classic_caveline_mask

    image = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    assert np.array_equal(make_detector("classic").run(image, None), classic_caveline_mask(image))


def test_unknown_detector_name():
    with pytest.raises(ClvitError, match="detector 'yolo'"):
        make_detector("yolo")


@pytest.mark.parametrize("runtime", ["torch", "openvino"])
def test_a_model_detector_runs_at_the_input_size_asked_for(tiny_checkpoint, tmp_path, runtime):
    """`clvit sim --input-size` and an OpenVINO IR as a detector: the same map as the model saved
    as if trained at that size (each runtime runs a file at its own size)."""
    from clvit.checkpoint import ModelMeta, load_model, save_checkpoint
    from clvit.inference import Predictor

    if runtime == "openvino":
        pytest.importorskip("openvino")
    model, meta = load_model(tiny_checkpoint)
    resaved = tmp_path / "small.safetensors"
    save_checkpoint(resaved, model, ModelMeta(model=meta.model, width=96, height=64, model_kwargs=meta.model_kwargs))
    image = np.random.default_rng(1).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    expected = Predictor.from_weights(resaved, precision="fp32").probability(image)
    if runtime == "openvino":
        from clvit.openvino_ir import export_openvino

        ir = export_openvino(model, tmp_path / "small.xml", size=(96, 64), meta=meta)
        detector = make_detector(str(ir), precision="fp32")
    else:
        detector = make_detector(str(tiny_checkpoint), input_size=(96, 64))
    np.testing.assert_allclose(detector.run(image, None), expected, atol=1e-4)


def test_cli_passes_the_input_size_to_the_model(tiny_checkpoint, capsys):
    """The flag reaches the detector: a size the model cannot take is refused before any course runs."""
    from clvit.cli import main

    args = ["sim", "--courses", "1", "--length-m", "5", "--detector", str(tiny_checkpoint), "--input-size", "63x64"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err == "error: input size 63x64: each side must be 64 to 1920 px\n"
