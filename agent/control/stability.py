"""Convergence conditions of section 3.3: Theorem 1 (third order, eq. 5) and Corollary 1.1 (second order, eq. 3).

For each non-zero eigenvalue eta_i of L, w_i = |eta_i| (natural frequency) and xi_i = Re(eta_i) / w_i
(damping). A digraph Laplacian has Re(eta) >= 0 with equality only at eta = 0 (Gershgorin), so xi_i in (0, 1].

Two independent judges are provided and must agree (tests prove it on thousands of random digraphs):
- the closed-form bounds of Theorem 1 / Corollary 1.1 (`gamma_min`, `zeta_max`, `theorem_1`, `corollary_1_1`);
- the exact check: the roots of g_i(lambda) = lambda^3 + (gamma lambda^2 + lambda + zeta) eta_i (eq. 8), resp.
  lambda^2 + (gamma lambda + 1) eta_i for the second order, all in the open left half plane, and exactly one
  zero eigenvalue of L (Lemma 1: exactly three null eigenvalues of H).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

ZERO_TOL = 1e-7  # |eta| below this is the null eigenvalue (L's zero eigenvalue is semisimple)


@dataclass(frozen=True)
class Verdict:
    converges: bool
    gamma_min: float | None  # s; None when no bound applies (no non-zero eigenvalue, or no spanning tree)
    zeta_max: float | None  # 1/s; None for the second order, or without a spanning tree
    reason: str  # one line for the user


def _modes(eigenvalues: Sequence[complex]) -> list[tuple[float, float]]:
    """(w_i, xi_i) of the non-zero eigenvalues."""
    out = []
    for e in eigenvalues:
        e = complex(e)
        w = abs(e)
        if w > ZERO_TOL:
            out.append((w, max(min(e.real / w, 1.0), 1e-300)))
    return out


def zero_count(eigenvalues: Sequence[complex], tol: float = ZERO_TOL) -> int:
    return sum(1 for e in eigenvalues if abs(e) <= tol)


def mode_bound(w: float, xi: float) -> float:
    """sqrt((1 - xi^2) / (xi w)): the damping each mode needs (Theorem 1, first condition)."""
    return math.sqrt(max(1.0 - xi * xi, 0.0) / (xi * w))


def gamma_min(eigenvalues: Sequence[complex]) -> float | None:
    """Theorem 1 / Corollary 1.1: gamma must exceed max over eta_i != 0 of sqrt((1 - xi_i^2)/(xi_i w_i))."""
    modes = _modes(eigenvalues)
    return max(mode_bound(w, xi) for w, xi in modes) if modes else None


def zeta_max(eigenvalues: Sequence[complex], gamma: float) -> float | None:
    """Theorem 1: zeta must stay below min over eta_i != 0 of (w_i/xi_i)(gamma - sqrt((1 - xi_i^2)/(xi_i w_i)))."""
    modes = _modes(eigenvalues)
    return min((w / xi) * (gamma - mode_bound(w, xi)) for w, xi in modes) if modes else None


def corollary_1_1(eigenvalues: Sequence[complex], gamma: float) -> Verdict:
    """Second-order protocol (eq. 3 / 11): converges iff spanning tree and gamma > gamma_min."""
    zeros = zero_count(eigenvalues)
    if zeros != 1:
        return Verdict(False, None, None, f"no directed spanning tree (L has {zeros} zero eigenvalues)")
    gmin = gamma_min(eigenvalues)
    if gmin is None:
        return Verdict(True, None, None, "single vehicle")
    ok = gamma > gmin
    return Verdict(ok, gmin, None, f"gamma {gamma:g} {'>' if ok else '<='} gamma_min {gmin:.4g}")


def theorem_1(eigenvalues: Sequence[complex], gamma: float, zeta: float) -> Verdict:
    """Third-order protocol (eq. 5 / 12): converges iff spanning tree, zeta > 0, gamma > gamma_min, zeta < zeta_max."""
    zeros = zero_count(eigenvalues)
    if zeros != 1:
        return Verdict(False, None, None, f"no directed spanning tree (L has {zeros} zero eigenvalues)")
    gmin = gamma_min(eigenvalues)
    zmax = zeta_max(eigenvalues, gamma)
    if gmin is None:
        return Verdict(zeta > 0, None, None, "single vehicle")
    if not zeta > 0:
        return Verdict(False, gmin, zmax, "zeta must be > 0 for the third-order protocol")
    if not gamma > gmin:
        return Verdict(False, gmin, zmax, f"gamma {gamma:g} <= gamma_min {gmin:.4g}")
    if not zeta < zmax:
        return Verdict(False, gmin, zmax, f"zeta {zeta:g} >= zeta_max {zmax:.4g}")
    return Verdict(True, gmin, zmax, f"gamma {gamma:g} > {gmin:.4g} and zeta {zeta:g} < {zmax:.4g}")


def characteristic_roots(eta: complex, gamma: float, zeta: float | None) -> np.ndarray:
    """Roots of g_i (eq. 8): lambda^3 + (gamma lambda^2 + lambda + zeta) eta, or lambda^2 + (gamma lambda + 1) eta."""
    if zeta is None:
        return np.roots([1.0, gamma * eta, eta])
    return np.roots([1.0, gamma * eta, eta, zeta * eta])


def exact_check(eigenvalues: Sequence[complex], gamma: float, zeta: float | None) -> bool:
    """Lemma 1 decided directly: one zero eigenvalue of L and every other mode's roots strictly stable.

    zeta None = the second-order protocol; zeta = 0 in the third order gives a root at 0 and fails.
    """
    if zero_count(eigenvalues) != 1:
        return False
    for e in eigenvalues:
        if abs(e) > ZERO_TOL and np.max(characteristic_roots(complex(e), gamma, zeta).real) >= 0.0:
            return False
    return True
