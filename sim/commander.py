"""PX4 Commander + Navigator behaviour an offboard computer relies on: modes, arming, failsafe, landing.

Pure state machine: it is told the time and the vehicle state, and answers with MAV_RESULT codes and
a control request for the flight controller. Positions are the autopilot's local NED frame, metres.

Modes are PX4 (main, sub) pairs; custom_mode on the wire = main << 16 | sub << 24.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from sim.setpoints import AttitudeSetpoint, LocalSetpoint

NAN = float("nan")
_NAN3 = (NAN, NAN, NAN)

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6
HOLD = (MAIN_AUTO, SUB_LOITER)
TAKEOFF = (MAIN_AUTO, SUB_TAKEOFF)
LAND = (MAIN_AUTO, SUB_LAND)
RTL = (MAIN_AUTO, SUB_RTL)
OFFBOARD = (MAIN_OFFBOARD, 0)
MODE_NAMES = {HOLD: "Hold", TAKEOFF: "Takeoff", LAND: "Land", RTL: "Return", OFFBOARD: "Offboard"}

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
FORCE_MAGIC = 21196

LANDED_AFTER_CONTACT_S = 0.5  # land detector: continuous contact before "landed"
IN_AIR_AFTER_LIFTOFF_S = 0.1
TAKEOFF_ACCEPT_M = 0.1  # altitude error at which takeoff hands over to Hold
RTL_ACCEPT_M = 0.3


def custom_mode(mode: tuple[int, int]) -> int:
    return (mode[0] << 16) | (mode[1] << 24)


@dataclass(frozen=True)
class Params:
    """The PX4 parameters the commander reads (mutable copies live in the PARAM table)."""

    of_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    of_loss_land: bool = False  # COM_OBL_RC_ACT 4 (Land) instead of 5 (Hold)
    takeoff_alt_m: float = 1.0  # MIS_TAKEOFF_ALT
    disarm_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    takeoff_speed_m_s: float = 1.5  # MPC_TKO_SPEED
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED


class Request(NamedTuple):
    """What the flight controller should do this tick.

    kind: "off" (disarmed), "idle" (armed on the ground, motors at zero thrust), "attitude" (q, thrust
    or body rates), "local" (position/velocity/acceleration cascade). Built every outer tick: a named
    tuple, immutable like the frozen dataclass it was and half the construction cost."""

    kind: str
    att: AttitudeSetpoint | None = None
    pos: tuple[float, float, float] = _NAN3
    vel: tuple[float, float, float] = _NAN3
    acc: tuple[float, float, float] = _NAN3
    yaw: float = NAN
    yaw_rate: float = NAN
    vel_limits: tuple[float, float, float] | None = None


_OFF = Request("off")
_IDLE = Request("idle")


class Commander:
    def __init__(self, params: Params, now_s: float, ground_down_m: float):
        self.p = params
        self.mode = HOLD
        self.armed = False
        self.landed = True
        self.failsafe = False
        self.took_off = False
        self.t_armed = now_s
        self.t_contact = now_s  # since when the plant has been in contact with the ground
        self.t_airborne = None
        self.t_landed = now_s
        self.ground_down_m = ground_down_m
        self.home = (0.0, 0.0, ground_down_m)
        self.hold_pos = (NAN, NAN, NAN)
        self.hold_yaw = 0.0
        self.takeoff_target = (NAN, NAN, NAN)
        self.takeoff_alt = params.takeoff_alt_m
        self.last_setpoint = None  # AttitudeSetpoint | LocalSetpoint
        self._att_request = _IDLE  # the Request of the last attitude setpoint (`request`)
        self.t_setpoint = -math.inf
        self.messages: list[tuple[int, str]] = []  # (MAV_SEVERITY, text) for STATUSTEXT

    # ------------------------------------------------------------------------------ inputs
    def setpoint(self, sp, now_s: float) -> None:
        if isinstance(sp, AttitudeSetpoint) and sp.thrust is None:
            prev = self.last_setpoint
            thrust = prev.thrust if isinstance(prev, AttitudeSetpoint) else None
            if thrust is None:
                return  # nothing to keep: PX4 has no thrust to fly with either
            sp = AttitudeSetpoint(sp.q, thrust, sp.body_rates)
        self.last_setpoint = sp
        self.t_setpoint = now_s

    def offboard_available(self, now_s: float) -> bool:
        return now_s - self.t_setpoint < self.p.of_loss_timeout_s

    def arm(self, arm: bool, force: bool, now_s: float, pos, yaw) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            if not self.landed and not force:
                return DENIED
            if self.mode == OFFBOARD and not self.offboard_available(now_s):
                return TEMPORARILY_REJECTED
            self.armed = True
            self.took_off = False
            self.t_armed = now_s
            self.home = tuple(pos)
            self.failsafe = False
            if self.mode == TAKEOFF:
                self._start_takeoff(pos, yaw)
            self._say(6, "Armed by external command")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            return DENIED
        self._disarm("Disarmed by external command")
        return ACCEPTED

    def set_mode(self, main: int, sub: int, now_s: float, pos, yaw) -> int:
        if main == 0:
            return ACCEPTED  # PX4 casts param2 to uint8: a packed custom_mode lands here, changes nothing
        if main == MAIN_OFFBOARD:
            if not self.offboard_available(now_s):
                return TEMPORARILY_REJECTED
            self._enter(OFFBOARD, pos, yaw)
            return ACCEPTED
        if main == MAIN_AUTO and sub in (SUB_LOITER, SUB_LAND, SUB_TAKEOFF, SUB_RTL):
            if sub == SUB_TAKEOFF:
                return self.takeoff(self.p.takeoff_alt_m, pos, yaw)
            self._enter((MAIN_AUTO, sub), pos, yaw)
            return ACCEPTED
        # Manual modes need an RC or manual-control input this stand-in does not have.
        return DENIED

    def takeoff(self, alt_m: float, pos, yaw) -> int:
        self.failsafe = False
        self.mode = TAKEOFF
        self.takeoff_alt = alt_m
        self.takeoff_target = (NAN, NAN, NAN)
        if self.armed:
            self._start_takeoff(pos, yaw)
        return ACCEPTED

    def land(self, pos, yaw) -> int:
        self._enter(LAND, pos, yaw)
        return ACCEPTED

    # ------------------------------------------------------------------------------ time
    def tick(self, now_s: float, pos, yaw, on_ground: bool) -> None:
        """Land detector, takeoff completion, failsafe and auto-disarm; call at the outer-loop rate."""
        if on_ground:
            self.t_airborne = None
            if not self.landed and now_s - self.t_contact >= LANDED_AFTER_CONTACT_S:
                self.landed = True
                self.t_landed = now_s
        else:
            self.t_contact = now_s
            if self.t_airborne is None:
                self.t_airborne = now_s
            if self.landed and now_s - self.t_airborne >= IN_AIR_AFTER_LIFTOFF_S:
                self.landed = False
                self.took_off = True
        if not self.armed:
            return
        if self.mode == TAKEOFF and abs(pos[2] - self.takeoff_target[2]) < TAKEOFF_ACCEPT_M:
            self.mode = HOLD
            self.hold_pos = self.takeoff_target
        if self.mode == RTL and not self.landed:
            dn, de = pos[0] - self.home[0], pos[1] - self.home[1]
            if math.hypot(dn, de) < RTL_ACCEPT_M:
                self._enter(LAND, pos, yaw)
        if self.mode == OFFBOARD and not self.offboard_available(now_s):
            self.failsafe = True
            target = LAND if self.p.of_loss_land else HOLD
            self._enter(target, pos, yaw, keep_failsafe=True)
            self._say(2, f"Failsafe: offboard lost, switching to {MODE_NAMES[target]}")
        if self.landed:
            if self.took_off and now_s - self.t_landed >= self.p.disarm_land_s:
                self._disarm("Disarmed by auto disarm on land")
            elif not self.took_off and now_s - self.t_armed >= self.p.disarm_preflight_s:
                self._disarm("Disarmed by auto preflight disarming")

    def request(self, pos, yaw, dt_s: float = 0.0) -> Request:
        """Control request for the next outer-loop period of dt_s seconds."""
        if not self.armed:
            return _OFF
        mode = self.mode
        if mode == OFFBOARD:
            sp = self.last_setpoint
            if isinstance(sp, AttitudeSetpoint):
                # A pure function of the (immutable) setpoint: built once per setpoint, not per outer tick.
                req = self._att_request
                if req.att is not sp:
                    req = self._att_request = Request("attitude", att=sp)
                return req
            if isinstance(sp, LocalSetpoint):
                if sp.yaw == sp.yaw:
                    yaw_sp = sp.yaw
                else:
                    # No yaw: hold the heading at entry, or move it at the requested yaw rate (as PX4).
                    if sp.yaw_rate == sp.yaw_rate:
                        y = self.hold_yaw + sp.yaw_rate * dt_s
                        self.hold_yaw = math.atan2(math.sin(y), math.cos(y))
                    yaw_sp = self.hold_yaw
                return Request("local", pos=sp.pos, vel=sp.vel, acc=sp.acc, yaw=yaw_sp, yaw_rate=sp.yaw_rate)
            return _IDLE
        if mode == TAKEOFF:
            if self.landed and self.takeoff_target[2] != self.takeoff_target[2]:
                return _IDLE
            up = self.p.takeoff_speed_m_s
            return Request("local", pos=self.takeoff_target, yaw=self.hold_yaw, vel_limits=(5.0, up, up))
        if self.landed:
            return _IDLE
        if mode == LAND:
            return Request("local", pos=(self.hold_pos[0], self.hold_pos[1], NAN),
                           vel=(NAN, NAN, self.p.land_speed_m_s), yaw=self.hold_yaw)
        if mode == RTL:
            return Request("local", pos=(self.home[0], self.home[1], min(self.hold_pos[2], pos[2])),
                           yaw=self.hold_yaw, vel_limits=(5.0, 3.0, 1.0))
        return Request("local", pos=self.hold_pos, yaw=self.hold_yaw)

    # ------------------------------------------------------------------------------ helpers
    def _enter(self, mode, pos, yaw, keep_failsafe=False):
        if not keep_failsafe:
            self.failsafe = False
        if mode != self.mode or mode in (HOLD, LAND):
            self.hold_pos = tuple(pos)
            self.hold_yaw = yaw
        if mode == RTL:
            alt_down = self.ground_down_m - self.p.takeoff_alt_m
            self.hold_pos = (pos[0], pos[1], min(pos[2], alt_down))
        self.mode = mode

    def _start_takeoff(self, pos, yaw):
        alt = self.takeoff_alt
        # MIS_TAKEOFF_ALT is relative to home, which is on the ground the vehicle started from.
        self.takeoff_target = (pos[0], pos[1], self.ground_down_m - alt)
        self.hold_yaw = yaw

    def _disarm(self, text):
        self.armed = False
        self.failsafe = False
        self._say(6, text)

    def _say(self, severity, text):
        self.messages.append((severity, text))
