"""The paper's mathematics as pure functions: no I/O, no clock. See each module's docstring for its equations.

- graph: digraph, Laplacian (section 2), spanning trees, Proposition 2.
- stability: Theorem 1, Corollary 1.1 and the exact root check (eq. 7-8, Lemma 1).
- consensus: formation tracking (eq. 11, 12), the leader's PID (eq. 14), goal seeking (eq. 13), anti-windup.
- thrust: thrust + attitude from acceleration (eq. 15, 16), saturation (eq. 17), PX4's normalised thrust.
- trajectory: the centre c(t) and slots delta_i(t) with exact derivatives.
"""
