"""Multi-host emulation: every vehicle (agent + sim) in its own network namespace, the recorder and the operator in
a ground namespace, Zenoh across veth links to a bridge (10.77.0.0/24, inside the namespaces only), tc netem
5 % loss and 20 +- 10 ms delay on every link. A 5-agent formation (virtual leader + 4 vehicles) converges, then
one vehicle is cut off for 3 s and healed; it and its child rejoin and the formation recovers."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from tests.netns import NetLab, ProcFleet, netns_unavailable
from tests.test_faults_processes import fly_to_formation

SPEED = 2.0
IMPAIR = (0.05, 0.020, 0.010)  # netem "loss 5% delay 20ms 10ms": loss, delay s, jitter s
PARTITION_S = 3.0  # wall seconds: the network's own time

# exp1's graph (a cycle through 2-5 fed by the virtual leader), starts 0.3-0.5 m off the slots.
SQUARE = """
name = "netns-square"
fleet = "{fleet}"
duration = 300.0
[control]
k = 1.4
gamma = 1.2
zeta = 0.15
[limits]
a_xy_max = 1.5
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [0.75, 0.75, 1.0]
start = [1.1, 0.6, 0.0]
[[vehicles]]
id = 3
slot = [-0.75, 0.75, 1.0]
start = [-0.4, 1.0, 0.0]
[[vehicles]]
id = 4
slot = [-0.75, -0.75, 1.0]
start = [-1.2, -0.6, 0.0]
[[vehicles]]
id = 5
slot = [0.75, -0.75, 1.0]
start = [0.6, -1.1, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
[[edges]]
from = 3
to = 4
[[edges]]
from = 4
to = 5
[[edges]]
from = 5
to = 2
"""


@pytest.fixture
def lab():
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    lab = NetLab([1, 2, 3, 4, 5])
    try:
        yield lab
    finally:
        lab.close()  # kills whatever runs inside, deletes namespaces, veths and the bridge; raises on leftovers
        assert lab.leftovers() == []


@pytest.mark.slow
def test_formation_over_lossy_delayed_links_and_a_3s_partition(lab, tmp_path):
    fleet = ProcFleet(SQUARE.format(fleet=f"n{uuid.uuid4().hex[:8]}"), tmp_path, speed=SPEED, lab=lab)
    try:
        lab.impair_all(*IMPAIR)
        fleet.start()
        fly_to_formation(fleet, settle_below_m=0.10)
        fleet.wait("15 s of formation", lambda st, sa: (st[5].get("formation_t") or 0) > 15.0, 30.0)
        t1 = fleet.now()
        err = fleet.logged_error(t1 - 5.0, t1)  # "final": the mean over the last 5 s, as report.json has it
        final, worst = float(np.nanmean(err)), float(np.nanmax(err))
        assert np.isfinite(err).mean() > 0.95
        st, _ = fleet.snapshot()
        ages = {i: st[i]["comms"]["state_age_ms"] for i in (2, 3, 4, 5)}
        rejected = {i: st[i]["comms"]["rejected"] for i in (2, 3, 4, 5)}
        print(f"\nloss/delay/jitter {IMPAIR}: formation error over 5 s mean {final:.4f} m, max {worst:.4f} m; "
              f"state age ms {ages}; rejected {rejected}")
        assert final < 0.10
        assert all(20.0 * SPEED * 0.5 < a["p50"] for a in ages.values()), ages  # the delay is really there
        assert all(st[i]["phase"] == "FORMATION" and st[i]["degraded"] is None for i in (2, 3, 4, 5))

        # cut vehicle 3 off (both directions) for 3 s
        lab.partition(3)
        t_cut = fleet.now()
        st, _ = fleet.wait("3 and its child 4 degraded", lambda st, sa: st[4].get("degraded") == "hold", 10.0)
        assert st[4]["comms"]["parents"]["lost"] == 1
        time.sleep(max(0.0, PARTITION_S - (fleet.now() - t_cut) / SPEED))
        lab.heal(3)
        t_heal = fleet.now()
        st, _ = fleet.wait("3 and 4 back in the formation",
                           lambda st, sa: all(st[i].get("degraded") is None and st[i].get("mode") == "OFFBOARD"
                                              and st[i].get("t", 0) > t_heal for i in (3, 4)), 30.0)
        back_s = fleet.now() - t_heal
        st3 = st[3]
        assert st3["phase"] == "FORMATION" and st3["comms"]["parents"]["lost"] == 0
        t_below = None
        end = time.monotonic() + 30.0 / SPEED
        while time.monotonic() < end:  # below 0.10 m and staying there for 3 s of run time
            e = fleet.formation_error()
            now = fleet.now()
            if e is not None and e < 0.10:
                t_below = now if t_below is None else t_below
                if now - t_below >= 3.0:
                    break
            else:
                t_below = None
            time.sleep(0.05)
        assert t_below is not None and fleet.now() - t_below >= 3.0, f"never recovered: {fleet.formation_error()}"
        recovery_s = t_below - t_heal
        print(f"partition of 3 for {PARTITION_S} s wall: rejoined {back_s:.2f} s (run) after heal, formation error "
              f"< 0.10 m again {recovery_s:.2f} s (run) after heal")
        # The error as logged: once the recorder's links are back too (it failed once in CI with no state of some
        # vehicle logged in the 5 s after the recovery, while the agents' statuses showed the formation back)
        fleet.wait_logged_states((1, 2, 3, 4, 5), t_heal, 30.0)
        fleet.advance(5.0)
        t2 = fleet.now()
        err2 = fleet.logged_error(t2 - 5.0, t2)
        print(f"after the partition: formation error over the last 5 s mean {np.nanmean(err2):.4f} m")
        assert float(np.nanmean(err2)) < 0.10
        st, _ = fleet.snapshot()
        assert all(st[i]["refused_setpoints"] == 0 and st[i]["failsafe"] is None for i in (2, 3, 4, 5))
    finally:
        fleet.close()
