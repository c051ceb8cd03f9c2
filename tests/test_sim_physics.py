"""Simulator physics and flight control against numbers computed by hand (no sockets, no sleeps)."""

from __future__ import annotations

import math

import pytest

from sim.attitude_control import q_from_euler
from sim.config import Disturbance, Model, SimConfig
from sim.frames import q_ned_frd_to_enu_flu
from sim.physics import GRAVITY_M_S2, QuadPlant
from sim.testing import Harness, level_q

MODEL = Model()
HOVER = MODEL.hover_thrust  # m g / (4 kT w_max^2)


def test_default_model_hover_thrust_is_about_0_47():
    assert HOVER == pytest.approx(1.35 * 9.80665 / (4 * 5.84e-6 * 1100**2), rel=1e-12)
    assert 0.46 < HOVER < 0.475
    # Thrust-to-weight about 2.1, hover rotor speed about 753 rad/s.
    assert 1.0 / HOVER == pytest.approx(2.13, abs=0.02)
    assert 1100 * math.sqrt(HOVER) == pytest.approx(753, abs=2)


def _airborne_plant(dist=None, model=MODEL, down_m=-5.0):
    p = QuadPlant(model, dist or Disturbance(), 0.0, 0.0, 0.0, 0.0)
    p.pd = down_m
    p.on_ground = False
    return p


def test_hover_at_modelled_hover_thrust_holds_still():
    p = _airborne_plant()
    w_hover = MODEL.omega_max_rad_s * math.sqrt(HOVER)
    p.w1 = p.w2 = p.w3 = p.w4 = w_hover  # rotors already at speed
    for _ in range(2000):
        p.step(HOVER, HOVER, HOVER, HOVER, 0.001)
    assert abs(p.acc_d) < 1e-9
    assert abs(p.vd) < 1e-9 and abs(p.pd + 5.0) < 1e-9
    assert abs(p.wx) + abs(p.wy) + abs(p.wz) < 1e-12  # balanced yaw torques: CCW pair = CW pair


def test_free_fall_at_g():
    model = Model(drag_xy=1e-9, drag_z=1e-9)  # drag off: pure ballistic
    p = _airborne_plant(model=model, down_m=-20.0)
    for _ in range(1000):
        p.step(0.0, 0.0, 0.0, 0.0, 0.001)
    assert p.vd == pytest.approx(GRAVITY_M_S2 * 1.0, rel=1e-6)
    # Semi-implicit Euler: displacement is g t^2 / 2 plus half a step's worth.
    assert -20.0 + 0.5 * GRAVITY_M_S2 <= p.pd <= -20.0 + 0.5 * GRAVITY_M_S2 * 1.0011


def test_terminal_velocity_from_linear_drag():
    p = _airborne_plant(down_m=-5000.0)
    for _ in range(60000):
        p.step(0.0, 0.0, 0.0, 0.0, 0.001)
    assert p.vd == pytest.approx(MODEL.mass_kg * GRAVITY_M_S2 / MODEL.drag_z, rel=1e-3)


def test_ground_contact_is_a_constraint():
    p = QuadPlant(MODEL, Disturbance(), 1.0, 2.0, 0.0, 0.3)
    for _ in range(500):
        p.step(0.3, 0.3, 0.3, 0.3, 0.001)  # below hover thrust: stays down, no sinking, no bounce
    assert p.on_ground and p.pd == 0.0 and p.vd == 0.0
    assert (p.pn, p.pe) == (1.0, 2.0)


def test_motor_first_order_time_constant():
    p = _airborne_plant()
    for _ in range(30):  # one tau
        p.step(1.0, 1.0, 1.0, 1.0, 0.001)
    assert p.w1 / MODEL.omega_max_rad_s == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)


def test_frame_conversion_of_attitude():
    # Facing north (NED yaw 0) is ENU yaw +90 deg.
    q = q_ned_frd_to_enu_flu((1.0, 0.0, 0.0, 0.0))
    assert q == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)), abs=1e-12)
    # The PX4 check value: roll 10, pitch -5, yaw 90 deg.
    q = q_from_euler(math.radians(10), math.radians(-5), math.radians(90))
    assert q == pytest.approx((0.70106, 0.09230, 0.03084, 0.70643), abs=1e-5)


