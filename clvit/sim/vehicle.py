"""A small hovering vehicle in plan: surge, sway and yaw rate follow the commands with first-order
lags, within limits, and a water current carries it.

    d(surge)/dt    = (clip(surge command)    - surge)    / surge_time_constant_s
    d(sway)/dt     = (clip(sway command)     - sway)     / sway_time_constant_s
    d(yaw rate)/dt = (clip(yaw-rate command) - yaw rate) / yaw_time_constant_s
    d(x, y)/dt     = R(yaw) (surge, sway) + current;   d(yaw)/dt = yaw rate

Depth is held by the vehicle's own altitude controller: the camera stays `altitude_m` above
the floor under it, which the camera model takes as its mounting height. The camera sits
`bow_m` ahead of the vehicle's centre, looking forward, pitched down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class VehicleParams:
    max_surge_m_s: float = 0.8
    max_sway_m_s: float = 0.3
    max_yaw_rate_rad_s: float = 0.6
    surge_time_constant_s: float = 1.0
    sway_time_constant_s: float = 1.0
    yaw_time_constant_s: float = 0.4
    bow_m: float = 0.4  # camera ahead of the centre


@dataclass(frozen=True)
class VehicleState:
    x_m: float
    y_m: float
    yaw_rad: float
    surge_m_s: float = 0.0
    sway_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0

    def camera_xy(self, params: VehicleParams) -> np.ndarray:
        return np.array(
            [self.x_m + params.bow_m * math.cos(self.yaw_rad), self.y_m + params.bow_m * math.sin(self.yaw_rad)]
        )


def _lag(value: float, target: float, limit: float, dt_s: float, time_constant_s: float) -> float:
    target = max(-limit, min(limit, target))
    return value + (target - value) * min(1.0, dt_s / time_constant_s)


def step_vehicle(
    state: VehicleState, command, current_m_s: np.ndarray, dt_s: float, params: VehicleParams = VehicleParams()
) -> VehicleState:
    """The state dt_s later under `command` (a clvit.control.Command) and a world current."""
    p = params
    surge = _lag(state.surge_m_s, command.surge_m_s, p.max_surge_m_s, dt_s, p.surge_time_constant_s)
    sway = _lag(state.sway_m_s, command.sway_m_s, p.max_sway_m_s, dt_s, p.sway_time_constant_s)
    yaw_rate = _lag(state.yaw_rate_rad_s, command.yaw_rate_rad_s, p.max_yaw_rate_rad_s, dt_s, p.yaw_time_constant_s)
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    vx = c * surge - s * sway + float(current_m_s[0])
    vy = s * surge + c * sway + float(current_m_s[1])
    yaw = (state.yaw_rad + yaw_rate * dt_s + math.pi) % (2 * math.pi) - math.pi
    return replace(
        state,
        x_m=state.x_m + vx * dt_s,
        y_m=state.y_m + vy * dt_s,
        yaw_rad=yaw,
        surge_m_s=surge,
        sway_m_s=sway,
        yaw_rate_rad_s=yaw_rate,
    )
