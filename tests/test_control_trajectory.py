"""Trajectories: exact derivatives against finite differences; endpoints; the paper's shapes."""

import math

import numpy as np
import pytest

from agent.control import trajectory as tr

TRAJS = [
    tr.Waypoints(((0, 0, 0, 0), (20, 0, 0, 0), (25, 1, 0.5, 0), (30, 1, 0.5, 2))),
    tr.Shuttle((0, 0, 1), (1, 0, 0), 1.5, 20.0, 2),
    tr.Orbit(1.0, 20.0, 0.5, 0.3, duration=40.0),
    tr.Static((1, 2, 3)),
]


@pytest.mark.parametrize("traj", TRAJS, ids=lambda t: type(t).__name__)
def test_derivatives_match_finite_differences(traj):
    h = 1e-5
    for t in np.linspace(0.01, 39.9, 400):
        p0, v0, a0 = traj.at(t)
        pm, vm, _ = traj.at(t - h)
        pp, vp, _ = traj.at(t + h)
        assert np.subtract(pp, pm) / (2 * h) == pytest.approx(v0, abs=1e-5)
        assert np.subtract(vp, vm) / (2 * h) == pytest.approx(a0, abs=1e-4)


def test_min_jerk_rest_to_rest():
    p, v, a = tr.min_jerk(20.0, 20.0, 25.0, (0, 0, 0), (1, 0, 0))
    assert p == (0, 0, 0) and v == (0, 0, 0) and a == (0, 0, 0)
    p, v, a = tr.min_jerk(22.5, 20.0, 25.0, (0, 0, 0), (1, 0, 0))
    assert p[0] == pytest.approx(0.5) and v[0] == pytest.approx(1.875 / 5) and a[0] == pytest.approx(0)
    assert tr.min_jerk(25.0, 20.0, 25.0, (0, 0, 0), (1, 0, 0))[0] == (1.0, 0.0, 0.0)


def test_shuttle_sinusoidal_velocity_then_stop():
    s = tr.Shuttle((0, 0, 1), (1, 0, 0), 1.5, 20.0, 2)
    assert s.at(0.0)[1][0] == pytest.approx(1.5 * 2 * math.pi / 20)  # it starts moving (paper: zero initial v)
    assert s.at(5.0)[0][0] == pytest.approx(1.5) and s.at(15.0)[0][0] == pytest.approx(-1.5)
    p, v, a = s.at(45.0)
    assert p == pytest.approx((0, 0, 1)) and v == (0, 0, 0) and a == (0, 0, 0)  # back at the start, at rest


def test_orbit_radius_and_freeze():
    o = tr.Orbit(1.0, 20.0, 0.0, 0.0, duration=40.0)
    for t in (0.0, 3.0, 11.0):
        assert math.hypot(*o.at(t)[0][:2]) == pytest.approx(1.0)
    assert o.at(5.0)[0] == pytest.approx((0.0, 1.0, 0.0))  # counter-clockwise
    assert o.at(50.0) == (pytest.approx((1.0, 0.0, 0.0)), (0, 0, 0), (0, 0, 0))
