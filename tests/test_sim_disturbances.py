"""Each disturbance gives the steady-state offset predicted by hand under an outer PD loop.

The outer loop is the agent's (kp = kv = 4, no integrator), closed in lockstep at 50 Hz on the true
state; the simulator sees only MAVLink setpoints. Attitude mode has no hover compensation in PX4, so
the offsets are those of a pure PD: a_ss = kp e_ss balances whatever the disturbance does to the
vertical or horizontal force balance.
"""

from __future__ import annotations

import math

import pytest

from sim.config import Disturbance, Model, SimConfig, SimSettings
from sim.physics import GRAVITY_M_S2 as G
from sim.position_control import attitude_from_thrust
from sim.testing import ACCEL_ONLY_YAW, Harness, level_q

HOVER = Model().hover_thrust
MASS = Model().mass_kg
KP = KV = 4.0
TARGET = (0.0, 0.0, 1.5)  # ENU, m
YAW_NED = 0.0
DEFAULTS = SimSettings()


def _pd_accel_enu(h: Harness, target):
    tr = h.ap.truth
    return [KP * (target[i] - tr.position_m[i]) - KV * tr.velocity_m_s[i] for i in range(3)]


def _attitude_pd(h: Harness, target) -> None:
    """Eq. 16 style: thrust vector m (a + g e3) with the MODELLED hover thrust, as the agent does."""
    ax, ay, az = _pd_accel_enu(h, target)
    # ENU -> NED, and the normalised thrust vector (NED, up = -z).
    k = HOVER / G
    q, thrust = attitude_from_thrust(k * ay, k * ax, -k * (az + G), YAW_NED)
    h.client.attitude(q, min(1.0, thrust))


def _accel_pd(h: Harness, target) -> None:
    ax, ay, az = _pd_accel_enu(h, target)
    h.client.accel(ay, ax, -az, YAW_NED, ACCEL_ONLY_YAW)


def _fly(dist: Disturbance, loop=_attitude_pd, seconds=10.0, settings=DEFAULTS, target=TARGET) -> tuple:
    h = Harness(SimConfig(vehicle_id=1, start_yaw_deg=90.0, disturbance=dist, settings=settings,
                          takeoff_altitude_m=TARGET[2]))
    h.arm_and_takeoff(5.0)
    h.client.attitude(level_q(), HOVER)
    h.client.command(176, 1, 6, 0)
    h.run(seconds, 0.02, lambda hh: loop(hh, target))
    assert h.ap.mode_name == "Offboard" and h.ap.commander.armed
    samples = []
    h.run(1.0, 0.02, lambda hh: (loop(hh, target), samples.append(hh.ap.truth.position_m)))
    mean = tuple(sum(s[i] for s in samples) / len(samples) for i in range(3))
    return mean, h


def test_no_disturbance_no_offset():
    (x, y, z), _ = _fly(Disturbance())
    assert (x, y, z) == pytest.approx(TARGET, abs=2e-3)


def test_thrust_scale_offset():
    s = 1.03
    (x, y, z), _ = _fly(Disturbance(thrust_scale=s))
    predicted = G * (1.0 - 1.0 / s) / KP  # 0.0714 m high
    assert z - TARGET[2] == pytest.approx(predicted, rel=0.03)
    assert abs(x) < 2e-3 and abs(y) < 2e-3


def test_mass_scale_offset():
    (_, _, z), _ = _fly(Disturbance(mass_scale=1.1))
    assert z - TARGET[2] == pytest.approx(-0.1 * G / KP, rel=0.03)  # 0.245 m low


def test_wind_force_offset():
    (x, y, _), _ = _fly(Disturbance(wind_force_enu_n=(0.0, 0.5, 0.0)))
    assert y == pytest.approx(0.5 / (MASS * KP), rel=0.03)  # pushed 0.093 m north
    assert abs(x) < 2e-3


def test_wind_through_drag_offset():
    (x, y, _), _ = _fly(Disturbance(wind_enu_m_s=(2.0, 0.0, 0.0)))
    force = Model().drag_xy * 2.0  # 0.8 N downwind on a vehicle at rest
    assert x == pytest.approx(force / (MASS * KP), rel=0.03)  # 0.148 m east
    assert abs(y) < 2e-3


def test_thrust_curve_shape_offset():
    f = 0.3
    (_, _, z), _ = _fly(Disturbance(thrust_curve_factor=f))
    # Four equal commands c with true share f c^2 + (1 - f) c = HOVER; the PD commands c = HOVER (g + a)/g.
    c = (-(1 - f) + math.sqrt((1 - f) ** 2 + 4 * f * HOVER)) / (2 * f)
    a = G * (c / HOVER - 1.0)
    assert z - TARGET[2] == pytest.approx(-a / KP, rel=0.03)


def test_ground_effect_offset_near_the_ground():
    (_, _, z), _ = _fly(Disturbance(ground_effect=True), target=(0.0, 0.0, 0.2))
    radius = Model().rotor_radius_m

    def ratio(height):
        k = radius / (4.0 * max(height, 0.5 * radius))
        return 1.0 / (1.0 - k * k)

    z_pred = 0.2
    for _ in range(100):  # fixed point of z = z_d + g (1 - 1/r(z)) / kp
        z_pred = 0.2 + G * (1.0 - 1.0 / ratio(z_pred)) / KP
    assert z == pytest.approx(z_pred, abs=2e-3)
    assert z_pred - 0.2 > 0.02  # the effect is real at z/R ~ 1.8


def test_accel_mode_without_estimator_uses_mpc_thr_hover():
    settings = SimSettings(hover_thrust_estimator=False, mpc_thr_hover=0.5)
    (_, _, z), _ = _fly(Disturbance(), loop=_accel_pd, settings=settings)
    # PX4 thrust = 0.5 (g + a)/g; hover needs HOVER -> a = g (HOVER / 0.5 - 1), e = -a / kp.
    assert z - TARGET[2] == pytest.approx(-G * (HOVER / 0.5 - 1.0) / KP, rel=0.03)


def test_accel_mode_hover_estimator_absorbs_thrust_scale():
    s = 1.03
    (_, _, z), h = _fly(Disturbance(thrust_scale=s), loop=_accel_pd, seconds=20.0)
    assert h.ap.hte.hover == pytest.approx(HOVER / s, rel=0.01)
    no_hte_offset = G * (1.0 - 1.0 / s) / KP
    assert abs(z - TARGET[2]) < 0.1 * no_hte_offset
