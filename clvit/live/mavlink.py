"""The controller's command to an autopilot over MAVLink (pymavlink): ArduSub in GUIDED mode or
PX4 in OFFBOARD mode.

What is sent, and only this (clvit never arms a vehicle nor changes its mode):

- HEARTBEAT once a second, as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID), so the autopilot and a ground station see the companion computer.
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED with only the velocity and the yaw rate
  enabled in type_mask, at most `rate_hz` times a second (and again on every tick while the
  command holds, so PX4's offboard stream never starves). Velocities in m/s and the yaw rate in
  rad/s are what the controller computes, so the vehicle does what `clvit sim` measured, unlike
  MANUAL_CONTROL's unitless stick positions scaled by the pilot's gains and the flight mode.
  Body NED is x forward, y right, z down: vx = surge, vy = -sway (REP 103's y is left), vz = 0
  (hold depth), yaw_rate = -yaw rate (REP 103's yaw is counter-clockwise seen from above).

Neutral (the fail-safe) is all four zero. A peer that goes away (a UDP port that refuses, a TCP
link that drops) makes sends fail; they are counted and retried, never fatal.

    >>> type_mask()  # 1 + 2 + 4 (position) + 64 + 128 + 256 (acceleration) + 1024 (yaw)
    1479
"""

from __future__ import annotations

import time

from ..errors import ClvitError


def type_mask() -> int:
    """SET_POSITION_TARGET type_mask: ignore position, acceleration and yaw; use velocity, yaw rate."""
    from pymavlink.dialects.v20 import common as m

    return (
        m.POSITION_TARGET_TYPEMASK_X_IGNORE
        | m.POSITION_TARGET_TYPEMASK_Y_IGNORE
        | m.POSITION_TARGET_TYPEMASK_Z_IGNORE
        | m.POSITION_TARGET_TYPEMASK_AX_IGNORE
        | m.POSITION_TARGET_TYPEMASK_AY_IGNORE
        | m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    )


class MavlinkOutput:
    name = "mavlink"

    def __init__(
        self,
        url: str,
        rate_hz: float = 10.0,
        target_system: int = 1,
        target_component: int = 1,
        source_system: int = 1,
        source_component: int = 191,
    ):
        import os

        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        if rate_hz <= 0:
            raise ClvitError(f"--mavlink-rate {rate_hz:g}: must be positive")
        try:
            self.link = mavutil.mavlink_connection(
                url, source_system=source_system, source_component=source_component, retries=0
            )
        except Exception as e:  # socket, serial and parse errors of the URL alike
            raise ClvitError(
                f"--mavlink {url}: cannot open ({type(e).__name__}: {e}); use udpout:HOST:PORT, "
                "udpin:HOST:PORT, tcp:HOST:PORT or a serial device[,BAUD]"
            ) from None
        self.url, self.period_s = url, 1.0 / rate_hz
        self.target = (target_system, target_component)
        self.mavlink = mavutil.mavlink
        self.mask = type_mask()
        self.boot_s = time.monotonic()
        self.last_setpoint_s = self.last_heartbeat_s = -1e9
        self.failed_sends = 0
        self.sent = 0

    def command(self, command, failsafe: str | None, now_s: float, force: bool = False) -> None:
        if now_s - self.last_heartbeat_s >= 1.0:
            self._try(
                lambda: self.link.mav.heartbeat_send(
                    self.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    self.mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    self.mavlink.MAV_STATE_ACTIVE,
                )
            )
            self.last_heartbeat_s = now_s
        if not force and now_s - self.last_setpoint_s < self.period_s - 1e-6:  # 1e-6: float sums of ticks
            return
        time_boot_ms = int((now_s - self.boot_s) * 1000) & 0xFFFFFFFF
        self._try(
            lambda: self.link.mav.set_position_target_local_ned_send(
                time_boot_ms,
                *self.target,
                self.mavlink.MAV_FRAME_BODY_NED,
                self.mask,
                0.0,
                0.0,
                0.0,
                float(command.surge_m_s),
                -float(command.sway_m_s),
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                -float(command.yaw_rate_rad_s),
            )
        )
        self.last_setpoint_s = now_s
        self.sent += 1

    def _try(self, send) -> None:
        try:
            send()
        except OSError:  # the peer went away; the next send tries again
            self.failed_sends += 1

    def close(self) -> None:
        self.link.close()
