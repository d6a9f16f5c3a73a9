"""The controller law and the metric navigation signal."""

from __future__ import annotations

import math

import pytest

from clvit.camera import CameraModel
from clvit.control import (
    Command,
    ControlGains,
    ControllerState,
    control_step,
    load_gains,
)
from clvit.errors import ClvitError
from clvit.lines import Line
from clvit.navigation import NavigationFilter, NavigationParams, NavigationState


def seen(heading_rad: float, cross_track_m: float) -> NavigationState:
    return NavigationState(0.0, 0.0, False, heading_error_rad=heading_rad, cross_track_m=cross_track_m, metric=True)


LOST = NavigationState(None, None, True, metric=True)
CRUISING = ControllerState(Command(0.5, 0.0, 0.0, "follow"))


def test_hand_worked_stanley_step():
    gains = ControlGains(heading_gain_per_s=1.0, cross_track_gain=1.0, integral_gain_per_s=0.15)
    command, state = control_step(seen(0.0, 0.2), CRUISING, dt_s=1.0, gains=gains)
    steer = math.atan(0.2 / 0.7) + 0.15 * 0.2 * 1.0  # 0.308 rad, to the left
    assert command.yaw_rate_rad_s == pytest.approx(steer)
    assert command.surge_m_s == pytest.approx(0.5 * math.cos(steer))
    assert command.mode == "follow" and state.integral_rad == pytest.approx(0.03)


@pytest.mark.parametrize("heading,cross,sign", [(0.0, 0.3, 1), (0.0, -0.3, -1), (0.2, 0.0, 1), (-0.2, 0.0, -1)])
def test_turns_towards_the_line(heading, cross, sign):
    command, _ = control_step(seen(heading, cross), CRUISING, dt_s=1.0)
    assert math.copysign(1, command.yaw_rate_rad_s) == sign


def test_limits_on_command_and_its_rate():
    gains = ControlGains()
    command, _ = control_step(seen(1.2, 2.0), CRUISING, dt_s=10.0)
    assert command.yaw_rate_rad_s == pytest.approx(gains.max_yaw_rate_rad_s)
    command, _ = control_step(seen(1.2, 2.0), CRUISING, dt_s=0.1)
    assert command.yaw_rate_rad_s == pytest.approx(gains.max_yaw_accel_rad_s2 * 0.1)
    command, _ = control_step(seen(0.0, 0.0), ControllerState(), dt_s=0.1)
    assert command.surge_m_s == pytest.approx(gains.max_surge_accel_m_s2 * 0.1)  # from rest


def test_lost_line_holds_heading_then_stops_then_recovers():
    gains = ControlGains(hold_heading_s=2.0)
    state = ControllerState(Command(0.5, 0.0, 0.4, "follow"))
    modes, surges, yaw = [], [], []
    for _ in range(60):  # 6 s lost at 10 Hz
        command, state = control_step(LOST, state, 0.1, gains)
        modes.append(command.mode)
        surges.append(command.surge_m_s)
        yaw.append(command.yaw_rate_rad_s)
    assert modes[:20] == ["hold"] * 20 and set(modes[20:]) == {"stopped"}
    assert surges[19] == pytest.approx(0.5) and surges[-1] == 0.0
    assert yaw[0] == pytest.approx(0.3) and yaw[19] == 0.0  # ramps to 0 at 1 rad/s^2
    command, state = control_step(seen(0.0, 0.1), state, 0.1, gains)
    assert command.mode == "follow" and state.lost_s == 0.0


def test_closed_loop_converges_onto_the_line():
    """Kinematic vehicle 1 m right of a line along x (so the line is 1 m to its left): in the
    vehicle frame the line's heading is -psi and its cross-track -y."""
    y, psi, state, dt = -1.0, 0.0, CRUISING, 0.1
    for _ in range(600):
        command, state = control_step(seen(-psi, -y), state, dt)
        psi += command.yaw_rate_rad_s * dt
        y += command.surge_m_s * math.sin(psi) * dt
    assert abs(y) < 0.02 and abs(psi) < 0.02


def test_integral_removes_the_offset_a_current_leaves():
    """A current of 0.1 m/s pushing the vehicle right: without the integral it settles off the
    line (where the cross-track term balances the crab angle), with it on the line."""

    def settle(gains):
        y, psi, state, dt = 0.0, 0.0, CRUISING, 0.1
        for _ in range(1500):
            command, state = control_step(seen(-psi, -y), state, dt, gains)
            psi += command.yaw_rate_rad_s * dt
            y += (command.surge_m_s * math.sin(psi) - 0.1) * dt
        return y

    assert abs(settle(ControlGains(integral_gain_per_s=0.0))) > 0.1
    assert abs(settle(ControlGains())) < 0.01


def test_gains_file(tmp_path):
    path = tmp_path / "gains.yaml"
    path.write_text("surge_m_s: 0.4\ncross_track_gain: 2\n")
    gains = load_gains(path)
    assert gains.surge_m_s == 0.4 and gains.cross_track_gain == 2.0 and gains.max_yaw_rate_rad_s == 0.5


@pytest.mark.parametrize(
    "text,problem",
    [
        (None, "no such control gains file"),
        ("surge: 1\n", "unknown gain 'surge'"),
        ("surge_m_s: fast\n", "expected a number"),
        ("max_yaw_rate_rad_s: 0\n", "must be positive"),
        ("[1, 2]\n", "expected a YAML mapping"),
    ],
)
def test_bad_gains_files(tmp_path, text, problem):
    path = tmp_path / "gains.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ClvitError, match=problem) as e:
        load_gains(path)
    assert str(path) in str(e.value)


