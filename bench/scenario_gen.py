"""Formation scenarios generated for N vehicles (benchmarks): a leader and N - 1 followers on a grid.

Digraph: follower i takes its parents from lower ids (i - 1, i - 2 and i // 2: 1-3 parents each), so L is
lower-triangular with real eigenvalues and Theorem 1 holds for the chosen gains; vehicle 1 is a real
leader (eq. 14) holding the centre, or a virtual leader when `virtual` is set (no simulator for it).
"""

from __future__ import annotations

import math

import tomli_w


def parents_of(i: int) -> list[int]:
    return sorted({p for p in (i - 1, i - 2, i // 2) if p >= 1})


def scenario(n: int, rate_hz: float = 50.0, duration_s: float = 30.0, virtual: bool = False, fleet: str = "bench",
             spacing_m: float = 1.5, comms: dict | None = None, network: dict | None = None) -> dict:
    """comms, network: the scenario's `[comms]` and `[network]` keys (e.g. {"state_intake": "tick"}); None leaves
    the defaults."""
    cols = max(1, math.ceil(math.sqrt(n)))
    vehicles, edges = [], []
    for i in range(1, n + 1):
        r, c = divmod(i - 1, cols)
        slot = [c * spacing_m - (cols - 1) * spacing_m / 2, r * spacing_m, 1.0]
        v = {"id": i, "role": "follower", "slot": slot, "start": [slot[0] + 0.3, slot[1] - 0.2, 0.0]}
        if i == 1:
            v = {"id": 1, "role": "virtual"} if virtual else {"id": 1, "role": "leader",
                                                              "start": [slot[0], slot[1], 0.0], "slot": slot}
        vehicles.append(v)
        if i > 1:
            edges += [{"from": p, "to": i} for p in parents_of(i)]
    out = {
        "name": f"bench-{n}", "fleet": fleet, "duration": duration_s, "takeoff_altitude": 1.0,
        "control": {"k": 1.0, "gamma": 1.5, "zeta": 0.1, "rate_hz": rate_hz},
        "leader": {"kp": 4.0, "kv": 4.0, "ki": 0.2},
        "formation": {"centre": {"type": "static", "position": [0.0, 0.0, 0.0]}},
        "vehicles": vehicles, "edges": edges,
    }
    if comms:
        out["comms"] = dict(comms)
    if network:
        out["network"] = dict(network)
    return out


def write(path, n: int, **kw) -> None:
    with open(path, "wb") as f:
        tomli_w.dump(scenario(n, **kw), f)
