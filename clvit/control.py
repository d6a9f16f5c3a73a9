"""The line-following controller: the navigation signal in metres and radians -> velocity commands.

One pure step, `control_step(signal, state, dt_s, gains) -> (command, state)`, no I/O, so the
simulator and the vehicle run exactly the same law:

1. Steering angle (Stanley's law, for a vehicle steered by its yaw rate): the heading error
   plus the angle that brings the vehicle back onto the line,

       steer = heading_error_rad + atan(cross_track_gain * cross_track_m / (speed + softening_m_s))
               + integral_gain_per_s * integral of cross_track_m dt

   The integral (clipped to +-max_integral_rad) takes out the steady offset a side current
   leaves: the vehicle must crab into it, and the plain law holds that heading error only with
   a cross-track error. All terms are REP 103 (positive: the line turns / lies to the left), so a positive steer is
   a turn to the left. The cross-track term saturates at +-90 deg: far off the line the vehicle
   heads straight for it, close to it the correction is proportional.
2. Commands: yaw rate = heading_gain_per_s * steer; sway = sway_gain_per_s * cross_track_m (0
   for a vehicle that cannot sway); surge = surge_m_s * cos(steer), at least a quarter of it,
   so the vehicle slows into a sharp turn instead of overshooting it.
3. Limits: each command is clipped to its maximum, then its change per step to its maximum
   rate of change (yaw acceleration, surge acceleration), so a jumpy signal gives a smooth
   command.
4. Line lost: for `hold_heading_s` seconds the vehicle keeps its heading (yaw rate and sway
   ramp to 0, surge goes on) and can drive through a gap; after that it stops (all commands
   ramp to 0) and the command's `mode` says "stopped" until the line is seen again.

Hand-worked example (default gains): cross-track 0.2 m to the left, heading error 0, speed
0.5 m/s, no integral yet, dt 1 s: steer = atan(0.6 * 0.2 / 0.7) + 0.05 * 0.2 * 1 = 0.180 rad,
yaw rate 0.8 * 0.180 = 0.144 rad/s (a left turn), within the 0.5 rad/s limit; the yaw rate
changes by at most 1.0 rad/s^2 * dt per step.

Gains file (`--control gains.yaml`): a flat YAML mapping of `ControlGains` field names to
numbers; fields left out keep their defaults.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from .errors import ClvitError

MODES = ("follow", "hold", "stopped")


@dataclass(frozen=True)
class ControlGains:
    surge_m_s: float = 0.5  # cruise speed along the line
    heading_gain_per_s: float = 0.8  # yaw rate per radian of steering angle
    cross_track_gain: float = 0.6  # Stanley's k (per second, with the speed in m/s)
    softening_m_s: float = 0.2  # keeps the cross-track term finite at low speed
    integral_gain_per_s: float = 0.05  # steering angle per metre-second of cross-track
    max_integral_rad: float = 0.35  # anti-windup: the integral term's limit (about 20 deg of crab)
    sway_gain_per_s: float = 0.0  # sway speed per metre of cross-track; 0: steer by yaw only
    max_yaw_rate_rad_s: float = 0.5
    max_yaw_accel_rad_s2: float = 1.0
    max_sway_m_s: float = 0.2
    max_surge_accel_m_s2: float = 0.3
    hold_heading_s: float = 3.0  # after the line is lost, keep the heading this long, then stop


@dataclass(frozen=True)
class Command:
    """Velocity command in the vehicle frame (REP 103: x forward, y left, yaw counter-clockwise)."""

    surge_m_s: float = 0.0
    sway_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    mode: str = "stopped"  # one of MODES

    def to_dict(self) -> dict:
        return {
            "surge_m_s": round(self.surge_m_s, 3),
            "sway_m_s": round(self.sway_m_s, 3),
            "yaw_rate_rad_s": round(self.yaw_rate_rad_s, 4),
            "mode": self.mode,
        }


@dataclass(frozen=True)
class ControllerState:
    command: Command = Command()  # the last command (its rates are limited from it)
    lost_s: float = 0.0  # how long the line has been lost
    integral_rad: float = 0.0  # the integral term of the steering angle


def control_step(
    signal, state: ControllerState, dt_s: float, gains: ControlGains = ControlGains()
) -> tuple[Command, ControllerState]:
    """One controller step. `signal` is a clvit.navigation.NavigationState from a filter with a
    camera model (or anything with `heading_error_rad`, `cross_track_m`, `line_lost`); a
    signal without a metric line counts as lost."""
    g, last = gains, state.command
    seen = not signal.line_lost and signal.heading_error_rad is not None and signal.cross_track_m is not None
    if seen:
        lost_s = 0.0
        speed = max(last.surge_m_s, 0.0)
        integral = _clip(state.integral_rad + g.integral_gain_per_s * signal.cross_track_m * dt_s, g.max_integral_rad)
        steer = (
            signal.heading_error_rad
            + math.atan(g.cross_track_gain * signal.cross_track_m / (speed + g.softening_m_s))
            + integral
        )
        yaw_rate = g.heading_gain_per_s * steer
        sway = g.sway_gain_per_s * signal.cross_track_m
        surge = g.surge_m_s * max(0.25, math.cos(steer))
        mode = "follow"
    else:
        lost_s, integral = state.lost_s + dt_s, state.integral_rad  # held: the current is still there
        mode = "hold" if lost_s <= g.hold_heading_s + 1e-9 else "stopped"  # 1e-9: summed dt rounding
        yaw_rate, sway = 0.0, 0.0
        surge = g.surge_m_s if mode == "hold" else 0.0
    yaw_rate = _limited(_clip(yaw_rate, g.max_yaw_rate_rad_s), last.yaw_rate_rad_s, g.max_yaw_accel_rad_s2 * dt_s)
    surge = _limited(surge, last.surge_m_s, g.max_surge_accel_m_s2 * dt_s)
    sway = _clip(sway, g.max_sway_m_s)
    command = Command(surge, sway, yaw_rate, mode)
    return command, ControllerState(command, lost_s, integral)


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def _limited(target: float, last: float, max_step: float) -> float:
    return last + _clip(target - last, max_step)


def load_gains(path: str | Path) -> ControlGains:
    """ControlGains from a flat YAML file; unknown names and non-numbers are errors naming the file."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such control gains file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ClvitError(f"{path}: cannot read control gains file ({e})") from None
    except yaml.YAMLError as e:
        raise ClvitError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if doc is None:
        return ControlGains()
    if not isinstance(doc, dict):
        raise ClvitError(f"{path}: expected a YAML mapping of gain names to numbers")
    known = [f.name for f in dataclasses.fields(ControlGains)]
    for name, value in doc.items():
        if name not in known:
            raise ClvitError(f"{path}: unknown gain {name!r} (known: {', '.join(known)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ClvitError(f"{path}: {name} {value!r}: expected a number")
        if value < 0 or (value == 0 and name.startswith("max_")):
            need = "positive" if name.startswith("max_") else "0 or more"
            raise ClvitError(f"{path}: {name} {value!r}: must be {need}")
    return ControlGains(**{name: float(value) for name, value in doc.items()})
