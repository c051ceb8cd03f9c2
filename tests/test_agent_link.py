"""The MAVLink link against a minimal PX4 peer over real UDP on loopback: arm, takeoff, offboard, land;
frames; a setpoint with NaN never leaves the link; autopilot heartbeat loss -> failsafe."""

from __future__ import annotations

import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from agent.clock import ManualClock, RunClock
from agent.control.thrust import quaternion_from_euler
from agent.mavlink_link import (
    AUTO_LAND,
    AUTO_LOITER,
    OFFBOARD,
    Q_FLU_FRD,
    Q_NED_ENU,
    MavlinkLink,
    enu_to_ned,
    q_enu_flu_to_ned_frd,
    q_ned_frd_to_enu_flu,
    yaw_enu_from_q,
)
from agent.mavlink_transport import UdpIn, default_url, memory_pair, open_transport
from tests.test_agent_fakepx4 import FakePX4


def spin(link, px, clock, pred, timeout_s=5.0, setpoint=None):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        now = clock.now()
        px.step(now)
        link.poll(now)
        if setpoint is not None:
            setpoint(now)
        if pred():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def udp_pair():
    clock = RunClock()
    agent_end = UdpIn("127.0.0.1", 0)
    px_end = open_transport(f"udpout:127.0.0.1:{agent_end.port}")
    px = FakePX4(px_end, sysid=7, start=(2.0, -1.0, 0.0))
    link = MavlinkLink(agent_end, clock, sysid=7, origin=(10.0, 20.0, 0.5))
    yield link, px, clock
    link.close()
    px_end.close()


