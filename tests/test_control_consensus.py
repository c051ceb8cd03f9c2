"""Lemma 1, Proposition 1 and the local integrator of eq. 12, on the linear closed loops of section 3."""

import numpy as np
import pytest

from agent.control import consensus, graph
from agent.control import trajectory as tr

EXP2 = graph.Digraph.from_edges([1, 2, 3, 4], [(1, 2, 1.7), (2, 3, 1.7), (3, 4, 1.7), (4, 2, 1.7)])
RING = graph.Digraph.from_edges([1, 2, 3, 4], [(1, 2, 1.0), (2, 3, 1.3), (3, 4, 0.8), (4, 1, 1.1), (2, 4, 0.6)])


def simulate(a_mat, x0, t_end, dt=2e-3, forcing=None):
    """RK4 on x' = A x + b (fine enough that errors are < 1e-8 here)."""
    x = np.array(x0, float)
    b = np.zeros_like(x) if forcing is None else forcing
    f = lambda y: a_mat @ y + b  # noqa: E731
    for _ in range(int(round(t_end / dt))):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def h_third(lap, gamma, zeta):
    """Eq. 6: H = [[0, I, 0], [0, 0, I], [-zeta L, -L, -gamma L]]."""
    n = len(lap)
    z, i = np.zeros((n, n)), np.eye(n)
    return np.block([[z, i, z], [z, z, i], [-zeta * lap, -lap, -gamma * lap]])


def h_second(lap, gamma):
    n = len(lap)
    return np.block([[np.zeros((n, n)), np.eye(n)], [-lap, -gamma * lap]])


def left_null_vector(lap):
    w, v = np.linalg.eig(lap.T)
    r = np.real(v[:, np.argmin(np.abs(w))])
    return r / r.sum()


def test_lemma1_asymptotic_states():
    lap = graph.laplacian(RING)  # strongly connected: r has every entry > 0
    gamma, zeta, n, t = 1.5, 0.2, 4, 120.0
    rng = np.random.default_rng(7)
    th0, a0, b0 = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    x = simulate(h_third(lap, gamma, zeta), np.concatenate([th0, a0, b0]), t)
    r = left_null_vector(lap)
    assert np.all(r > 0)
    ones = np.ones(n)
    assert x[2 * n:] == pytest.approx(ones * (r @ b0), abs=1e-6)
    assert x[n:2 * n] == pytest.approx(ones * (r @ a0 + (r @ b0) * t), abs=1e-5)
    assert x[:n] == pytest.approx(ones * (r @ th0 + (r @ a0) * t + (r @ b0) * t * t / 2), abs=1e-3)


def test_lemma1_fails_when_theorem1_fails():
    lap = graph.laplacian(RING)
    x = simulate(h_third(lap, 1.5, 5.0), np.r_[np.ones(4), np.arange(4.0), np.zeros(4)], 60.0)  # zeta >> zeta_max
    assert np.ptp(x[4:8]) > 1.0  # positions diverge instead of agreeing


def test_proposition1_constant_disturbance():
    lap = graph.laplacian(EXP2)
    n, gamma, zeta, t = 4, 1.1, 0.15, 200.0
    d = np.array([0.0, 0.3, -0.2, 0.1])  # the leader (row of zeros in L) undisturbed
    rng = np.random.default_rng(3)
    x0 = rng.normal(size=3 * n)
    # Second order (eq. 3): consensus on velocity, not on position.
    x2 = simulate(h_second(lap, gamma), x0[: 2 * n], t, forcing=np.r_[np.zeros(n), d])
    assert np.ptp(x2[n:]) < 1e-6 and np.ptp(x2[:n]) > 0.1
    # Third order (eq. 5): consensus on position and velocity, the integral states absorb d.
    x3 = simulate(h_third(lap, gamma, zeta), x0, t, forcing=np.r_[np.zeros(2 * n), d])
    assert np.ptp(x3[2 * n:]) < 1e-6 and np.ptp(x3[n:2 * n]) < 1e-5 and np.ptp(x3[:n]) > 0.1
    # Equal disturbances everywhere: consensus on every variable.
    same = np.full(n, 0.25)
    x3e = simulate(h_third(lap, gamma, zeta), x0, t, forcing=np.r_[np.zeros(2 * n), same])
    assert np.ptp(x3e[:n]) < 1e-3 and np.ptp(x3e[n:2 * n]) < 1e-5
    x2e = simulate(h_second(lap, gamma), x0[: 2 * n], t, forcing=np.r_[np.zeros(n), same])
    assert np.ptp(x2e[:n]) < 1e-5 and np.ptp(x2e[n:]) < 1e-6


