"""Eq. 15-17 and PX4's normalised thrust: closed forms and random round trips."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control import thrust
from agent.control.thrust import G


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_hover_thrust_is_mg_and_level():
    t, phi, theta = thrust.thrust_attitude_from_accel((0.0, 0.0, 0.0), psi=0.7, mass=1.35)
    assert t == pytest.approx(1.35 * G) and phi == 0.0 and theta == 0.0
    assert thrust.normalised_thrust(G, 0.47) == pytest.approx(0.47)


vec = st.floats(-8.0, 8.0)


@settings(max_examples=500, deadline=None)
@given(vec, vec, st.floats(-9.0, 8.0), st.floats(-math.pi, math.pi), st.floats(0.3, 3.0))
def test_eq16_round_trip(ux, uy, uz, psi, mass):
    u = (ux, uy, uz)
    t, phi, theta = thrust.thrust_attitude_from_accel(u, psi, mass)
    u_star = mass * rz(psi).T @ (np.array(u) + [0, 0, G])
    assert ry(theta) @ rx(phi) @ np.array([0, 0, t]) == pytest.approx(u_star, abs=1e-9)
    assert thrust.accel_from_thrust_attitude(t, phi, theta, psi, mass) == pytest.approx(u, abs=1e-9)
    # The quaternion is R = Rz Ry Rx: its body z axis points along u + g e3.
    r = quat_matrix(thrust.quaternion_from_euler(phi, theta, psi))
    assert r == pytest.approx(rz(psi) @ ry(theta) @ rx(phi), abs=1e-12)


def test_eq16_degenerate_u1_u3_zero():
    # Pure sideways specific force: u* = (0, u2, 0): pitch undetermined, roll -+90 deg.
    t, phi, theta = thrust.thrust_attitude_from_accel((0.0, 3.0, -G), psi=0.0)
    assert (t, theta) == (pytest.approx(3.0), 0.0) and phi == pytest.approx(-math.pi / 2)
    # Free fall: no thrust, attitude level.
    assert thrust.thrust_attitude_from_accel((0.0, 0.0, -G), psi=1.0) == (0.0, 0.0, 0.0)


def test_px4_quaternion_check_value():
    # notes/PX4-MAVLINK.md: roll 10, pitch -5, yaw 90 deg -> q = [0.70106, 0.09230, 0.03084, 0.70643].
    q = thrust.quaternion_from_euler(math.radians(10), math.radians(-5), math.radians(90))
    assert q == pytest.approx((0.70106, 0.09230, 0.03084, 0.70643), abs=1e-5)


@settings(max_examples=500, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50), st.floats(0.3, 0.8), st.floats(0.5, 5.0))
def test_eq17_limits_hold(ux, uy, uz, hover, a_z_max):
    t_max = thrust.max_specific_thrust(hover)
    (sx, sy, sz), sat_xy, sat_z = thrust.saturate((ux, uy, uz), t_max, a_z_max)
    a_xy = thrust.a_xy_max(t_max, a_z_max)
    assert abs(sz) <= a_z_max + 1e-12 and math.hypot(sx, sy) <= a_xy + 1e-9
    # Whatever the command, the thrust it needs stays within T_max.
    assert math.sqrt(sx * sx + sy * sy + (G + sz) ** 2) <= t_max + 1e-9
    assert sat_z == (uz > min(a_z_max, t_max - G) or uz < max(-a_z_max, -G + 0.05))
    if math.hypot(ux, uy) > 1e-9 and sat_xy and a_xy > 0:  # direction kept
        assert math.atan2(sy, sx) == pytest.approx(math.atan2(uy, ux), abs=1e-9)


def test_eq17_closed_form_and_caps():
    t_max = thrust.max_specific_thrust(0.5)  # 2 g
    assert thrust.a_xy_max(t_max, 3.0) == pytest.approx(math.sqrt((2 * G) ** 2 - (G + 3.0) ** 2))
    (sx, sy, _), sat, _ = thrust.saturate((3.0, 4.0, 0.0), t_max, 3.0, a_xy_cap=1.5)
    assert sat and math.hypot(sx, sy) == pytest.approx(1.5)
    (sx, sy, _), sat, _ = thrust.saturate((30.0, 0.0, 0.0), t_max, 3.0, tilt_max=math.radians(35))
    assert sx == pytest.approx(math.tan(math.radians(35)) * G)
