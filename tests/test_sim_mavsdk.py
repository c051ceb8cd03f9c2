"""Conformance: a real MAVSDK client (4.x native binding) flies a real `formation-sim` process.

Discover, telemetry, arm, take off, hold, offboard with acceleration and with attitude setpoints (the
outer PD loop closed here on MAVSDK's own telemetry), land, auto-disarm. The run clock goes at 2x:
MAVSDK's own timers are wall-clock and loose enough for that, and every check is on the vehicle's state.
The tests share one process and run in file order.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import (  # noqa: E402
    AccelerationNed,
    Attitude,
    Offboard,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from sim.config import Model  # noqa: E402
from sim.ports import free_udp_port  # noqa: E402

SPEED = 2.0
G = 9.80665
HOVER = Model().hover_thrust
START_ENU = (1.8, 0.3, 0.0)
SCENARIO = """
name = "mavsdk-conformance"
duration = 10.0
takeoff_altitude = 1.0
[[vehicles]]
id = 1
role = "leader"
start = [1.8, 0.3, 0.0]
start_yaw_deg = 90.0
"""


def wait_for(predicate, timeout_s: float, poll_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


@pytest.fixture(scope="module")
def drone(tmp_path_factory):
    scen = Path(tmp_path_factory.mktemp("mavsdk")) / "s.toml"
    scen.write_text(SCENARIO)
    client_port = free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "1",
                             "--speed", str(SPEED), "--bind", f"127.0.0.1:{free_udp_port()}",
                             "--remote", f"127.0.0.1:{client_port}"], stderr=subprocess.DEVNULL)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://0.0.0.0:{client_port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "no autopilot discovered in 10 s"
        yield {"telemetry": Telemetry(system), "action": Action(system), "offboard": Offboard(system),
               "proc": proc, "sdk": sdk, "system": system}
    finally:
        sdk.destroy()
        proc.terminate()
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def ned(tel):
    p = tel.position_velocity_ned()
    return ((p.position.north_m, p.position.east_m, p.position.down_m),
            (p.velocity.north_m_s, p.velocity.east_m_s, p.velocity.down_m_s))


def test_discovery_and_telemetry_on_the_ground(drone):
    tel = drone["telemetry"]
    assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 5.0)
    assert tel.armed() is False
    assert wait_for(lambda: tel.landed_state() == LandedState.ON_GROUND, 5.0)
    assert tel.in_air() is False
    # MAVSDK reports NaN until the first message of a stream arrives after the first query.
    assert wait_for(lambda: not math.isnan(tel.position().latitude_deg), 3.0)
    assert wait_for(lambda: not math.isnan(tel.attitude_quaternion().w), 3.0)
    assert wait_for(lambda: not math.isnan(ned(tel)[0][0]), 3.0)
    pos = tel.position()
    lat0, lon0 = 47.397742, 8.545594
    assert pos.latitude_deg == pytest.approx(lat0 + math.degrees(0.3 / 6378137.0), abs=2e-7)
    assert pos.longitude_deg == pytest.approx(
        lon0 + math.degrees(1.8 / (6378137.0 * math.cos(math.radians(lat0)))), abs=2e-7)
    assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
    q = tel.attitude_quaternion()  # facing north, level: identity in NED/FRD
    assert (q.w, q.x, q.y, q.z) == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-3)
    (n, e, d), _ = ned(tel)
    assert (n, e, d) == pytest.approx((0.3, 1.8, 0.0), abs=1e-3)  # local origin = world origin here


def test_arm_takeoff_hold(drone):
    tel, act = drone["telemetry"], drone["action"]
    act.set_takeoff_altitude(1.5)  # PARAM_SET MIS_TAKEOFF_ALT
    assert act.get_takeoff_altitude() == pytest.approx(1.5)
    act.arm()
    assert wait_for(lambda: tel.armed(), 3.0)
    act.takeoff()
    assert wait_for(lambda: tel.in_air(), 5.0)
    assert wait_for(lambda: abs(ned(tel)[0][2] + 1.5) < 0.1 and tel.flight_mode() == FlightMode.HOLD, 10.0)
    act.hold()
    time.sleep(1.0 / SPEED)  # one second of hovering in Hold
    (n, e, d), (vn, ve, vd) = ned(tel)
    assert (n, e, d) == pytest.approx((0.3, 1.8, -1.5), abs=0.1)
    assert math.hypot(vn, ve) < 0.1 and abs(vd) < 0.1
    assert tel.landed_state() == LandedState.IN_AIR


def _pd(tel, target, kp=2.0, kv=2.5):
    p, v = ned(tel)
    return [kp * (target[i] - p[i]) - kv * v[i] for i in range(3)]


def _fly_to(drone, target, send, seconds):
    tel = drone["telemetry"]
    end = time.monotonic() + seconds / SPEED
    while time.monotonic() < end:
        send(_pd(tel, target))
        time.sleep(0.04 / SPEED)
    return ned(tel)


def test_offboard_acceleration_setpoints(drone):
    tel, off = drone["telemetry"], drone["offboard"]
    target = (1.3, 1.3, -2.0)
    off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
    off.start()
    assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 3.0)
    (n, e, d), (vn, ve, vd) = _fly_to(drone, target, lambda a: off.set_acceleration_ned(AccelerationNed(*a)), 8.0)
    assert tel.flight_mode() == FlightMode.OFFBOARD
    assert math.dist((n, e, d), target) < 0.1
    assert math.hypot(vn, ve, vd) < 0.15


def _attitude_from_accel(a):
    """Yaw 0 (north): pitch nose-down for north, roll right for east; thrust with the modelled hover."""
    an, ae, ad = a
    up = G - ad
    pitch = -math.atan2(an, up)
    roll = math.atan2(ae * math.cos(pitch), up)
    thrust = HOVER * math.sqrt(an * an + ae * ae + up * up) / G
    return Attitude(math.degrees(roll), math.degrees(pitch), 0.0, min(1.0, thrust))


def test_offboard_attitude_setpoints(drone):
    tel, off = drone["telemetry"], drone["offboard"]
    target = (0.3, 0.8, -1.2)
    off.set_attitude(_attitude_from_accel((0.0, 0.0, 0.0)))
    (n, e, d), (vn, ve, vd) = _fly_to(drone, target, lambda a: off.set_attitude(_attitude_from_accel(a)), 8.0)
    assert tel.flight_mode() == FlightMode.OFFBOARD
    assert math.dist((n, e, d), target) < 0.1
    assert math.hypot(vn, ve, vd) < 0.15
    # The commanded attitude is the one flown: a 5 deg roll step.
    off.set_attitude(Attitude(5.0, 0.0, 0.0, HOVER / math.cos(math.radians(5.0))))
    time.sleep(0.6 / SPEED)
    e_ = tel.attitude_euler()
    assert e_.roll_deg == pytest.approx(5.0, abs=0.5) and e_.pitch_deg == pytest.approx(0.0, abs=0.5)
    off.set_attitude(Attitude(0.0, 0.0, 0.0, HOVER))


def test_offboard_velocity_then_position_setpoints(drone):
    tel, off = drone["telemetry"], drone["offboard"]
    (n0, e0, d0), _ = ned(tel)
    off.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))  # 0.5 m/s north for 2 s
    time.sleep(2.0 / SPEED)
    (n, e, d), (vn, ve, vd) = ned(tel)
    assert vn == pytest.approx(0.5, abs=0.08) and abs(ve) < 0.05 and abs(vd) < 0.05
    assert n - n0 == pytest.approx(0.5 * 2.0 - 0.5 * 0.4, abs=0.3)  # minus about 0.4 s of spin-up
    off.set_position_ned(PositionNedYaw(0.0, 0.0, -1.2, 90.0))  # and back, facing east
    assert wait_for(lambda: math.dist(ned(tel)[0], (0.0, 0.0, -1.2)) < 0.05, 10.0 / SPEED)
    assert wait_for(lambda: abs(tel.attitude_euler().yaw_deg - 90.0) < 2.0, 5.0 / SPEED)
    assert tel.flight_mode() == FlightMode.OFFBOARD


def test_land_and_auto_disarm(drone):
    tel, act, off = drone["telemetry"], drone["action"], drone["offboard"]
    off.stop()  # PX4: back to Hold
    assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 3.0)
    (n0, e0, _), _ = ned(tel)
    act.land()
    assert wait_for(lambda: tel.flight_mode() == FlightMode.LAND, 3.0)
    # 1.2 m at 0.7 m/s + land detection + COM_DISARM_LAND 2 s, in run-clock seconds.
    assert wait_for(lambda: not tel.armed(), 8.0 / SPEED)
    assert tel.landed_state() == LandedState.ON_GROUND and not tel.in_air()
    (n, e, d), _ = ned(tel)
    assert math.hypot(n - n0, e - e0) < 0.15 and d == pytest.approx(0.0, abs=0.01)
    assert drone["proc"].poll() is None  # still running, ready for the next flight