def test_local_integrator_equals_eq12_term():
    """s_i = int e_i dt equals sum_j k_ji g~_ij of eq. 12 on the same (time-varying) trajectory."""
    k = {1: 1.7, 4: 0.9}
    slots = {2: tr.Orbit(1.0, 20.0, 0.0, 0.0), 1: tr.Static((0.0, 0.0, 0.0)), 4: tr.Orbit(1.0, 20.0, 0.0, 2.0)}
    dt, s = 0.01, (0.0, 0.0, 0.0)
    g_tilde = {j: np.zeros(3) for j in k}
    for step in range(3000):
        t = step * dt
        p_i = (np.sin(0.3 * t), 0.5 * t, np.cos(t))
        parents = {1: ((0.1 * t, 0.0, 1.0), (0.1, 0.0, 0.0)), 4: ((np.cos(t), np.sin(t), 0.2), (0.0, 0.0, 0.0))}
        terms = []
        for j, (pj, vj) in parents.items():
            d = np.subtract(slots[2].at(t)[0], slots[j].at(t)[0])
            dd = np.subtract(slots[2].at(t)[1], slots[j].at(t)[1])
            terms.append(consensus.ParentTerm(k[j], pj, vj, tuple(d), tuple(dd)))
            g_tilde[j] += (np.subtract(p_i, pj) - d) * dt  # g~_ij = int (p_ij - p_ij^d) dt
        e, _ = consensus.consensus_errors(p_i, (0.0, 0.0, 0.0), terms)
        s = consensus.integrate(s, e, dt)
    eq12 = sum(k[j] * g_tilde[j] for j in k)
    assert np.allclose(s, eq12, atol=1e-9) and np.linalg.norm(eq12) > 1.0


def test_anti_windup_modes():
    e, dt = (1.0, 0.0, -1.0), 0.1
    u_raw = (-5.0, 0.0, 5.0)  # e . u < 0 on both channels: integrating deepens saturation
    assert consensus.integrate((0, 0, 0), e, dt, u_raw=u_raw, sat_xy=True, sat_z=True, mode="none") == (0.1, 0.0, -0.1)
    assert consensus.integrate((0, 0, 0), e, dt, u_raw=u_raw, sat_xy=True, sat_z=True, mode="conditional") == (0, 0, 0)
    # Integration that reduces saturation is allowed.
    assert consensus.integrate((0, 0, 0), e, dt, u_raw=(5.0, 0, -5.0), sat_xy=True, sat_z=True,
                               mode="conditional") == (0.1, 0.0, -0.1)
    assert consensus.integrate((1.95, 0, 0), (1.0, 0, 0), dt, mode="clamp", limit=2.0) == (2.0, 0.0, 0.0)


def test_leader_pid_and_goal_seeking_term_agree():
    kp, kv, ki, gamma, zeta = 4.0, 4.0, 0.3, 1.1, 0.15
    u = consensus.leader_accel((0.0, 0.0, 0.2), (0.5, 0, 0), (0.1, 0, 0), (0.2, 0, 0), kp, kv, ki)
    mu = consensus.goal_seeking_term(0.5, 0.1, 0.2, kp, kv / gamma, ki / zeta, gamma, zeta)
    assert u[0] == pytest.approx(mu) and u[2] == pytest.approx(0.2)
    assert consensus.goal_seeking_term(0.5, 0.1, 0.2, kp, 1, 1, gamma, zeta, k_g=0) == 0.0
