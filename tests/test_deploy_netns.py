"""Multi-host deployment in Linux network namespaces: 4 vehicle namespaces (agent + formation-sim each), a
router namespace and an operator (ground) namespace on issue 7's lab switch (tests/netns.py), 10.88.0.0/24
existing only inside them. Two topologies fly the same formation:

- infrastructure: every agent and the operator are Zenoh *clients* of `formation router` in its own
  namespace; the router is killed for 3 s and restarted -> the clients redial, the followers (degraded to
  Hold while their parents were unreachable) rejoin and the formation error falls back under the bound.
- peer: multicast scouting on each namespace's eth0, no router at all; killing one vehicle's agent leaves
  the others flying (a vehicle with a second parent keeps it): no single process is needed by the others.

Built on tests/netns.py (issue 7's harness: NetLab, ProcFleet, the ground bridge); this file only adds the
router namespace, its own subnet and the two topologies' Zenoh configs. Namespaces are removed, and every
process killed, in finalizers whatever happens.
"""

from __future__ import annotations

import json
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.netns import NetLab, ProcFleet, netns_unavailable

pytestmark = pytest.mark.skipif(netns_unavailable() is not None, reason=str(netns_unavailable()))

SUBNET = "10.88.0"  # /24 on our own bridge, only inside our namespaces (issue 7's lab uses 10.77.0)
FORMATION_OK_M = 0.15
LEASE_MS = 1000

SCEN = """
name = "deploy-netns"
fleet = "{fleet}"
duration = 600.0
takeoff_altitude = 1.0
[control]
k = 1.4
gamma = 1.2
zeta = 0.0
rate_hz = 50
[comms]
lost_after = 0.5
[formation]
centre = {{ type = "static", position = [0, 0, 1] }}
[[vehicles]]
id = 1
role = "leader"
slot = [0.0, 0.0, 0.0]
start = [0.0, 0.0, 0.0]
[[vehicles]]
id = 2
slot = [1.0, 0.0, 0.0]
start = [1.0, 0.0, 0.0]
[[vehicles]]
id = 3
slot = [0.0, 1.0, 0.0]
start = [0.0, 1.0, 0.0]
origin = [0.0, 1.0, 0.0]
[[vehicles]]
id = 4
slot = [1.0, 1.0, 0.0]
start = [1.0, 1.0, 0.0]
origin = [1.0, 1.0, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 1
to = 3
[[edges]]
from = 2
to = 4
[[edges]]
from = 3
to = 4
"""


class DeployLab(NetLab):
    """issue 7's NetLab plus a router namespace, on 10.88.0.0/24, with per-topology Zenoh configs."""

    ROUTER = "r"

    def __init__(self, vehicle_ids, topology: str):
        self.topology = topology
        super().__init__(vehicle_ids, prefix=f"zfd{uuid.uuid4().hex[:6]}")

    def _build(self) -> None:
        from tests.netns import _run

        self.members.append(self.ROUTER)
        super()._build()
        for m in self.members:  # a namespace without a default route has none for multicast scouting either
            _run("ip", "-n", self.ns(m), "route", "add", "224.0.0.0/4", "dev", "eth0")

    def ns(self, member) -> str:
        return f"{self.prefix}-r" if member == self.ROUTER else super().ns(member)

    def addr(self, member) -> str:
        if member == self.GROUND:
            return f"{SUBNET}.2"
        if member == self.ROUTER:
            return f"{SUBNET}.3"
        return f"{SUBNET}.{10 + int(member)}"

    def router_endpoint(self) -> str:
        return f"tcp/{self.addr(self.ROUTER)}:7447"

    def zenoh_file(self, member, path: Path, role: str = "") -> Path:
        tx = {"lease": LEASE_MS, "keep_alive": 4}
        if self.topology == "client":
            cfg = {"mode": "client", "listen": {"endpoints": []},
                   "connect": {"endpoints": [self.router_endpoint()],
                               "retry": {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}},
                   "scouting": {"multicast": {"enabled": False}},
                   "transport": {"link": {"tx": tx}, "shared_memory": {"enabled": False}}}  # as deploy/*.json5
        else:  # peer: discover each other by multicast on the namespace's own interface only
            cfg = {"mode": "peer", "listen": {"endpoints": [f"tcp/{self.addr(member)}:7447"]},
                   "connect": {"endpoints": []},
                   "scouting": {"multicast": {"enabled": True, "interface": "eth0"}, "gossip": {"enabled": True}},
                   "transport": {"link": {"tx": tx}, "shared_memory": {"enabled": False}}}
        path.write_text(json.dumps(cfg, indent=1))
        return path


def _fleet_name() -> str:
    return f"d{uuid.uuid4().hex[:8]}"


@pytest.fixture
def deploy(tmp_path):
    made: list = []

    def make(topology: str):
        lab = DeployLab([1, 2, 3, 4], topology)
        made.append(lab)
        fleet = ProcFleet(SCEN.format(fleet=_fleet_name()), tmp_path, speed=1.0, lab=lab, recorder=False)
        made.append(fleet)
        return lab, fleet

    yield make
    errors = []
    for x in reversed(made):  # the fleet first (its processes), then the namespaces
        try:
            x.close()
        except Exception as exc:  # keep closing the rest; report at the end
            errors.append(exc)
    if errors:
        raise errors[0]


