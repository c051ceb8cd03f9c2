"""PX4 rules on the MAVLink link, in lockstep: offboard failsafe timing, rejection, commands, params."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.config import Model, SimConfig, SimSettings
from sim.testing import Harness, level_q

HOVER = Model().hover_thrust
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
HOLD_MODE = 0x03040000
LAND_MODE = 0x06040000
OFFBOARD_MODE = 0x00060000


def _last_heartbeat(h: Harness):
    return h.client.of_type("HEARTBEAT")[-1]


def _offboard_hover(h: Harness, seconds: float = 1.0) -> None:
    h.arm_and_takeoff()
    h.client.attitude(level_q(), HOVER)
    h.client.command(SET_MODE, 1, 6, 0)
    h.run(seconds, 0.02, lambda hh: hh.client.attitude(level_q(), HOVER))
    assert h.ack(SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    assert h.ap.mode_name == "Offboard"


@pytest.mark.parametrize(("timeout_s", "action", "mode"), [(1.0, "hold", "Hold"), (0.5, "land", "Land")])
def test_offboard_loss_failsafe_fires_between_timeout_and_timeout_plus_half(timeout_s, action, mode):
    h = Harness(SimConfig(vehicle_id=1, settings=SimSettings(offboard_loss_timeout_s=timeout_s,
                                                             offboard_loss_action=action)))
    _offboard_hover(h)
    t_last = h.t
    h.client.attitude(level_q(), HOVER)  # the last setpoint, handled at the next advance
    fired = None
    while fired is None and h.t < t_last + 3.0:
        h.run(0.005)
        if h.ap.commander.failsafe:
            fired = h.t
    assert fired is not None
    assert timeout_s <= fired - t_last <= timeout_s + 0.5 * timeout_s
    assert h.ap.mode_name == mode
    h.run(1.2)  # next heartbeat says so
    hb = _last_heartbeat(h)
    assert hb.custom_mode == (HOLD_MODE if action == "hold" else LAND_MODE)
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL
    texts = [m.text for m in h.client.of_type("STATUSTEXT")]
    assert any("offboard" in t.lower() and mode in t for t in texts)


def test_offboard_rejected_without_recent_setpoint():
    h = Harness(SimConfig(vehicle_id=1))
    h.client.command(SET_MODE, 1, 6, 0)
    h.run(0.05)
    assert h.ack(SET_MODE) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    h.client.attitude(level_q(), 0.0)
    h.run(1.1)  # the one setpoint is now older than COM_OF_LOSS_T
    h.client.command(SET_MODE, 1, 6, 0)
    h.run(0.05)
    assert h.ack(SET_MODE) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    h.client.attitude(level_q(), 0.0)
    h.client.command(SET_MODE, 1, 6, 0)
    h.run(0.05)
    assert h.ack(SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    h.run(1.2)
    assert _last_heartbeat(h).custom_mode == OFFBOARD_MODE
    assert _last_heartbeat(h).base_mode == 17  # custom mode | guided, disarmed


BAD_ATTITUDE = [
    ((math.nan, 0.0, 0.0, 0.0), 0.5),
    ((1.5, 0.0, 0.0, 0.0), 0.5),  # |q| far from 1
    ((1.0, 0.0, 0.0, 0.0), 1.2),  # thrust above 1
    ((1.0, 0.0, 0.0, 0.0), -0.1),
    ((1.0, 0.0, 0.0, 0.0), math.nan),
]


@pytest.mark.parametrize(("q", "thrust"), BAD_ATTITUDE)
def test_malformed_attitude_setpoints_are_rejected_and_never_flown(q, thrust):
    h = Harness(SimConfig(vehicle_id=1))
    _offboard_hover(h)
    z0 = h.ap.truth.position_m[2]
    before = h.ap.rejected_setpoints
    h.run(0.5, 0.02, lambda hh: hh.client.attitude(q, thrust))
    assert h.ap.rejected_setpoints - before == 25
    # The good hover setpoint is still what flies; the bad stream did not refresh the timer either.
    assert abs(h.ap.truth.position_m[2] - z0) < 0.05
    h.run(0.7, 0.02, lambda hh: hh.client.attitude(q, thrust))
    assert h.ap.commander.failsafe and h.ap.mode_name == "Hold"


@pytest.mark.parametrize(("frame", "mask", "acc"), [
    (1, 0xC3F | 512, (0.0, 0.0, 0.0)),  # FORCE bit
    (1, 0xC3F, (math.nan, 0.0, 0.0)),
    (1, 0xC3F, (0.0, 0.0, 1e3)),  # out of range
    (12, 0xC3F, (0.0, 0.0, 0.0)),  # unsupported frame
    (1, 0xFFF & ~0x800 & ~0x400 | 0x1FF, (0.0, 0.0, 0.0)),  # nothing to control
])
def test_malformed_local_setpoints_are_rejected(frame, mask, acc):
    h = Harness(SimConfig(vehicle_id=1))
    h.client.accel(*acc, type_mask=mask, frame=frame)
    h.client.command(SET_MODE, 1, 6, 0)
    h.run(0.05)
    assert h.ap.rejected_setpoints == 1
    assert h.ack(SET_MODE) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_every_command_is_acknowledged_unknown_unsupported():
    h = Harness(SimConfig(vehicle_id=1))
    h.client.command(31000)  # MAV_CMD_USER_1
    h.client.command(SET_MODE, 1, float(HOLD_MODE), 0)  # the packed-custom-mode pitfall: accepted, no-op
    h.client.command(SET_MODE, 1, 3, 0)  # POSCTL needs RC
    h.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    h.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    h.client.command(ARM, math.nan, math.nan)  # malformed: answered, never crashes
    h.run(0.05)
    results = [(m.command, m.result) for m in h.client.of_type("COMMAND_ACK")]
    assert results == [(31000, 3), (SET_MODE, 0), (SET_MODE, 2), (512, 0), (512, 0), (ARM, 2)]
    assert h.ap.mode_name == "Hold"
    assert len(h.client.of_type("AUTOPILOT_VERSION")) == 1
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in h.client.received)


def test_heartbeat_encoding_and_rates():
    h = Harness(SimConfig(vehicle_id=1))
    h.run(2.0)
    hb = h.client.of_type("HEARTBEAT")
    assert len(hb) == 2
    assert (hb[0].type, hb[0].autopilot, hb[0].base_mode, hb[0].custom_mode, hb[0].system_status) == (
        2, 12, 29, HOLD_MODE, 3)
    assert len(h.client.of_type("LOCAL_POSITION_NED")) == pytest.approx(100, abs=1)
    assert len(h.client.of_type("ATTITUDE_QUATERNION")) == pytest.approx(100, abs=1)
    h.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5)
    h.client.command(ARM, 1)
    h.run(0.01)
    h.client.received.clear()
    h.run(2.0)
    assert len(h.client.of_type("LOCAL_POSITION_NED")) == pytest.approx(20, abs=1)
    hb = h.client.of_type("HEARTBEAT")[-1]
    assert (hb.base_mode, hb.system_status) == (157, 4)


def test_local_position_is_relative_to_origin_and_ned():
    cfg = SimConfig(vehicle_id=3, start_enu_m=(1.8, 0.3, 0.0), origin_enu_m=(1.0, -1.0, 0.0))
    h = Harness(cfg)
    h.run(0.1)
    lp = h.client.of_type("LOCAL_POSITION_NED")[-1]
    assert (lp.x, lp.y, lp.z) == pytest.approx((1.3, 0.8, 0.0), abs=1e-6)  # north = dy, east = dx


def test_takeoff_hold_land_and_auto_disarm():
    h = Harness(SimConfig(vehicle_id=1, takeoff_altitude_m=1.2))
    h.arm_and_takeoff(5.0)
    assert h.ap.mode_name == "Hold"
    assert h.ap.truth.position_m[2] == pytest.approx(1.2, abs=0.05)
    h.client.command(mavlink.MAV_CMD_NAV_LAND)
    t_land = h.t
    while h.ap.commander.armed and h.t < t_land + 10.0:
        h.run(0.05)
    assert not h.ap.commander.armed and h.ap.truth.landed
    # 1.2 m at 0.7 m/s, land detection 0.5 s, COM_DISARM_LAND 2 s.
    assert 1.2 / 0.7 + 2.0 < h.t - t_land < 1.2 / 0.7 + 4.0
    assert any("auto disarm" in m.text for m in h.client.of_type("STATUSTEXT"))
    ess = h.client.of_type("EXTENDED_SYS_STATE")[-1]
    assert ess.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_preflight_auto_disarm_after_10_s():
    h = Harness(SimConfig(vehicle_id=1))
    h.client.command(ARM, 1)
    h.run(9.9)
    assert h.ap.commander.armed
    h.run(0.3)
    assert not h.ap.commander.armed


def test_disarm_in_air_denied_unless_forced():
    h = Harness(SimConfig(vehicle_id=1))
    h.arm_and_takeoff()
    h.client.command(ARM, 0)
    h.run(0.05)
    assert h.ack(ARM) == mavlink.MAV_RESULT_DENIED and h.ap.commander.armed
    h.client.command(ARM, 0, 21196)
    h.run(0.05)
    assert h.ack(ARM) == mavlink.MAV_RESULT_ACCEPTED and not h.ap.commander.armed


def test_param_protocol_read_set_list():
    h = Harness(SimConfig(vehicle_id=1))
    c = h.client
    c.send(c.mav.param_request_list_encode(1, 1))
    h.run(0.02)
    values = {m.param_id: m for m in c.of_type("PARAM_VALUE")}
    assert {"MPC_THR_HOVER", "COM_OF_LOSS_T", "MIS_TAKEOFF_ALT"} <= set(values)
    assert values["COM_OF_LOSS_T"].param_count == len(values)
    c.send(c.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 2.5, 9))
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 1e6, 9))  # out of range: refused
    h.run(0.02)
    echoes = c.of_type("PARAM_VALUE")[-2:]
    assert [(m.param_id, m.param_value) for m in echoes] == [("MIS_TAKEOFF_ALT", 2.5), ("COM_OF_LOSS_T", 1.0)]
    h.arm_and_takeoff(5.0)
    assert h.ap.truth.position_m[2] == pytest.approx(2.5, abs=0.06)


def test_mission_list_is_empty():
    h = Harness(SimConfig(vehicle_id=1))
    h.client.send(h.client.mav.mission_request_list_encode(1, 1, 0))
    h.run(0.02)
    assert [m.count for m in h.client.of_type("MISSION_COUNT")] == [0]


def test_gcs_link_gets_its_own_telemetry_and_acks():
    from sim.autopilot import SimAutopilot
    from sim.clock import ManualClock
    from sim.testing import Client
    from sim.transport import MemoryTransport

    clock = ManualClock(50.0)
    sim_a, off_end = MemoryTransport.pair()
    sim_b, gcs_end = MemoryTransport.pair()
    ap = SimAutopilot(SimConfig(vehicle_id=4), sim_a, clock, gcs_transport=sim_b)
    offboard, gcs = Client(off_end, 4), Client(gcs_end, 4, system_id=255, component_id=190)
    gcs.command(ARM, 1)
    for _ in range(100):
        clock.advance(0.01)
        ap.advance(clock.now())
        offboard.poll()
        gcs.poll()
    assert [m.result for m in gcs.of_type("COMMAND_ACK")] == [0] and not offboard.of_type("COMMAND_ACK")
    for c in (offboard, gcs):
        assert len(c.of_type("HEARTBEAT")) == 1 and len(c.of_type("LOCAL_POSITION_NED")) == pytest.approx(50, abs=1)
    assert ap.truth.armed


def test_yaw_rate_with_local_setpoints_turns_the_heading():
    h = Harness(SimConfig(vehicle_id=1))
    h.arm_and_takeoff()
    c = h.client
    mask = 0x1F8 | 0x400  # position only + yaw rate (yaw ignored)

    def send(hh):
        hh.client.send(c.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, mask, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, math.radians(20.0)))

    yaw0 = h.ap.yaw()
    send(h)
    c.command(SET_MODE, 1, 6, 0)
    h.run(3.0, 0.02, send)
    turned = math.degrees(h.ap.yaw() - yaw0)
    assert turned == pytest.approx(60.0, abs=6.0)


SPEED = 2.0  # run seconds per wall second in the stall tests: COM_OF_LOSS_T = 0.5 s of wall time


class _RealTimeRig:
    """A sim on real UDP sockets and a scaled wall clock, driven by sim.main.run_many in bursts from the test's
    thread, with a client that streams hover setpoints; `stall` stops running the sim for a while, the client
    streaming from its own thread meanwhile (the kernel queues its datagrams)."""

    def __init__(self):
        from sim.autopilot import SimAutopilot
        from sim.clock import ScaledWallClock
        from sim.ports import free_udp_port
        from sim.testing import Client
        from sim.transport import UdpTransport

        sport, cport = free_udp_port(), free_udp_port()
        self.clock = ScaledWallClock(SPEED)
        self.sim_t = UdpTransport(("127.0.0.1", sport), ("127.0.0.1", cport))
        self.cli_t = UdpTransport(("127.0.0.1", cport), ("127.0.0.1", sport))
        self.ap = SimAutopilot(SimConfig(vehicle_id=1), self.sim_t, self.clock)
        self.client = Client(self.cli_t, 1)

    def run(self, seconds: float, stream: bool = True) -> None:
        from sim.main import run_many

        end = self.clock.now() + seconds
        while self.clock.now() < end:
            if stream:
                self.client.attitude(level_q(), HOVER)
            run_many([self.ap], self.clock, until_s=min(end, self.clock.now() + 0.02))
            self.client.poll()

    def stall(self, seconds: float, stream_for_s: float) -> float:
        """The sim does not run for `seconds`; the client streams for the first `stream_for_s` of them. Returns how
        far the run clock got ahead of the sim's physics meanwhile (run s): `seconds` and what a loaded machine
        adds to the sleep and to the last burst of `run`."""
        import threading

        stop_t = self.clock.now() + stream_for_s

        def stream():
            while self.clock.now() < stop_t:
                self.client.attitude(level_q(), HOVER)
                time.sleep(0.02 / SPEED)

        th = threading.Thread(target=stream)
        th.start()
        time.sleep(seconds / SPEED)
        th.join()
        return self.clock.now() - self.ap.run_clock_s

    def offboard_hover(self) -> None:
        self.client.command(ARM, 1)
        self.client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        self.run(4.0, stream=False)
        self.client.attitude(level_q(), HOVER)
        self.client.command(SET_MODE, 1, 6, 0)
        self.run(1.0)
        assert self.ap.mode_name == "Offboard" and self.ap.truth.position_m[2] > 0.5

    def close(self) -> None:
        self.sim_t.close()
        self.cli_t.close()


@pytest.fixture
def rig():
    r = _RealTimeRig()
    yield r
    r.close()


def test_a_starved_sim_pauses_its_world_and_fails_safe_when_its_client_stopped_during_the_stall(rig, capsys):
    """The sim process starved for 2 s (twice COM_OF_LOSS_T), its client silent after the stall's first 0.2 s
    (our agent stops streaming once its telemetry is 0.2 s old). The sim does not fly the stall's physics on the
    last setpoint, open loop: its world pauses for all of the stall but MAX_CATCH_UP_S, as PX4 SITL's lockstep
    does, and then, with no setpoint coming, it fails safe into Hold COM_OF_LOSS_T later, as PX4 does.

    History (docs/PERFORMANCE-HISTORY.md, the fifth and sixteenth passes): the sim used to catch
    the stall up, with its setpoints stamped at their physics read time, which failed safe here during the
    catch-up but also for a client that streamed all along; stamped with their read time instead, 10-23 of 32
    vehicles climbed 2-26 m in saturated launches, and replayed at their kernel arrival times, 4 of 32."""
    from sim.main import MAX_CATCH_UP_S

    rig.offboard_hover()
    z0 = rig.ap.truth.position_m[2]
    lag_s = rig.stall(2.0, stream_for_s=0.2)
    rig.run(0.05, stream=False)
    # The pause is the lag beyond MAX_CATCH_UP_S in whole outer periods (the lag is read again, a little later, by
    # the loop's first wake-up after the stall).
    assert 2.0 <= lag_s < 3.0
    assert lag_s - MAX_CATCH_UP_S - rig.ap.dt_pos - 1e-9 <= rig.ap.paused_s <= lag_s - MAX_CATCH_UP_S + 0.1
    said = [line for line in capsys.readouterr().err.splitlines() if "its world paused" in line]
    assert len(said) == 1 and said[0].startswith("formation-sim: vehicle 1: starved of CPU")  # one line
    assert not rig.ap.commander.failsafe and rig.ap.mode_name == "Offboard"
    assert rig.ap.truth.position_m[2] == pytest.approx(z0, abs=0.05)  # 0.1 s of physics, not 2 s, on the old setpoint
    rig.run(1.3, stream=False)  # COM_OF_LOSS_T = 1 s of run time after the last setpoint it read
    assert rig.ap.commander.failsafe
    assert rig.ap.mode_name == "Hold"


def test_a_starved_sim_keeps_offboard_for_a_client_that_streamed_through_the_stall(rig):
    """The same 2 s stall, the client streaming all along (the kernel queues its datagrams): the sim reads them
    where its world paused and stays in Offboard, hovering where it was. Caught up instead, it tripped the
    failsafe during the catch-up (the fifth pass's limitation)."""
    rig.offboard_hover()
    z0 = rig.ap.truth.position_m[2]
    rig.stall(2.0, stream_for_s=2.0)
    rig.run(0.05)
    assert not rig.ap.commander.failsafe and rig.ap.mode_name == "Offboard"
    assert rig.ap.truth.position_m[2] == pytest.approx(z0, abs=0.05)  # where it was: 0.15 s of physics since
    assert rig.ap.paused_s > 1.5
    rig.run(1.5)  # COM_OF_LOSS_T and more: the stream goes on, and so does Offboard
    assert not rig.ap.commander.failsafe and rig.ap.mode_name == "Offboard"