def test_arm_takeoff_offboard_land_over_udp(udp_pair):
    link, px, clock = udp_pair
    # The autopilot sends first; the link learns its address, sysid and asks for telemetry.
    assert spin(link, px, clock, lambda: link.telemetry_ok(clock.now()))
    assert link.target_system == 7 and link.target_component == 1
    def intervals():
        return [p for c, p in px.commands if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL]

    assert spin(link, px, clock, lambda: len(intervals()) >= 2)
    assert {int(p[0]) for p in intervals()} >= {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                              mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
    assert all(p[1] <= 20000 for p in intervals())  # >= 50 Hz
    # Origin offset and NED -> ENU: FakePX4's ENU (2, -1, 0) is local NED (-1, 2, -0).
    assert link.p_world == pytest.approx((12.0, 19.0, 0.5), abs=1e-6)
    assert link.mode == AUTO_LOITER and not link.armed and link.landed_state == 1
    link.arm()
    assert spin(link, px, clock, lambda: link.armed)
    assert link.result(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    link.takeoff(1.0)
    assert spin(link, px, clock, lambda: link.mode == (4, 2))
    assert spin(link, px, clock, lambda: link.mode == AUTO_LOITER and link.in_air, timeout_s=5.0)
    assert link.p_world[2] == pytest.approx(0.5 + 0.95, abs=0.1)
    # OFFBOARD without a stream is refused (as PX4 does); with a stream it is accepted.
    link.set_mode(OFFBOARD)
    assert spin(link, px, clock, lambda: link.result(mav.MAV_CMD_DO_SET_MODE) is not None)
    assert link.result(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    stream = lambda now: link.send_accel((0.0, 0.0, 0.0), now)  # noqa: E731
    spin(link, px, clock, lambda: False, timeout_s=0.3, setpoint=stream)
    link.set_mode(OFFBOARD)
    assert spin(link, px, clock, lambda: link.mode == OFFBOARD, setpoint=stream)
    assert link.result(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    # An accel setpoint east + up arrives as NED north 0, east +, down -.
    link.send_accel((0.5, 0.0, 0.2), clock.now())
    assert spin(link, px, clock, lambda: px.sp == ("accel", pytest.approx((0.5, 0.0, 0.2), abs=1e-6)))
    sp = px.setpoints[-1]
    assert (sp.coordinate_frame, sp.type_mask) == (mav.MAV_FRAME_LOCAL_NED, 0xC3F)
    assert (sp.afx, sp.afy, sp.afz) == pytest.approx((0.0, 0.5, -0.2), abs=1e-6)
    link.land()
    assert spin(link, px, clock, lambda: link.mode == AUTO_LAND)
    assert spin(link, px, clock, lambda: link.landed_state == 1 and not link.armed, timeout_s=5.0)


def _command_longs(b, parser) -> list:
    return [m for chunk in b.recv() for m in parser.parse_buffer(chunk) or () if m.get_type() == "COMMAND_LONG"]


def test_command_retries_then_times_out():
    clock = ManualClock(0.0)
    a, b = memory_pair()
    link = MavlinkLink(a, clock, sysid=1)
    link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), 0.0)
    sent = []
    parser = mav.MAVLink(None)
    for i in range(1, 12):
        link.poll(0.5 * i)
        sent += _command_longs(b, parser)
    assert [m.confirmation for m in sent] == [0, 1, 2, 3, 4]  # the first send + 4 retransmissions
    assert link.result(mav.MAV_CMD_COMPONENT_ARM_DISARM) == -1


def test_a_newer_mode_change_stops_the_retransmission_of_an_older_one():
    clock = ManualClock(0.0)
    a, b = memory_pair()
    link = MavlinkLink(a, clock, sysid=1)
    parser = mav.MAVLink(None)
    link.set_mode(AUTO_LOITER, 0.0)
    link.arm(0.1)  # not a mode change: it keeps its own retransmissions
    link.land(0.3)
    sent = _command_longs(b, parser)
    for i in range(1, 12):
        link.poll(0.3 * i)
        sent += _command_longs(b, parser)
    by_cmd = {c: [m.confirmation for m in sent if m.command == c] for c in {m.command for m in sent}}
    assert by_cmd[mav.MAV_CMD_DO_SET_MODE] == [0]  # sent once, before the land; never again
    assert by_cmd[mav.MAV_CMD_NAV_LAND] == [0, 1, 2, 3, 4]
    assert by_cmd[mav.MAV_CMD_COMPONENT_ARM_DISARM] == [0, 1, 2, 3, 4]
    assert link.result(mav.MAV_CMD_DO_SET_MODE) == -2 and link.result(mav.MAV_CMD_NAV_LAND) == -1


def test_a_land_asked_while_the_autopilot_stalls_is_not_undone_by_an_older_hold():
    """The fifth pass's saturated 32-vehicle launch: an agent asked Hold (its parents lost), then Land (the
    operator); the sim, starved, read them late, and the Hold's retransmissions, queued behind the Land, put the
    vehicle back in Hold, where it stayed. Against the real simulator in lockstep: it stalls 1.2 s while the
    agent asks Hold, then Land 0.3 s later; once it runs again the vehicle must land."""
    from sim.autopilot import SimAutopilot
    from sim.config import SimConfig
    from sim.transport import MemoryTransport

    clock = ManualClock(1000.0)
    sim_end, agent_end = MemoryTransport.pair()
    ap = SimAutopilot(SimConfig(vehicle_id=1), sim_end, clock)
    link = MavlinkLink(agent_end, clock, sysid=1)

    def run(seconds: float, sim: bool = True, until=None) -> None:
        end = clock.now() + seconds
        while clock.now() < end - 1e-9 and not (until is not None and until()):
            clock.set(clock.now() + 0.01)
            if sim:
                ap.advance(clock.now())
            link.poll(clock.now())

    run(2.0, until=lambda: link.telemetry_ok(clock.now()))
    link.arm()
    link.takeoff(2.0)
    run(10.0, until=lambda: link.mode == AUTO_LOITER and link.landed_state == 2 and not link.pending(
        mav.MAV_CMD_NAV_TAKEOFF))
    assert ap.mode_name == "Hold" and ap.truth.position_m[2] > 1.5
    link.set_mode(AUTO_LOITER)
    run(0.3, sim=False)
    link.land()
    run(0.9, sim=False)  # the sim is stalled: both wait in its transport, with what the link retransmits
    run(1.0)
    assert ap.mode_name == "Land"
    run(15.0, until=lambda: ap.commander.landed)
    assert ap.commander.landed and ap.mode_name == "Land"


def _q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


@given(st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(x * x for x in q) > 1e-3))
def test_frame_conversions_are_the_quaternion_products(raw):
    """The multiplied-out conversions equal Q_NED_ENU * q * Q_FLU_FRD and its inverse conj(Q_NED_ENU) * q *
    conj(Q_FLU_FRD), up to the sign that makes w >= 0."""
    n = math.sqrt(sum(x * x for x in raw))
    q = tuple(x / n for x in raw)
    conj = lambda a: (a[0], -a[1], -a[2], -a[3])  # noqa: E731
    for got, want in ((q_enu_flu_to_ned_frd(q), _q_mul(_q_mul(Q_NED_ENU, q), Q_FLU_FRD)),
                      (q_ned_frd_to_enu_flu(q), _q_mul(_q_mul(conj(Q_NED_ENU), q), conj(Q_FLU_FRD)))):
        sign = 1.0 if sum(g * w for g, w in zip(got, want, strict=True)) >= 0.0 else -1.0  # q and -q: one attitude
        assert got[0] >= 0.0 and got == pytest.approx(tuple(sign * x for x in want), abs=1e-12)


def test_frames_match_px4_reference():
    # PX4-MAVLINK.md: roll 10, pitch -5, yaw 90 deg (FRD/NED) -> q = [0.70106, 0.09230, 0.03084, 0.70643].
    # The same attitude in FLU/ENU: roll 10, pitch +5 (pitch changes sign), yaw 90 - 90 = 0.
    q_enu = quaternion_from_euler(math.radians(10), math.radians(5), 0.0)
    assert q_enu_flu_to_ned_frd(q_enu) == pytest.approx((0.70106, 0.09230, 0.03084, 0.70643), abs=1e-5)
    for yaw_deg in (-170, -30, 0, 45, 120):
        q = quaternion_from_euler(0.1, -0.2, math.radians(yaw_deg))
        assert q_ned_frd_to_enu_flu(q_enu_flu_to_ned_frd(q)) == pytest.approx(q, abs=1e-12)
        qn = q_enu_flu_to_ned_frd(quaternion_from_euler(0.0, 0.0, math.radians(yaw_deg)))
        yaw_ned = math.degrees(math.atan2(2 * (qn[0] * qn[3] + qn[1] * qn[2]), 1 - 2 * (qn[2] ** 2 + qn[3] ** 2)))
        assert (yaw_ned - (90 - yaw_deg) + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-9)
        yaw_back = yaw_enu_from_q(quaternion_from_euler(0, 0, math.radians(yaw_deg)))
        assert math.degrees(yaw_back) == pytest.approx(yaw_deg)
    assert enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert default_url(3) == "udpin:0.0.0.0:14542"


@pytest.mark.parametrize("q,thrust", [
    ((math.nan, 0.0, 0.0, 0.0), 0.5), ((1.0, 0.0, 0.0, 0.0), math.nan), ((1.0, 0.0, 0.0, 0.0), math.inf),
    ((1.0, 0.0, 0.0, 0.0), 1.2), ((1.0, 0.0, 0.0, 0.0), -0.1), ((2.0, 0.0, 0.0, 0.0), 0.5),
])
def test_bad_attitude_setpoint_never_leaves_the_link(q, thrust):
    a, b = memory_pair()
    link = MavlinkLink(a, ManualClock(0.0), sysid=1)
    b.recv()
    assert link.send_attitude(q, thrust, 0.0) is False
    assert b.recv() == [] and link.refused == 1 and link.sent_setpoints == 0
    assert link.send_attitude((1.0, 0.0, 0.0, 0.0), 0.47, 0.0) is True
    msgs = mav.MAVLink(None).parse_buffer(b.recv()[0])
    assert msgs[0].get_type() == "SET_ATTITUDE_TARGET" and msgs[0].type_mask == 7
    assert msgs[0].thrust == pytest.approx(0.47)


@pytest.mark.parametrize("a_enu", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -51.0)])
def test_bad_accel_setpoint_never_leaves_the_link(a_enu):
    a, b = memory_pair()
    link = MavlinkLink(a, ManualClock(0.0), sysid=1)
    assert link.send_accel(a_enu, 0.0) is False
    assert b.recv() == [] and link.refused == 1


def test_heartbeat_loss_is_a_failsafe_and_recovers():
    clock = ManualClock(0.0)
    a, b = memory_pair()
    px = FakePX4(b, sysid=1)
    link = MavlinkLink(a, clock, sysid=1)
    for _ in range(100):
        clock.advance(0.02)
        px.step(clock.now())
        link.poll(clock.now())
    assert link.connected(clock.now()) and link.failsafe is None
    px.silent = True
    t_lost = None
    for _ in range(150):
        clock.advance(0.02)
        px.step(clock.now())
        link.poll(clock.now())
        if link.failsafe and t_lost is None:
            t_lost = clock.now()
    assert link.failsafe == "autopilot_lost"
    assert 1.5 < t_lost - link.last_hb_t <= 1.56
    px.silent = False
    for _ in range(60):
        clock.advance(0.02)
        px.step(clock.now())
        link.poll(clock.now())
    assert link.failsafe is None


def test_bad_urls():
    for url in ("udpin:1234", "udpin:h:port", "bogus:1:2", "udpout:h:99999"):
        with pytest.raises(ValueError):
            open_transport(url)