def _flying(yaw_deg_enu=90.0, **kw) -> Harness:
    h = Harness(SimConfig(vehicle_id=1, start_yaw_deg=yaw_deg_enu, **kw))
    h.arm_and_takeoff()
    h.client.attitude(level_q(), HOVER)
    h.client.command(176, 1, 6, 0)
    return h


@pytest.mark.parametrize(("roll_deg", "pitch_deg", "axis", "sign"), [
    (10.0, 0.0, 0, +1),  # facing north, right wing down -> east (+x ENU)
    (-10.0, 0.0, 0, -1),
    (0.0, 10.0, 1, -1),  # nose up -> backwards, south (-y ENU)
    (0.0, -10.0, 1, +1),
])
def test_ned_frd_signs_of_tilt(roll_deg, pitch_deg, axis, sign):
    h = _flying()
    q = q_from_euler(math.radians(roll_deg), math.radians(pitch_deg), 0.0)
    thrust = HOVER / (math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg)))
    h.run(1.0, 0.02, lambda hh: hh.client.attitude(q, thrust))
    assert h.ap.mode_name == "Offboard"
    v = h.ap.truth.velocity_m_s
    # About g tan(10 deg) = 1.73 m/s^2 for most of a second, minus drag.
    assert sign * v[axis] > 1.0
    assert abs(v[1 - axis]) < 0.05
    assert abs(v[2]) < 0.1


def test_attitude_step_response_is_px4_like():
    h = _flying()
    target = math.radians(10.0)
    q = q_from_euler(target, 0.0, 0.0)
    log = []

    def each(hh):
        hh.client.attitude(q, HOVER / math.cos(target))
        log.append((hh.t, hh.ap.euler()[0]))

    h.run(1.0, 0.005, each)
    t0 = log[0][0]
    t63 = next(t for t, r in log if r >= 0.632 * target) - t0
    peak = max(r for _, r in log)
    # MC_ROLL_P 6.5 -> 0.15 s first-order, plus rate loop and motor lag.
    assert 0.08 <= t63 <= 0.3
    assert peak <= target * 1.1
    assert log[-1][1] == pytest.approx(target, abs=math.radians(0.5))


def test_yaw_step_turns_towards_the_setpoint():
    # Yaw authority is small on this airframe (rotor drag torque 1.6 % of thrust x 1 m): the response is
    # slower and less damped than roll, as on the real vehicle with PX4's default yaw gains.
    h = _flying()
    q = q_from_euler(0.0, 0.0, math.radians(30.0))
    log = []

    def each(hh):
        hh.client.attitude(q, HOVER)
        log.append(math.degrees(hh.ap.euler()[2]))

    h.run(3.0, 0.01, each)
    assert next(i for i, y in enumerate(log) if y >= 0.632 * 30.0) * 0.01 < 0.6
    assert max(log) < 30.0 * 1.25
    assert log[-1] == pytest.approx(30.0, abs=1.0)


def test_allocator_desaturates_by_reducing_thrust_first():
    from sim.rate_control import PITCH, ROLL, allocate_desaturated

    out = allocate_desaturated(0.95, 0.2, 0.0, 0.0)
    assert all(0.0 <= o <= 1.0 for o in out)
    # Roll fully delivered, collective reduced to make room (airmode off: thrust gives way first).
    assert sum(o * r for o, r in zip(out, ROLL, strict=True)) / 2.0 == pytest.approx(0.2, abs=1e-9)
    assert sum(out) / 4.0 < 0.95
    assert sum(o * p for o, p in zip(out, PITCH, strict=True)) == pytest.approx(0.0, abs=1e-9)


def test_garbage_bytes_never_stop_the_vehicle():
    h = _flying()
    import random

    rng = random.Random(7)
    for _ in range(50):
        h.client.transport.send(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    h.run(0.5, 0.02, lambda hh: hh.client.attitude(level_q(), HOVER))
    assert h.ap.mode_name == "Offboard" and h.ap.truth.armed
    assert abs(h.ap.truth.velocity_m_s[2]) < 0.1