def test_navigation_with_a_camera_carries_the_floor_line():
    camera = CameraModel(960, 540, 100.0, 100.0, 480.0, 270.0, height_m=1.0, pitch_rad=math.pi / 2)
    nav = NavigationFilter(NavigationParams(smoothing=1.0), camera=camera)
    state = nav.update(Line(580, 0, 580, 540, 90.0, 100.0, 500), 960, 540)  # 100 px right = 1 m right
    assert state.cross_track_m == pytest.approx(-1.0) and state.heading_error_rad == pytest.approx(0.0, abs=1e-9)
    assert state.to_dict()["cross_track_m"] == pytest.approx(-1.0)
    lost = [nav.update(None, 960, 540) for _ in range(6)][-1]
    assert lost.line_lost and lost.cross_track_m is None and "cross_track_m" in lost.to_dict()


def test_navigation_without_a_camera_is_the_pixel_signal():
    state = NavigationFilter().update(Line(580, 0, 580, 540, 90.0, 100.0, 500), 960, 540)
    assert state.to_dict() == {"heading_error_deg": 0.0, "lateral_offset_px": 100.0, "line_lost": False}


@pytest.mark.parametrize(
    "signal",
    [
        NavigationState(0.0, 0.0, False, heading_error_rad=None, cross_track_m=0.3, metric=True),  # no metric heading
        NavigationState(0.0, 0.0, False, heading_error_rad=0.3, cross_track_m=None, metric=True),  # no metric offset
        NavigationState(0.0, 0.0, True, heading_error_rad=0.3, cross_track_m=0.3, metric=True),  # filter says lost
    ],
)
def test_a_signal_missing_either_metric_value_or_flagged_lost_is_a_lost_line(signal):
    command, state = control_step(signal, CRUISING, dt_s=0.1)
    assert command.mode == "hold" and state.lost_s == pytest.approx(0.1)
    assert command.yaw_rate_rad_s == 0.0 and command.surge_m_s == pytest.approx(0.5)


def test_hold_lasts_exactly_hold_heading_s_then_stops():
    gains = ControlGains(hold_heading_s=1.0)
    # lost for 1e-9 s, then one 1 s step: exactly the hold time plus its rounding allowance
    command, _ = control_step(LOST, ControllerState(CRUISING.command, lost_s=1e-9), 1.0, gains)
    assert command.mode == "hold"
    command, _ = control_step(LOST, ControllerState(CRUISING.command, lost_s=2e-9), 1.0, gains)
    assert command.mode == "stopped"


def test_sway_is_proportional_to_the_cross_track_clipped_and_zero_when_lost():
    gains = ControlGains(sway_gain_per_s=0.5)  # max_sway_m_s 0.2
    for cross_m, sway_m_s in [(0.2, 0.1), (-0.3, -0.15), (1.0, 0.2), (-1.0, -0.2)]:
        command, state = control_step(seen(0.0, cross_m), CRUISING, dt_s=0.1, gains=gains)
        assert command.sway_m_s == pytest.approx(sway_m_s) and state.command.sway_m_s == command.sway_m_s
    command, _ = control_step(LOST, state, dt_s=0.1, gains=gains)
    assert command.sway_m_s == 0.0


def test_command_to_dict_rounds_to_millimetres_and_tenths_of_a_milliradian():
    command = Command(surge_m_s=0.12345, sway_m_s=-0.06789, yaw_rate_rad_s=0.123456, mode="hold")
    assert command.to_dict() == {"surge_m_s": 0.123, "sway_m_s": -0.068, "yaw_rate_rad_s": 0.1235, "mode": "hold"}


def test_gains_file_accepts_zero_gains_and_positive_limits(tmp_path):
    path = tmp_path / "gains.yaml"
    path.write_text("sway_gain_per_s: 0\nintegral_gain_per_s: 0.0\nmax_yaw_rate_rad_s: 0.3\n")
    gains = load_gains(path)
    assert (gains.sway_gain_per_s, gains.integral_gain_per_s, gains.max_yaw_rate_rad_s) == (0.0, 0.0, 0.3)


def test_gains_file_messages_say_what_is_wrong(tmp_path):
    import yaml

    path = tmp_path / "gains.yaml"
    path.write_text("surge_m_s: -0.1\n")
    with pytest.raises(ClvitError, match=r"surge_m_s -0\.1: must be 0 or more$"):
        load_gains(path)
    path.write_text("max_sway_m_s: -1\n")
    with pytest.raises(ClvitError, match=r"max_sway_m_s -1: must be positive$"):
        load_gains(path)
    path.write_text("speed: 1\n")
    with pytest.raises(ClvitError, match=r"\(known: surge_m_s, heading_gain_per_s, cross_track_gain, "):
        load_gains(path)
    bad_yaml = "surge_m_s: [1, 2\n"
    with pytest.raises(yaml.YAMLError) as reference:
        yaml.safe_load(bad_yaml)
    path.write_text(bad_yaml)
    with pytest.raises(ClvitError) as e:
        load_gains(path)
    assert str(e.value) == f"{path}: not valid YAML ({str(reference.value).splitlines()[0]})"
    path.write_bytes(b"surge_m_s: \xff\xfe\n")  # not UTF-8
    with pytest.raises(ClvitError, match=r"gains\.yaml: cannot read control gains file \(.*codec"):
        load_gains(path)
    with pytest.raises(ClvitError, match=r": cannot read control gains file \("):
        load_gains(tmp_path)  # a folder
