"""Theorem 1 / Corollary 1.1 against the exact roots of g_i (eq. 8), and the graph helpers of section 2."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control import graph, stability


def random_digraph(rng, n_max=8, p_edge=0.3):
    n = int(rng.integers(2, n_max + 1))
    edges = [(a, b, float(rng.uniform(0.05, 5.0))) for a in range(n) for b in range(n)
             if a != b and rng.random() < p_edge]
    return graph.Digraph.from_edges(range(n), edges)


def too_close(ev, gamma, zeta):
    """Skip the measure-zero boundary where floating point decides either way."""
    gmin = stability.gamma_min(ev)
    if gmin is not None and abs(gamma - gmin) < 1e-6:
        return True
    zmax = stability.zeta_max(ev, gamma)
    return zeta is not None and zmax is not None and abs(zeta - zmax) < 1e-6


def test_paper_experiments_bounds():
    exp1 = graph.Digraph.from_edges([1, 2, 3, 4, 5], [(1, 2, 1.4), (2, 3, 1.4), (3, 4, 1.4), (4, 5, 1.4), (5, 2, 1.4)])
    ev = graph.laplacian_eigenvalues(exp1)
    assert np.count_nonzero(np.abs(ev.imag) > 1e-6) == 2  # Fig. 3a: L has complex eigenvalues
    v = stability.theorem_1(ev, 1.2, 0.15)
    assert v.converges
    assert v.gamma_min == pytest.approx(0.459, abs=1e-3) and v.zeta_max == pytest.approx(0.304, abs=1e-3)
    exp2 = graph.Digraph.from_edges([1, 2, 3, 4], [(1, 2, 1.7), (2, 3, 1.7), (3, 4, 1.7), (4, 2, 1.7)])
    v2 = stability.theorem_1(graph.laplacian_eigenvalues(exp2), 1.1, 0.15)
    assert v2.converges
    assert v2.gamma_min == pytest.approx(0.206, abs=1e-3) and v2.zeta_max == pytest.approx(0.458, abs=1e-3)


def test_theorem1_agrees_with_exact_roots_on_3000_random_digraphs():
    rng = np.random.default_rng(20261213)
    checked = no_tree = converging = 0
    while checked < 3000:
        g = random_digraph(rng)
        ev = graph.laplacian_eigenvalues(g)
        gamma, zeta = float(rng.uniform(0.01, 3.0)), float(rng.uniform(0.001, 3.0))
        if too_close(ev, gamma, zeta):
            continue
        t1 = stability.theorem_1(ev, gamma, zeta)
        c11 = stability.corollary_1_1(ev, gamma)
        assert t1.converges == stability.exact_check(ev, gamma, zeta), (g, gamma, zeta)
        assert c11.converges == stability.exact_check(ev, gamma, None), (g, gamma)
        if not graph.has_spanning_tree(g):
            no_tree += 1
            assert not t1.converges and not c11.converges
            assert "spanning tree" in t1.reason
        converging += t1.converges
        checked += 1
    # Both outcomes and the no-spanning-tree case are well represented.
    assert no_tree > 300 and 300 < converging < 2700


@settings(max_examples=300, deadline=None)
@given(st.integers(2, 7), st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6), st.floats(0.05, 5.0)),
                                   min_size=1, max_size=20),
       st.floats(0.01, 3.0), st.floats(0.001, 3.0))
def test_theorem1_agrees_with_exact_roots_hypothesis(n, raw_edges, gamma, zeta):
    edges = {(a % n, b % n): k for a, b, k in raw_edges if a % n != b % n}
    g = graph.Digraph.from_edges(range(n), [(a, b, k) for (a, b), k in edges.items()])
    ev = graph.laplacian_eigenvalues(g)
    if too_close(ev, gamma, zeta):
        return
    assert stability.theorem_1(ev, gamma, zeta).converges == stability.exact_check(ev, gamma, zeta)
    assert stability.corollary_1_1(ev, gamma).converges == stability.exact_check(ev, gamma, None)


def test_laplacian_convention_and_spanning_tree():
    g = graph.Digraph.from_edges([1, 2, 3], [(1, 2, 2.0), (2, 3, 0.5)])
    lap = graph.laplacian(g)
    # a_ij = k_ji: row of vehicle 2 holds the weight of edge 1 -> 2.
    assert lap.tolist() == [[0.0, 0.0, 0.0], [-2.0, 2.0, 0.0], [0.0, -0.5, 0.5]]
    assert np.allclose(lap.sum(axis=1), 0.0)
    assert graph.spanning_tree_roots(g) == [1] and graph.reaches_all(g, 1) and not graph.reaches_all(g, 2)
    split = graph.Digraph.from_edges([1, 2, 3], [(1, 2, 1.0)])
    assert graph.spanning_tree_roots(split) == [] and stability.zero_count(graph.laplacian_eigenvalues(split)) == 2
    ring = graph.Digraph.from_edges([1, 2, 3], [(1, 2, 1.0), (2, 3, 1.0), (3, 1, 1.0)])
    assert graph.spanning_tree_roots(ring) == [1, 2, 3]


def test_bounds_closed_form_for_real_eigenvalues():
    # A chain has real eigenvalues (xi = 1): any gamma > 0 works and zeta_max = min w * gamma.
    chain = graph.Digraph.from_edges([1, 2, 3], [(1, 2, 2.0), (2, 3, 0.5)])
    ev = graph.laplacian_eigenvalues(chain)
    assert stability.gamma_min(ev) == pytest.approx(0.0)
    assert stability.zeta_max(ev, 1.0) == pytest.approx(0.5)
    assert stability.theorem_1(ev, 1.0, 0.49).converges and not stability.theorem_1(ev, 1.0, 0.51).converges
    assert not stability.theorem_1(ev, 1.0, 0.0).converges  # zeta must be > 0