def _start_router(fleet: ProcFleet, lab: DeployLab):
    child = fleet.spawn("router", [sys.executable, "-m", "launcher.cli", "router", "--listen", lab.router_endpoint(),
                                   "--lease-ms", str(LEASE_MS)], lab.ROUTER)
    fleet.wait_log_line("router", "router ready", 30.0)
    return child


def _fly_into_formation(fleet: ProcFleet):
    from launcher.sequence import Sequencer

    seq = Sequencer(fleet.sc, fleet)
    seq.wait_until("every agent ready", lambda s: all(s.get(i, {}).get("ready") for i in fleet.sc.ids), 60.0)
    seq.command("takeoff")
    seq.wait_until("every vehicle READY", seq.all_in(fleet.sc.ids, "READY"), 45.0)
    seq.command("start", start_t=fleet.now() + 1.0)
    fleet.wait("formation", lambda st, sa: all(st.get(i, {}).get("phase") == "FORMATION" for i in fleet.sc.ids)
               and (fleet.formation_error(sa) or 1e9) < FORMATION_OK_M, 40.0)
    return seq


def _offsets(statuses) -> list[float]:
    out = []
    for st in statuses.values():
        out += [v for v in (st.get("clock") or {}).get("offset_ms", {}).values() if v is not None]
    return out


@pytest.mark.slow
def test_infrastructure_mode_survives_a_router_restart(deploy):
    lab, fleet = deploy("client")
    _start_router(fleet, lab)
    fleet.start()
    _fly_into_formation(fleet)
    statuses, _ = fleet.snapshot()
    offs = _offsets(statuses)
    assert len(offs) == 4 and max(abs(x) for x in offs) < 5.0, offs  # one host clock: offsets ~0 across netns
    print(f"clock offsets across namespaces (ms): {offs}")

    t_kill = fleet.kill("router")
    run_kill = fleet.now()
    time.sleep(3.0)
    # The router really was the only path: nothing reached the operator while it was gone.
    statuses, _ = fleet.snapshot()
    late = {i: round(st["t"] - run_kill, 3) for i, st in statuses.items()}
    assert max(late.values()) < 0.6, late
    _start_router(fleet, lab)
    t_up = time.time()
    run_up = fleet.now()
    fleet.wait("fresh statuses from every agent after the restart",
               lambda st, sa: all(st.get(i, {}).get("t", 0.0) > run_up for i in fleet.sc.ids), 20.0)
    t_reconnect = time.time()
    degraded_seen = {i: st.get("degraded") for i, st in fleet.snapshot()[0].items()}
    fleet.wait("formation recovered",
               lambda st, sa: all(st.get(i, {}).get("phase") == "FORMATION" and st[i].get("degraded") is None
                                  and st[i].get("mode") == "OFFBOARD" for i in fleet.sc.ids)
               and all(sa.get(i, {}).get("t", 0.0) > run_up for i in fleet.sc.ids)
               and (fleet.formation_error(sa) or 1e9) < FORMATION_OK_M, 30.0)
    t_recovered = time.time()
    print(f"router down {t_up - t_kill:.2f} s; reconnect {t_reconnect - t_up:.2f} s after restart; "
          f"formation < {FORMATION_OK_M} m {t_recovered - t_up:.2f} s after restart; first statuses {degraded_seen}")
    statuses, _ = fleet.snapshot()
    for i in (2, 3, 4):  # the same agent processes, their parents all back, no failsafe
        assert statuses[i]["failsafe"] is None and statuses[i]["comms"]["parents"]["lost"] == 0, statuses[i]
    assert not fleet.problems()


@pytest.mark.slow
def test_peer_mode_needs_no_single_process(deploy):
    lab, fleet = deploy("peer")
    fleet.start()
    _fly_into_formation(fleet)
    fleet.kill("agent-2")  # vehicle 4 keeps its other parent (3); 1 and 3 do not need 2 at all
    t_kill = fleet.now()
    snap = fleet.wait("the others still flying, 2 s after the kill",
                      lambda st, sa: fleet.now() > t_kill + 2.0
                      and all(sa.get(i, {}).get("t", 0.0) > t_kill + 1.5 for i in (1, 3, 4)), 20.0)
    st, sa = snap
    for i in (3, 4):
        assert st[i]["phase"] == "FORMATION" and st[i]["degraded"] is None, st[i]
    assert st[4]["comms"]["parents"]["ok"] == 1 and st[4]["comms"]["parents"]["lost"] == 1, st[4]["comms"]
    err = fleet.formation_error(sa, ids=(1, 3, 4))
    assert err is not None and err < FORMATION_OK_M, err
    assert fleet.sc.vehicle(3).origin != fleet.sc.vehicle(1).origin  # different local frames, same formation
