"""`formation check`: the graph and gain analysis of a scenario (section 2, Theorem 1, Corollary 1.1, Prop. 2)."""

from __future__ import annotations

import json

from agent.control import graph, stability
from agent.scenario import Scenario


def leader_pid_stable(kp: float, kv: float, ki: float) -> bool:
    """Eq. 14 on a double integrator: s^3 + kv s^2 + kp s + ki is Hurwitz iff kp, kv > 0, ki >= 0, kv kp > ki."""
    return kp > 0 and kv > 0 and ki >= 0 and kv * kp > ki


def analyse(sc: Scenario) -> dict:
    """The JSON object of `formation check --json` (issue 2's exact shape)."""
    g = graph.Digraph.from_edges(sc.ids, ((e.parent, e.child, e.k) for e in sc.edges))
    ev = graph.laplacian_eigenvalues(g)
    roots = graph.spanning_tree_roots(g)
    heads = [v for v in sc.vehicles if v.role in ("virtual", "leader")]
    leader_ok = bool(heads) and graph.reaches_all(g, heads[0].id)
    gamma, zeta = sc.control.gamma, sc.control.zeta
    second = stability.corollary_1_1(ev, gamma)
    third = stability.theorem_1(ev, gamma, zeta)
    configured = third.converges if zeta > 0 else second.converges
    if any(v.role == "leader" for v in sc.vehicles):
        configured = configured and leader_pid_stable(sc.leader.kp, sc.leader.kv, sc.leader.ki)
    return {
        "spanning_tree": bool(roots),
        "roots": roots,
        "leader_reaches_all": leader_ok,
        "eigenvalues": [[_clean(e.real), _clean(e.imag)] for e in ev],
        "second_order": {"converges": second.converges, "gamma_min": second.gamma_min},
        "third_order": {"converges": third.converges, "gamma_min": third.gamma_min, "zeta_max": third.zeta_max},
        "configured": {"gamma": gamma, "zeta": zeta, "converges": bool(configured and leader_ok)},
    }


def _clean(x: float) -> float:
    return 0.0 if abs(x) < 1e-12 else float(x)


def explain(sc: Scenario, result: dict) -> list[str]:
    """Reasons the configured gains fail, one line each (empty when they converge)."""
    out = []
    if not result["spanning_tree"]:
        out.append("the digraph has no directed spanning tree: no vehicle reaches all others")
    if not result["leader_reaches_all"]:
        heads = [v.id for v in sc.vehicles if v.role in ("virtual", "leader")]
        out.append("no leader or virtual leader" if not heads
                   else f"the leader {heads[0]} has no directed path to every vehicle (Proposition 2)")
    third, second = result["third_order"], result["second_order"]
    if result["spanning_tree"]:
        if sc.control.zeta > 0 and not third["converges"]:
            if not sc.control.gamma > third["gamma_min"]:
                out.append(f"gamma {sc.control.gamma:g} <= gamma_min {third['gamma_min']:.4g} (Theorem 1)")
            else:
                out.append(f"zeta {sc.control.zeta:g} >= zeta_max {third['zeta_max']:.4g} (Theorem 1)")
        if sc.control.zeta == 0 and not second["converges"]:
            out.append(f"gamma {sc.control.gamma:g} <= gamma_min {second['gamma_min']:.4g} (Corollary 1.1)")
    if any(v.role == "leader" for v in sc.vehicles) and not leader_pid_stable(sc.leader.kp, sc.leader.kv,
                                                                               sc.leader.ki):
        out.append(f"leader PID (eq. 14) unstable: needs kv kp > ki ({sc.leader.kv:g} x {sc.leader.kp:g} "
                   f"<= {sc.leader.ki:g})")
    return out


def render(sc: Scenario, result: dict) -> str:
    """The human table of `formation check`."""
    def f(x):
        return "-" if x is None else f"{x:.4f}"

    lines = [f"scenario   {sc.name}  ({sc.path})",
             f"vehicles   {len(sc.vehicles)}  edges {len(sc.edges)}",
             f"spanning tree   {'yes' if result['spanning_tree'] else 'NO'}  roots {result['roots']}",
             f"leader reaches all (Prop. 2)   {'yes' if result['leader_reaches_all'] else 'NO'}",
             "eigenvalues of L   " + "  ".join(
                 f"{re:.4f}{'+' if im >= 0 else '-'}{abs(im):.4f}j" for re, im in result["eigenvalues"]),
             "",
             f"{'protocol':<28}{'gamma_min':>10}{'zeta_max':>10}{'verdict':>16}",
             f"{'second order (Cor. 1.1)':<28}{f(result['second_order']['gamma_min']):>10}{'-':>10}"
             f"{'converges' if result['second_order']['converges'] else 'DOES NOT':>16}",
             f"{'third order (Theorem 1)':<28}{f(result['third_order']['gamma_min']):>10}"
             f"{f(result['third_order']['zeta_max']):>10}"
             f"{'converges' if result['third_order']['converges'] else 'DOES NOT':>16}",
             "",
             f"configured gamma {sc.control.gamma:g}  zeta {sc.control.zeta:g}: "
             + ("converges" if result["configured"]["converges"] else "DOES NOT CONVERGE")]
    lines += [f"  - {r}" for r in explain(sc, result)]
    return "\n".join(lines)


def to_json(result: dict) -> str:
    return json.dumps(result, indent=2)
