"""The interaction digraph of section 2: nodes, weighted edges, Laplacian, spanning trees.

Convention (paper, section 2): an edge j -> i with weight k_ji > 0 means "i uses j's state" (j is a
parent of i, j is in N_i). The adjacency matrix is A = [a_ij] with a_ij = k_ji, and the Laplacian
L = diag(A 1) - A, so every row sums to zero and L 1 = 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Digraph:
    """A weighted digraph. `nodes` fixes the row/column order of every matrix built from it."""

    nodes: tuple[int, ...]
    edges: tuple[tuple[int, int, float], ...]  # (from j, to i, k_ji)

    @classmethod
    def from_edges(cls, nodes: Iterable[int], edges: Iterable[tuple[int, int, float]]) -> Digraph:
        nodes = tuple(nodes)
        known = set(nodes)
        out = []
        for j, i, k in edges:
            if j not in known or i not in known:
                raise ValueError(f"edge {j} -> {i} names a node that is not in the graph")
            if not k > 0:
                raise ValueError(f"edge {j} -> {i}: weight must be > 0, got {k}")
            out.append((j, i, float(k)))
        return cls(nodes, tuple(out))

    def parents(self, i: int) -> tuple[tuple[int, float], ...]:
        """N_i with weights: ((j, k_ji), ...)."""
        return tuple((j, k) for j, c, k in self.edges if c == i)

    def children(self, j: int) -> tuple[int, ...]:
        return tuple(c for p, c, _ in self.edges if p == j)


def adjacency(g: Digraph) -> np.ndarray:
    """A_D = [a_ij], a_ij = k_ji (section 2). Rows and columns in `g.nodes` order."""
    index = {n: r for r, n in enumerate(g.nodes)}
    a = np.zeros((len(g.nodes), len(g.nodes)))
    for j, i, k in g.edges:
        a[index[i], index[j]] += k
    return a


def laplacian(g: Digraph) -> np.ndarray:
    """L = [l_ij]: l_ij = -a_ij (i != j), l_ii = sum_j a_ij (section 2). Null row sums: L 1 = 0."""
    a = adjacency(g)
    return np.diag(a.sum(axis=1)) - a


def reachable_from(g: Digraph, root: int) -> set[int]:
    """Nodes with a directed path from `root` (including root itself)."""
    seen = {root}
    stack = [root]
    while stack:
        j = stack.pop()
        for c in g.children(j):
            if c not in seen:
                seen.add(c)
                stack.append(c)
    return seen


def spanning_tree_roots(g: Digraph) -> list[int]:
    """Nodes that have a directed path to every other node. Non-empty <=> a directed spanning tree exists."""
    everyone = set(g.nodes)
    return [n for n in g.nodes if reachable_from(g, n) == everyone]


def has_spanning_tree(g: Digraph) -> bool:
    return bool(spanning_tree_roots(g))


def reaches_all(g: Digraph, leader: int) -> bool:
    """Proposition 2: the vehicle with the goal-seeking term must have a directed path to all others."""
    return reachable_from(g, leader) == set(g.nodes)


def laplacian_eigenvalues(g: Digraph) -> np.ndarray:
    """Eigenvalues eta_i of L (complex), sorted by real part then imaginary part."""
    ev = np.linalg.eigvals(laplacian(g)) if g.nodes else np.zeros(0, complex)
    return np.array(sorted(ev, key=lambda z: (round(z.real, 12), round(z.imag, 12))), dtype=complex)


def nonzero(eigenvalues: Sequence[complex], tol: float = 1e-9) -> list[complex]:
    return [complex(e) for e in eigenvalues if abs(e) > tol]
