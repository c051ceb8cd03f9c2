"""The agent: bus + neighbour table + MAVLink link + controller + phases, one control period per `tick`.

`Agent.tick(now)` does one period and never blocks, so the launcher's lockstep mode and the tests drive
it with a manual clock; `Agent.run(stop)` ticks on absolute deadlines of the run clock (no drift) and
measures rate, jitter (lateness of each wake-up behind its deadline) and deadline misses (whole periods
skipped). Phases and command semantics: agent.phases. Wire formats: agent.wire.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mav

from agent import wire
from agent.bus import decode_clock_reply
from agent.clock import OffsetEstimator
from agent.control import thrust
from agent.control.trajectory import min_jerk
from agent.controller import VehicleController
from agent.formation import FormationPlan
from agent.mavlink_link import AUTO_LOITER, OFFBOARD, MavlinkLink
from agent.neighbours import NeighbourTable
from agent.phases import AIRBORNE, GROUND, OFFBOARD_RETRY_S, PRESTREAM_S, TAKEOFF_TIMEOUT_S, Phase
from agent.probe import LatencyProbe
from agent.scenario import Scenario, parents_first

STATUS_PERIOD_S = 0.5
HOLD_DAMPING_PER_S = 1.0  # hold setpoint: a = -k v, m/s^2 per m/s
HOLD_ACCEL_MAX = 2.0  # m/s^2
LATE_JOIN_QUERIES_AT_S = (0.0, 0.3, 1.0, 2.5)  # after start, while nothing has been commanded (0.3: discovery)
JITTER_WINDOW = 1000
GOTO_DEFAULT_S = 5.0
CLOCK_PING_PERIOD_S = 1.0  # ping each parent's clock this often (run clock) ...
CLOCK_PING_FAST_S = 0.2  # ... after the first CLOCK_PING_FAST_N pings at this spacing
CLOCK_PING_FAST_N = 5


class LoopStats:
    """Tick count, deadline misses and wake-up lateness (run-clock seconds) of the control loop."""

    def __init__(self) -> None:
        self.ticks = 0
        self.deadline_misses = 0
        self._late = [0.0] * JITTER_WINDOW
        self._n = 0
        self._rate_t0: float | None = None
        self._rate_n0 = 0
        self.rate_hz = 0.0

    def record(self, lateness_s: float) -> None:
        self._late[self._n % JITTER_WINDOW] = lateness_s
        self._n += 1

    def tick(self, now: float) -> None:
        self.ticks += 1
        if self._rate_t0 is None:
            self._rate_t0, self._rate_n0 = now, self.ticks
        elif now - self._rate_t0 >= 1.0:  # rate over the last >= 1 s of run time
            self.rate_hz = (self.ticks - self._rate_n0) / (now - self._rate_t0)
            self._rate_t0, self._rate_n0 = now, self.ticks

    def jitter_ms_p99(self) -> float:
        n = min(self._n, JITTER_WINDOW)
        if n == 0:
            return 0.0
        a = sorted(self._late[:n])
        return 1e3 * a[min(n - 1, int(0.99 * n))]

    def as_dict(self) -> dict:
        return {"rate_hz": round(self.rate_hz, 2), "jitter_ms_p99": round(self.jitter_ms_p99(), 3),
                "deadline_misses": self.deadline_misses, "ticks": self.ticks}


class Agent:
    """One vehicle's agent. `link` is None exactly for a virtual leader.

    on_exit: what `shutdown()` does with an airborne vehicle, "hold" (AUTO.LOITER) or "land";
    default comms.lost_action.
    """

    def __init__(self, scenario: Scenario, vid: int, bus, clock, link: MavlinkLink | None = None, *,
                 on_exit: str | None = None, plan: FormationPlan | None = None, late_join: bool = True):
        self.sc = scenario
        self.vid = vid
        self.vehicle = scenario.vehicle(vid)
        self.role = self.vehicle.role
        if (link is None) != (self.role == "virtual"):
            raise ValueError(f"vehicle {vid} ({self.role}): a link is needed exactly for a real vehicle")
        self.bus = bus
        self.clock = clock
        self.link = link
        self.on_exit = on_exit or scenario.comms.lost_action
        self.plan = plan or FormationPlan(scenario)
        self.period_s = 1.0 / scenario.control.rate_hz
        self.controller = None if self.role == "virtual" else VehicleController(scenario, vid, self.plan)
        self.rejected = wire.Rejections()
        self.nb = NeighbourTable([e.parent for e in scenario.parents(vid)], scenario.stale_after_s,
                                 scenario.comms.lost_after, wire.StateValidator(self.rejected))
        self.encoder = wire.StateEncoder(vid)
        self.stats = LoopStats()
        self.phase = Phase.IDLE
        self.failsafe: str | None = None
        self.degraded: str | None = None  # lost_action in force
        self.start_t: float | None = None  # run time of formation t = 0 (pending or running)
        self.last_cmd: wire.Command | None = None
        self.ack: str | None = None
        self.ack_result = ""
        self._seen_cids: set[str] = set()
        self._late_results: dict[str, str] = {}  # cid -> result of a command adopted by late join, not yet acked
        self.saturated_ticks = 0
        self.last_command = None  # last controller Command
        self._last_ctrl_t: float | None = None
        self._phase_t = 0.0  # run time the phase was entered
        self._stream_since: float | None = None
        self._offboard_asked_t = -math.inf
        self._takeoff_sent = False
        self._arm_asked_t = -math.inf
        self._t0: float | None = None
        self._late_queries = list(LATE_JOIN_QUERIES_AT_S) if late_join else []
        self._late_pending = False
        self._commanded = False
        self._next_status_t = -math.inf
        self._status_now = False
        # Virtual leader's published state and its goto move.
        self._goto: tuple[float, float, tuple, tuple] | None = None  # (t0, t1, p0, p1)
        self._hold_p: tuple | None = None
        self.published = 0
        self.probe = LatencyProbe.from_env()  # bench/scale.py's latency probe; None unless FORMATION_PROBE
        self._takeoff_z: float | None = None  # world z when take-off was asked ("global" position source)
        # Parents' clock offsets (NTP-style pings of their clock queryables; agent.clock.OffsetEstimator).
        self.clock_est = {e.parent: OffsetEstimator() for e in scenario.parents(vid)}
        self._next_ping_t = -math.inf
        self._pings = 0

    # ------------------------------------------------------------------------------------ helpers

    def _enter(self, phase: Phase, now: float) -> None:
        if phase != self.phase:
            self.phase = phase
            self._phase_t = now
            self._status_now = True

    def formation_time(self, now: float) -> float | None:
        if self.phase == Phase.FORMATION and self.start_t is not None:
            return now - self.start_t
        return None

    def ready(self, now: float) -> bool:
        return self.link is None or self.link.telemetry_ok(now)

    # ------------------------------------------------------------------------------------ the tick

    def tick(self, now: float | None = None) -> None:
        """One control period at run time `now` (default: the clock's now)."""
        now = self.clock.now() if now is None else now
        if self._t0 is None:
            self._t0 = now
        link = self.link
        if link is not None:
            link.poll(now)
        nb = self.nb
        for vid, recv_t, data in self.bus.drain_states():
            if nb.on_sample(vid, recv_t, data) and self.probe is not None:
                self.probe.on_age(recv_t - nb.parents[vid].state.t)
        for vid, alive in self.bus.drain_liveliness():
            nb.on_liveliness(vid, alive)
        for data in self.bus.drain_commands():
            cmd = wire.decode_command(data, self.rejected)
            if cmd is not None:
                self.handle_command(cmd, now)
        self._clock_sync(now)
        self._late_join(now)
        if link is None:
            self._step_virtual(now)
        else:
            self._step_vehicle(now)
        self.stats.tick(now)
        if now >= self._next_status_t or self._status_now:
            urgent, self._status_now = self._status_now, False
            self._next_status_t = now + STATUS_PERIOD_S
            self.bus.publish_status(wire.encode_status(self.status(now)), urgent=urgent)

    # ------------------------------------------------------------------------------------ commands

    def handle_command(self, cmd: wire.Command, now: float, *, late: bool = False) -> None:
        if not cmd.for_vehicle(self.vid):
            return
        if cmd.cid in self._seen_cids:
            # The live copy of a command first adopted through the late-join query (its reply can overtake the
            # broadcast on a lossy link): acknowledge it now, or the operator never sees this agent's ack.
            if not late and cmd.cid in self._late_results:
                self.ack, self.ack_result = cmd.cid, self._late_results.pop(cmd.cid)
                self._status_now = True
            return
        self._seen_cids.add(cmd.cid)
        self._commanded = True
        result = self._apply(cmd, now)
        if late:
            self._late_results[cmd.cid] = result
        else:
            self.ack, self.ack_result = cmd.cid, result
        if result == "ok" and cmd.cmd != "goto":
            self.last_cmd = cmd
            self.bus.set_last_command(wire.encode_command(cmd))
        self._status_now = True

    def _apply(self, cmd: wire.Command, now: float) -> str:
        ph = self.phase
        if cmd.cmd == "goto":
            if self.role != "virtual":
                return "ignored: goto is for the virtual leader"
            p0 = self._virtual_pva(now)[0]
            dur = cmd.duration or GOTO_DEFAULT_S
            self._goto = (now, now + dur, p0, cmd.target)
            return "ok"
        if cmd.cmd == "takeoff":
            if ph not in GROUND:
                return f"ignored: {ph}"
            self._begin_takeoff(now)
            return "ok"
        if cmd.cmd == "start":
            if ph in (Phase.FORMATION, Phase.LANDING):
                return f"ignored: {ph}"
            clock_problem = self.clock_problem(now)
            if clock_problem:
                return f"ignored: {clock_problem}"
            self.start_t = cmd.start_t
            self._goto = None
            if ph in GROUND:
                self._begin_takeoff(now)
            return "ok"
        if cmd.cmd == "land":
            if ph not in AIRBORNE:
                return f"ignored: {ph}"
            # A virtual leader lands where it is, as a vehicle does, not back at the plan's start: its state stays
            # continuous for the report's last samples and for any child still following it.
            self._hold_p = self._virtual_pva(now)[0] if self.link is None else None
            self.start_t = None
            if self.link is not None:
                self.link.land(now)
            self._enter(Phase.LANDING, now)
            return "ok"
        if cmd.cmd == "hold":
            if ph not in AIRBORNE:
                return f"ignored: {ph}"
            self.start_t = None
            self.degraded = None
            self._hold(now)
            return "ok"
        return "ignored: unknown"

    def _begin_takeoff(self, now: float) -> None:
        self.failsafe = None
        self._takeoff_sent = False
        self._arm_asked_t = -math.inf
        self._enter(Phase.TAKEOFF, now)

    def _hold(self, now: float, failsafe: str | None = None) -> None:
        """Hand the vehicle to PX4 Hold (AUTO.LOITER) and wait in READY (a pending start is dropped)."""
        self.start_t = None
        if self.link is not None:
            self.link.set_mode(AUTO_LOITER, now)
        if self.controller is not None:
            self.controller.reset()
        self._stream_since = None
        self._last_ctrl_t = None
        if failsafe:
            self.failsafe = failsafe
        self._hold_p = self._virtual_pva(now)[0] if self.link is None else None
        self._enter(Phase.READY, now)

    # ------------------------------------------------------------------------------------ clocks

    def _clock_sync(self, now: float) -> None:
        bus = self.bus
        for vid, t0, data, t2 in bus.drain_clock_replies():
            est = self.clock_est.get(vid)
            t1 = decode_clock_reply(data, vid)
            if est is not None and t1 is not None:
                est.add(t0, t1, t2)
        if self.clock_est and now >= self._next_ping_t:
            self._pings += 1
            fast = self._pings <= CLOCK_PING_FAST_N
            self._next_ping_t = now + (CLOCK_PING_FAST_S if fast else CLOCK_PING_PERIOD_S) * self.clock.speed
            bus.ping_clocks()

    def clock_offsets(self, now: float) -> dict[int, float | None]:
        """Parent id -> its clock minus ours, s (None: not measured yet / no recent answer)."""
        return {p: est.offset(now) for p, est in self.clock_est.items()}

    def clock_problem(self, now: float) -> str | None:
        """Why a start must be refused for the clocks, or None. A parent whose offset is unknown (no answer to
        the pings: an old agent, an access-control policy without the clock key) does not block: its state
        timestamps are then trusted as they are, exactly as before clock checks existed."""
        bound_ms = self.sc.comms.max_clock_offset_ms
        # Judged on the NTP lower bound |offset| - rtt/2: a lopsided exchange on a loaded host is no evidence.
        bad = [(p, 1e3 * est.offset(now)) for p, est in self.clock_est.items()
               if est.certain_offset(now) is not None and 1e3 * est.certain_offset(now) > bound_ms]
        if not bad:
            return None
        worst = max(bad, key=lambda x: abs(x[1]))
        return (f"clock offset to vehicle {worst[0]} is {worst[1]:+.1f} ms, beyond "
                f"comms.max_clock_offset_ms = {bound_ms:g} ms (sync the clocks: docs/DEPLOY.md)")

    def _clock_status(self, now: float) -> dict:
        offs, rtts = {}, {}
        for p, est in self.clock_est.items():
            o, r = est.offset(now), est.rtt(now)
            offs[str(p)] = None if o is None else round(1e3 * o, 3)
            rtts[str(p)] = None if r is None else round(1e3 * r, 3)
        known = [abs(v) for v in offs.values() if v is not None]
        return {"offset_ms": offs, "rtt_ms": rtts, "max_abs_offset_ms": max(known) if known else None,
                "bound_ms": self.sc.comms.max_clock_offset_ms}

    def _late_join(self, now: float) -> None:
        """Adopt the newest last command the fleet reports, if nothing was commanded to us yet."""
        if self._commanded:
            self._late_queries = []
            self._late_pending = False
            return
        if self._late_pending:
            replies, done = self.bus.drain_last_commands()
            if not done:
                return
            self._late_pending = False
            cmds = [c for c in (wire.decode_command(r, wire.Rejections()) for r in replies) if c is not None]
            if cmds:
                newest = max(cmds, key=lambda c: c.t)
                self._late_queries = []
                self.handle_command(newest, now, late=True)
            return
        if self._late_queries and now - self._t0 >= self._late_queries[0]:
            self._late_queries.pop(0)
            self.bus.request_last_commands()
            self._late_pending = True

    # ------------------------------------------------------------------------------------ vehicle

    def _step_vehicle(self, now: float) -> None:
        link = self.link
        ph = self.phase
        if link.failsafe is not None:
            # Autopilot silent: stop commanding (nothing would arrive; PX4 runs its own failsafe).
            if self.failsafe != link.failsafe:
                self._status_now = True  # report it at once, not at the next 2 Hz status
            self.failsafe = link.failsafe
            self._publish_vehicle_state(now)
            return
        if self.failsafe == "autopilot_lost":
            self.failsafe = None
            self._status_now = True
        if ph == Phase.TAKEOFF:
            self._step_takeoff(now)
        elif ph == Phase.READY:
            if self.start_t is not None:
                self._prepare_formation(now)
        elif ph == Phase.FORMATION:
            self._step_formation(now)
        elif ph == Phase.LANDING:
            if self._phase_t + 1.0 < now and (link.landed_state == 1 or not link.armed):
                self._enter(Phase.LANDED, now)
        self._publish_vehicle_state(now)

    def _step_takeoff(self, now: float) -> None:
        link = self.link
        if not link.telemetry_ok(now):
            return  # wait for the autopilot (a takeoff ordered before it was up)
        if not link.armed:
            if not link.pending(mav.MAV_CMD_COMPONENT_ARM_DISARM) and now - self._arm_asked_t > 1.0:
                self._arm_asked_t = now
                link.arm(now)
            return
        if not self._takeoff_sent:
            if link.mode == AUTO_LOITER and link.landed_state == 2:  # airborne in Hold (a restarted agent)
                self.failsafe = None
                self._enter(Phase.READY, now)
                return
            self._takeoff_sent = True
            self._takeoff_z = link.p_world[2] if link.p_world is not None else None
            link.takeoff(self.sc.takeoff_altitude, now)
            return
        res = link.result(mav.MAV_CMD_NAV_TAKEOFF)
        if res is not None and res not in (mav.MAV_RESULT_ACCEPTED,):
            self.failsafe = f"takeoff_refused:{res}"
            self._takeoff_sent = False  # try again (PX4 may have disarmed meanwhile)
            return
        ground_z = self.vehicle.origin[2]
        if link.plane is not None and self._takeoff_z is not None:  # GPS: no local origin to go by
            ground_z = self._takeoff_z
        high = link.p_world is not None and link.p_world[2] - ground_z >= 0.8 * self.sc.takeoff_altitude
        airborne = link.landed_state == 2 or (link.landed_state == 0 and high)
        if res == mav.MAV_RESULT_ACCEPTED and link.mode == AUTO_LOITER and airborne:
            self.failsafe = None
            self._enter(Phase.READY, now)
        elif now - self._phase_t > TAKEOFF_TIMEOUT_S:
            if airborne:
                self._hold(now, failsafe="takeoff_timeout")
            else:
                self.failsafe = "takeoff_timeout"
                self._enter(Phase.IDLE, now)

    def _prepare_formation(self, now: float) -> None:
        """READY with a start pending: pre-stream, ask OFFBOARD, enter FORMATION at start_t."""
        link = self.link
        if not self._send_hold_setpoint(now):
            return
        if self._stream_since is None:
            self._stream_since = now
        if link.mode == OFFBOARD:
            if now >= self.start_t:
                self.controller.reset()
                self._last_ctrl_t = None
                self.degraded = None
                self._enter(Phase.FORMATION, now)
            return
        if now - self._stream_since >= PRESTREAM_S and now - self._offboard_asked_t >= OFFBOARD_RETRY_S:
            self._offboard_asked_t = now
            link.set_mode(OFFBOARD, now)

    def _step_formation(self, now: float) -> None:
        link, nb = self.link, self.nb
        if self.role == "follower":
            if self.degraded is None and nb.all_lost(now):
                self.degraded = self.sc.comms.lost_action
                self._status_now = True
                if self.degraded == "land":
                    link.land(now)
                else:
                    link.set_mode(AUTO_LOITER, now)
                self._last_ctrl_t = None
            elif self.degraded is not None and not nb.all_lost(now):
                if self.degraded == "land" and link.landed_state == 1:
                    self._enter(Phase.LANDED, now)
                    return
                if link.mode_change_pending:
                    # Until the lost action (or the OFFBOARD asked since) is answered, `link.mode` is the mode before
                    # it: rejoining on it would fly formation setpoints at a vehicle in hold.
                    pass
                elif link.mode == OFFBOARD:  # back in: rejoin
                    self.degraded = None
                    self._status_now = True
                elif now - self._offboard_asked_t >= OFFBOARD_RETRY_S:
                    self._offboard_asked_t = now
                    link.set_mode(OFFBOARD, now)
        if self.degraded is not None:
            if self.degraded == "land" and link.landed_state == 1:
                self._enter(Phase.LANDED, now)
                return
            self._send_hold_setpoint(now)  # keep the stream recent for the switch back
            return
        if link.mode != OFFBOARD and now - self._offboard_asked_t > 1.0 and now - self._phase_t > 1.0:
            # Someone else (RC, PX4 failsafe) took the vehicle: do not fight it.
            self.start_t = None
            self.failsafe = f"mode:{link.mode_name}"
            self._stream_since = None
            self._enter(Phase.READY, now)
            return
        if not link.telemetry_ok(now):
            return
        t = now - self.start_t
        dt = 0.0 if self._last_ctrl_t is None else now - self._last_ctrl_t
        self._last_ctrl_t = now
        cmd = self.controller.update(t, link.p_world, link.v_world, nb.live(now), dt)
        self.last_command = cmd
        if cmd.sat_xy or cmd.sat_z:
            self.saturated_ticks += 1
        if self.sc.control.setpoint == "accel":
            ok = link.send_accel(cmd.accel, now)
        else:
            ok = link.send_attitude(cmd.q, cmd.thrust, now)
        if not ok:
            self._hold(now, failsafe="bad_setpoint")
        elif self.probe is not None:
            self.probe.on_setpoint(self.clock.now(), nb.parents)

    def hold_accel(self) -> tuple[float, float, float]:
        """Velocity damping: what the agent streams while waiting (pre-stream, degraded)."""
        v = self.link.v_world or (0.0, 0.0, 0.0)
        k, m = HOLD_DAMPING_PER_S, HOLD_ACCEL_MAX
        return tuple(min(max(-k * x, -m), m) for x in v)

    def _send_hold_setpoint(self, now: float) -> bool:
        link = self.link
        if not link.telemetry_ok(now):
            return False
        a = self.hold_accel()
        if self.sc.control.setpoint == "accel":
            return link.send_accel(a, now)
        psi = self.controller.psi
        t_spec, phi, theta = thrust.thrust_attitude_from_accel(a, psi)
        q = thrust.quaternion_from_euler(phi, theta, psi)
        return link.send_attitude(q, thrust.normalised_thrust(t_spec, self.controller.hover_thrust), now)

    def _publish_vehicle_state(self, now: float) -> None:
        link = self.link
        if link.p_world is None or link.t_pos is None or now - link.t_pos > self.nb.lost_after_s:
            return  # nothing trustworthy to tell the children
        acc = self.last_command.accel if (self.last_command is not None and self.phase == Phase.FORMATION) else None
        # Stamped as it leaves (not at the tick's start): a child's state age is then the transport's delay, not
        # this tick's controller and setpoint too. The position is the newest telemetry, read at the tick's start.
        self.bus.publish_state(self.encoder.encode(self.clock.now(), link.p_world, link.v_world, acc,
                                                   str(self.phase)))
        self.published += 1

    # ------------------------------------------------------------------------------------ virtual

    def _virtual_pva(self, now: float):
        if self._goto is not None:
            t0, t1, p0, p1 = self._goto
            return min_jerk(now, t0, t1, p0, p1)
        if self._hold_p is not None:
            return self._hold_p, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        t = self.formation_time(now)
        return self.plan.centre(0.0 if t is None else t)

    def _step_virtual(self, now: float) -> None:
        ph = self.phase
        if ph == Phase.TAKEOFF:
            self._enter(Phase.READY, now)
        elif ph == Phase.READY and self.start_t is not None and now >= self.start_t:
            self._hold_p = None
            self._enter(Phase.FORMATION, now)
        elif ph == Phase.LANDING:
            self._enter(Phase.LANDED, now)
        p, v, a = self._virtual_pva(now)
        self.bus.publish_state(self.encoder.encode(now, p, v, a, str(self.phase)))
        self.published += 1

    # ------------------------------------------------------------------------------------ status

    def status(self, now: float) -> dict:
        link = self.link
        t_form = self.formation_time(now)
        st = {
            "id": self.vid, "t": now, "role": self.role, "phase": str(self.phase),
            "armed": bool(link.armed) if link else False, "mode": link.mode_name if link else "virtual",
            "failsafe": self.failsafe, "ready": self.ready(now), "degraded": self.degraded,
            "ack": self.ack, "ack_result": self.ack_result,
            "last_cmd": self.last_cmd.to_map() if self.last_cmd else None,
            "formation_t": t_form, "start_t": self.start_t,
            "loop": self.stats.as_dict(),
            "comms": {"rejected": self.rejected.as_dict(), "state_age_ms": self.nb.age_stats_ms(),
                      "parents": self.nb.counts(now)},
            "saturated_ticks": self.saturated_ticks,
            "refused_setpoints": link.refused if link else 0,
            "clock": self._clock_status(now),
        }
        if self.probe is not None:
            st["probe"] = self.probe.as_dict()
        return st

    # ------------------------------------------------------------------------------------ running

    def run(self, stop: Callable[[], bool], max_ticks: int | None = None) -> None:
        """Tick on absolute run-clock deadlines until stop() is true (checked every period)."""
        run_agents([self], stop, max_ticks)

    def shutdown(self, wall_budget_s: float = 0.6) -> None:
        """Leave the vehicle safe: an airborne one goes to hold or lands (on_exit); wait briefly for the ack."""
        shutdown_agents([self], wall_budget_s)

    def _hand_over(self) -> int | None:
        """The first half of shutdown: an airborne vehicle to hold or landing. The MAVLink command to wait for."""
        link = self.link
        if link is None or self.phase not in AIRBORNE or link.failsafe is not None:
            return None
        now = self.clock.now()
        if self.on_exit == "land":
            link.land(now)
            self._enter(Phase.LANDING, now)
            return mav.MAV_CMD_NAV_LAND
        link.set_mode(AUTO_LOITER, now)
        self._enter(Phase.READY, now)
        return mav.MAV_CMD_DO_SET_MODE

    def _final_status(self) -> None:
        try:
            self.bus.publish_status(wire.encode_status(self.status(self.clock.now())))
        except Exception:  # the session may already be closing; the status is best effort
            pass


def tick_phase_s(sc: Scenario, vid: int) -> float | None:
    """Where in each control period vehicle `vid` ticks on the run clock's grid ([comms] tick_stagger_ms: its rank in
    parents-first order times the stagger, modulo the period), or None: from its own start (tick_stagger_ms = 0)."""
    stagger_s = sc.comms.tick_stagger_ms * 1e-3
    if stagger_s <= 0.0:
        return None
    return math.fmod(parents_first(sc).index(vid) * stagger_s, 1.0 / sc.control.rate_hz)


def run_agents(agents: list[Agent], stop: Callable[[], bool], max_ticks: int | None = None,
               phase_s: float | None = None) -> None:
    """Tick the agents on the absolute deadlines of their (one) run clock and period until stop() is true.

    One agent is a vehicle's process; several (`formation-agent --id A --id B ...`, a simulation of many vehicles
    on one machine) tick back to back at each deadline, each with its own bus and link, and each records its own
    lateness: the later ones in the round also wait for the earlier ones' ticks. A round that overran whole periods
    counts them as every agent's deadline misses and does not burst to catch up. The deadlines start at the clock's
    now, or, with `phase_s`, on the run clock's grid at phase_s into each period (tick_phase_s)."""
    first = agents[0]
    period, clock = first.period_s, first.clock
    if any(a.period_s != period or a.clock is not clock for a in agents):
        raise ValueError("agents ticked together need one clock and one control period")
    t_next = clock.now()
    if phase_s is not None:  # the first grid point at or after now: every process of the run agrees on the grid
        t_next = phase_s + math.ceil((t_next - phase_s) / period) * period
        clock.sleep_until(t_next)
    while not stop():
        late = clock.now() - t_next
        if late >= period:
            skipped = int(late // period)
            for a in agents:
                a.stats.deadline_misses += skipped
            t_next += skipped * period
        for a in agents:
            now = clock.now()
            a.stats.record(max(0.0, now - t_next))
            a.tick(now)
        if max_ticks is not None and first.stats.ticks >= max_ticks:
            return
        t_next += period
        clock.sleep_until(t_next)


def shutdown_agents(agents: list[Agent], wall_budget_s: float = 0.6) -> None:
    """Leave every vehicle safe: all hand-overs first, then one wait (at most wall_budget_s) for their acks, then
    each agent's last status."""
    waiting = [(a, cmd) for a in agents if (cmd := a._hand_over()) is not None]
    deadline = time.monotonic() + wall_budget_s
    while waiting and time.monotonic() < deadline:
        waiting = [(a, cmd) for a, cmd in waiting if a.link.pending(cmd)]
        if not waiting:
            break
        time.sleep(0.01)
        for a, _ in waiting:
            a.link.poll(a.clock.now())
    for a in agents:
        a._final_status()
