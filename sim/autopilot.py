"""SimAutopilot: one simulated vehicle (physics + PX4-like flight control + modes + MAVLink), no sockets.

This is the in-process API the launcher's lockstep `--inproc` mode builds on, and what `formation-sim`
wraps with a UDP transport and a real-time loop:

    ap = SimAutopilot(config, transport, clock)   # transport: send(bytes), recv() -> list[bytes]
    ap.advance(t_s)                               # run up to run time t_s (clock seconds)
    ap.truth                                      # true world-frame (ENU) state, for logging

`advance` reads every datagram the transport has pending, then steps physics at the physics rate, the
attitude loop at the attitude rate and the commander + outer loop + telemetry at the position rate, until
the next step would pass t_s. Each outer tick first handles the datagrams that had arrived by one physics step
after it (stamped with the physics time at which they are handled): with a transport that stamps arrivals
and a clock that maps run time to wall time, a datagram read late acts where it would have acted had the
loop woken at every tick (`next_wake_s`); without, at the first outer tick of the advance that reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim import kernel
from sim.attitude_control import AttitudeController, AttitudeGains, q_to_euler
from sim.commander import MODE_NAMES, Commander, Params
from sim.config import SimConfig
from sim.frames import enu_to_ned, ned_to_enu, q_ned_frd_to_enu_flu, yaw_enu_to_ned
from sim.link import Link
from sim.params import OBL_ACT_LAND, ParamTable
from sim.physics import QuadPlant
from sim.position_control import (
    HoverThrustEstimator,
    PositionController,
    PositionGains,
    attitude_from_thrust,
    thrust_from_accel,
)
from sim.rate_control import RateController, RateGains
from sim.telemetry import Telemetry

# The longest the real-time loop goes without waking (`next_wake_s`) when no telemetry is due meanwhile: it bounds
# how late a reply (COMMAND_ACK, PARAM_VALUE, TIMESYNC) leaves. 20 ms: two outer ticks at PX4's 100 Hz.
MAX_WAKE_GAP_S = 0.02

_PN, _PE, _PD, _VN, _VE, _VD = kernel.PN, kernel.PE, kernel.PD, kernel.VN, kernel.VE, kernel.VD
_QW, _QX, _QY, _QZ, _ON_GROUND = kernel.QW, kernel.QX, kernel.QY, kernel.QZ, kernel.ON_GROUND
_ACC_N, _ACC_E, _ACC_D = kernel.ACC_N, kernel.ACC_E, kernel.ACC_D


@dataclass(frozen=True)
class Truth:
    """True state, world ENU / body FLU, SI. q is body FLU -> ENU, w first."""

    t_s: float
    position_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    q: tuple[float, float, float, float]
    body_rates_rad_s: tuple[float, float, float]  # FLU
    armed: bool
    mode: str
    landed: bool
    failsafe: bool
    thrust_n: float
    motor_rad_s: tuple[float, float, float, float]


class SimAutopilot:
    def __init__(self, config: SimConfig, transport, clock, *, gcs_transport=None, t0_s: float | None = None):
        self.cfg = config
        self.clock = clock
        s = config.settings
        self.dt = 1.0 / s.physics_rate_hz
        self.n_att = max(1, round(s.physics_rate_hz / s.attitude_rate_hz))
        self.n_pos = max(1, round(s.physics_rate_hz / s.position_rate_hz))
        self.dt_pos = self.n_pos * self.dt
        # Physics step 0 (run clock s): a process simulating several vehicles gives them one, so their outer
        # ticks share boundaries and one wake-up serves them all.
        self.t0_s = clock.now() if t0_s is None else t0_s
        # Run-clock seconds that physics time lags behind after stalls of this process that were not caught up
        # (sim.main.run_many, MAX_CATCH_UP_S): physics time is t_s, the run clock t_s + paused_s.
        self.paused_s = 0.0
        self.step_index = 0
        start_ned = enu_to_ned(config.start_enu_m)
        self.origin_ned = enu_to_ned(config.origin_enu_m)
        self.plant = QuadPlant(config.model, config.disturbance, *start_ned,
                               yaw_rad=yaw_enu_to_ned(math.radians(config.start_yaw_deg)))
        self.rate = RateController(RateGains(), self.dt)
        self.att = AttitudeController(AttitudeGains())
        self.pos_gains = PositionGains()
        self.pos = PositionController(self.pos_gains)
        self.params = ParamTable(config)
        self.hte = HoverThrustEstimator(s.mpc_thr_hover)
        self.commander = Commander(self._commander_params(), self.t0_s,
                                   start_ned[2] - self.origin_ned[2])
        self.links = [Link(transport, config.vehicle_id, 1, s.telemetry_rate_hz)]
        if gcs_transport is not None:
            self.links.append(Link(gcs_transport, config.vehicle_id, 1, s.telemetry_rate_hz))
        for link in self.links:
            link.batch = True  # one datagram per advance() and link (flushed there)
        # Input read late can still act as of its arrival: every link's transport stamps arrivals, and the clock
        # says when a run time was on the wall (the real-time process; not a lockstep's manual clock).
        self._wall_at = getattr(clock, "wall_at", None)
        self.reads_late = self._wall_at is not None and all(link.stamps_arrivals for link in self.links)
        self._gap_ticks = max(1, int(MAX_WAKE_GAP_S / self.dt_pos + 1e-9))
        self.telemetry = Telemetry(self)
        # Inner-loop targets (NED / FRD), written by the outer loop, read every step.
        self.q_sp = (self.plant.qw, self.plant.qx, self.plant.qy, self.plant.qz)
        self.thrust_sp = 0.0
        self.yaw_rate_ff = 0.0
        self.rates_direct = None  # body-rate setpoint that bypasses the attitude loop
        self.rsp = (0.0, 0.0, 0.0)
        self.motors_on = False
        self.thrust_limited = False
        self.rejected_setpoints = 0
        self.handler_errors = 0
        self.last_reject_reason = ""

    # ------------------------------------------------------------------------------ public API
    @property
    def t_s(self) -> float:
        """Physics time (run clock seconds)."""
        return self.t0_s + self.step_index * self.dt

    @property
    def run_clock_s(self) -> float:
        """The run clock's time that physics has reached: t_s plus the stalls paused (`paused_s`). Physics time
        and the run clock are one and the same until the real-time loop pauses a starved world."""
        return self.t_s + self.paused_s

    def advance(self, t_s: float, receive: bool = True) -> None:
        """Handle pending MAVLink input, then simulate up to run time t_s; what that sent leaves as one datagram
        per link (as PX4 sends one loop iteration's messages on a network link).

        receive=False skips reading the transports: for a caller that knows nothing is pending (the
        real-time loop after select() timed out; what arrives meanwhile wakes the next select at once)."""
        try:
            self._advance(t_s, receive)
        finally:
            for link in self.links:
                link.flush()

    def next_wake_s(self) -> float:
        """The run time at which the real-time loop should next advance this vehicle: one physics step after the
        next outer tick that sends telemetry, and no later than MAX_WAKE_GAP_S of outer ticks on; without
        `reads_late`, one physics step after the next outer tick. Waking one step after a tick runs that tick
        (a step index on a tick boundary is a tick still to run) with its telemetry on time.

        The ticks in between run in the catch-up of the next wake, with the same input at the same ticks as if
        the loop had woken for them (`_handle_input`): what changes is only when replies leave, up to the gap
        later. That halves the wake-ups of a vehicle streaming its telemetry at 50 Hz, each of which costs this
        VM ~40-55 us and a cold outer tick."""
        k, n = self.step_index, self.n_pos
        b = -(-k // n) * n  # the next outer tick still to run
        if self.reads_late and self._gap_ticks > 1:
            due = math.inf  # stays +inf with every stream off
            for link in self.links:
                t = link.next_stream_due_s
                if t < due:
                    due = t
            if due > self.t0_s + b * self.dt:
                latest = b + (self._gap_ticks - 1) * n
                if due == math.inf:
                    b = latest
                else:
                    first = math.ceil((due - self.t0_s) / self.dt)  # GRID_SLACK_S is in `due`: a tick on it counts
                    b = min(-(-first // n) * n, latest)
        return self.paused_s + self.t0_s + (b + 1) * self.dt

    def _handle_input(self, k: int) -> None:
        """Before the outer tick at step k: the datagrams that had arrived by one physics step after it, which the
        real-time loop, waking there for this tick, would have read (all of the inbox when arrivals are not
        known)."""
        until = None
        for link in self.links:
            if link.has_input:
                if until is None and self.reads_late:
                    until = self._wall_at(self.paused_s + self.t0_s + (k + 1) * self.dt)
                link.receive_into(self.telemetry.handle, self.telemetry.handlers.values, until)

    def _advance(self, t_s: float, receive: bool) -> None:
        if receive:
            for link in self.links:
                link.pull()
        last = math.floor((t_s - self.t0_s) / self.dt + 1e-9)
        k = self.step_index
        if k >= last:
            return  # woken early (a datagram right after a step): nothing to simulate
        plant = self.plant
        dt = self.dt
        n_att, n_pos = self.n_att, self.n_pos
        inner = kernel.inner
        xp, pp, xr, pr, pa = plant.x, plant.params, self.rate.x, self.rate.params, self.att.params
        while k < last:
            if k % n_pos == 0:
                self.step_index = k
                self._handle_input(k)
                self._outer()
            if not self.motors_on:
                if plant.resting():
                    # Nothing can move: jump to the next outer tick instead of stepping no-ops.
                    k = min(last, (k // n_pos + 1) * n_pos)
                    continue
                plant.step(0.0, 0.0, 0.0, 0.0, dt)
                k += 1
                continue
            # Motors on: every step up to the next outer tick in one kernel call (attitude loop every n_att
            # steps, rate loop and physics every step); the outer loop's targets are constant meanwhile.
            q = self.q_sp
            rsp = self.rsp
            k, r0, r1, r2 = inner(xp, pp, xr, pr, pa, q[0], q[1], q[2], q[3], self.thrust_sp, self.yaw_rate_ff,
                                  self.rates_direct is not None, self.commander.landed, rsp[0], rsp[1], rsp[2], k,
                                  min(last, (k // n_pos + 1) * n_pos), n_att, dt)
            self.rsp = (r0, r1, r2)
        self.step_index = k

    @property
    def truth(self) -> Truth:
        p = self.plant
        return Truth(
            t_s=self.t_s,
            position_m=ned_to_enu((p.pn, p.pe, p.pd)),
            velocity_m_s=ned_to_enu((p.vn, p.ve, p.vd)),
            q=q_ned_frd_to_enu_flu((p.qw, p.qx, p.qy, p.qz)),
            body_rates_rad_s=(p.wx, -p.wy, -p.wz),
            armed=self.commander.armed,
            mode=self.mode_name,
            landed=self.commander.landed,
            failsafe=self.commander.failsafe,
            thrust_n=p.thrust_n,
            motor_rad_s=(p.w1, p.w2, p.w3, p.w4),
        )

    @property
    def mode_name(self) -> str:
        """PX4 / MAVSDK name of the current mode: Hold, Takeoff, Land, Return, Offboard."""
        return MODE_NAMES.get(self.commander.mode, str(self.commander.mode))

    # ------------------------------------------------------------------------------ local frame
    def local_position(self):
        p, o = self.plant, self.origin_ned
        return (p.pn - o[0], p.pe - o[1], p.pd - o[2])

    def local_velocity(self):
        p = self.plant
        return (p.vn, p.ve, p.vd)

    def yaw(self) -> float:
        p = self.plant
        return math.atan2(2.0 * (p.qw * p.qz + p.qx * p.qy), 1.0 - 2.0 * (p.qy * p.qy + p.qz * p.qz))

    def euler(self):
        p = self.plant
        return q_to_euler((p.qw, p.qx, p.qy, p.qz))

    # ------------------------------------------------------------------------------ parameters
    def _commander_params(self) -> Params:
        pt = self.params
        return Params(
            of_loss_timeout_s=pt.get("COM_OF_LOSS_T"), of_loss_land=pt.get("COM_OBL_RC_ACT") == OBL_ACT_LAND,
            takeoff_alt_m=pt.get("MIS_TAKEOFF_ALT"), disarm_land_s=pt.get("COM_DISARM_LAND"),
            disarm_preflight_s=pt.get("COM_DISARM_PRFLT"), takeoff_speed_m_s=pt.get("MPC_TKO_SPEED"),
            land_speed_m_s=pt.get("MPC_LAND_SPEED"))

    def params_changed(self, name: str) -> None:
        self.commander.p = self._commander_params()
        if name == "MPC_THR_HOVER":
            self.hte.hover = self.params.get("MPC_THR_HOVER")  # the estimator restarts from the new value
        # MPC_TILTMAX_AIR and MPC_USE_HTE are read from the table every outer tick.

    # ------------------------------------------------------------------------------ outer loop
    def _outer(self) -> None:
        t = self.t_s
        com = self.commander
        # One read of the state for the whole tick (the commander, the controller and the telemetry all see
        # the same physics instant): the same values local_position(), yaw() and the plant's views give.
        s = self.plant.snapshot()
        o = self.origin_ned
        pos = (s[_PN] - o[0], s[_PE] - o[1], s[_PD] - o[2])
        qw, qx, qy, qz = s[_QW], s[_QX], s[_QY], s[_QZ]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        com.tick(t, pos, yaw, s[_ON_GROUND] != 0.0)
        if com.messages:
            self.telemetry.flush_statustext()
        req = com.request(pos, yaw, self.dt_pos)
        self.rates_direct = None
        self.yaw_rate_ff = 0.0
        kind = req.kind
        if kind == "local":
            self.motors_on = True
            self._local(req, pos, s, yaw)
        elif kind == "attitude":
            self.motors_on = True
            sp = req.att
            self.thrust_sp = sp.thrust
            self.pos.reset()
            if sp.q is None:
                self.rates_direct = sp.body_rates
                self.rsp = sp.body_rates
            else:
                self.q_sp = sp.q
                if sp.body_rates is not None:
                    self.yaw_rate_ff = sp.body_rates[2]
        else:  # "off", "idle"
            self.motors_on = False
            self.thrust_sp = 0.0
            self.rate.reset()
            self.pos.reset()
        self.telemetry.tick(t, s)

    def _local(self, req, pos, s, yaw_now: float) -> None:
        """Position / velocity / acceleration cascade; `s` is this tick's state snapshot, yaw_now its heading."""
        acc = self.pos.update(pos, (s[_VN], s[_VE], s[_VD]), (s[_ACC_N], s[_ACC_E], s[_ACC_D]), req.pos, req.vel,
                              req.acc, self.dt_pos, saturated=self.thrust_limited, vel_limits=req.vel_limits)
        values = self.params.values  # (type, value) by name; read every tick, PARAM_SET may change them
        use_hte = values["MPC_USE_HTE"][1] != 0
        if use_hte and not self.commander.landed:
            # Measured: the vertical share of the collective actually commanded, and the acceleration.
            qx, qy = s[_QX], s[_QY]
            r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
            self.hte.update(self.thrust_sp * r22, s[_ACC_D], self.dt_pos)
        hover = self.hte.hover if use_hte else values["MPC_THR_HOVER"][1]
        tilt = math.radians(values["MPC_TILTMAX_AIR"][1])
        (tx, ty, tz), self.thrust_limited = thrust_from_accel(acc[0], acc[1], acc[2], hover, tilt,
                                                              self.pos_gains)
        yaw = req.yaw if req.yaw == req.yaw else yaw_now
        self.q_sp, self.thrust_sp = attitude_from_thrust(tx, ty, tz, yaw)
        if req.yaw_rate == req.yaw_rate:
            self.yaw_rate_ff = req.yaw_rate
