"""Live bad input: while a 4-agent formation flies (real processes, Zenoh on loopback, MAVLink through taps that
check every setpoint), a hostile process publishes on follower 2's state key - the key its children 3 and 4
listen to: garbage bytes, NaN/Inf, huge numbers, a wrong id, replayed old messages of vehicle 2, then a flood
of 10k msgs/s. Every agent keeps flying, counts the rejections by reason in its status, and no setpoint on the
wire is ever non-finite or out of limits."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from tests.netns import ProcFleet
from tests.test_faults_processes import SPEED, assert_setpoints_clean, fleet_text, fly_to_formation

HOSTILE = r'''
import json, math, os, random, sys, time
import msgpack, zenoh
from agent.bus import zenoh_config
fleet, vid, flood_s, rate = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
key = f"formation/{fleet}/vehicle/{vid}/state"
rng = random.Random(1)
sent = {}
captured = []
with zenoh.open(zenoh_config()) as s:
    keep = lambda smp: captured.append(smp.payload.to_bytes()) if len(captured) < 100 else None
    sub = s.declare_subscriber(key, keep)
    pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    t_end = time.monotonic() + 10
    while (len(captured) < 100 or not pub.matching_status.matching) and time.monotonic() < t_end:
        time.sleep(0.01)
    sub.undeclare()
    def put(kind, data, pause=0.002):
        pub.put(data)
        sent[kind] = sent.get(kind, 0) + 1
        time.sleep(pause)
    base = msgpack.unpackb(captured[-1])
    def forged(**kw):
        m = dict(base); m.update(kw); m["seq"] = base["seq"] + 10**6; m["t"] = base["t"] + 1.0
        m.update(kw)
        return msgpack.packb(m)
    for _ in range(300):
        put("garbage", bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
    for k in range(200):
        bad = [math.nan, math.inf, -math.inf][k % 3]
        put("non_finite", forged(p=[bad, 0.0, 1.0]) if k % 2 else forged(vel=[0.0, bad, 0.0]))
    for k in range(200):
        put("huge", forged(p=[1e9, 0.0, 1.0]) if k % 2 else forged(vel=[0.0, 0.0, 1e6]))
    for k in range(200):
        put("wrong_id", forged(id=vid + 5))
    time.sleep(0.5)
    for data in captured:  # the real vehicle's own messages, 1-2 s old by now
        put("replay", data)
    print("FLOOD", flush=True)
    t0 = time.monotonic(); n = 0
    while time.monotonic() - t0 < flood_s:
        n += 1
        pub.put(bytes(rng.randrange(256) for _ in range(8)) if n % 2 else forged(p=[math.nan, 0, 0]))
        if n % 50 == 0:  # in bursts of 50, sleeping in between: 10k/s without spinning a core
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
    sent["flood"] = n
    sent["flood_rate"] = n / (time.monotonic() - t0)
print(json.dumps(sent), flush=True)
'''


@pytest.mark.slow
@pytest.mark.parametrize("intake", ["arrival", "tick"])
def test_hostile_publisher_on_a_parent_key(tmp_path, intake):
    """The attack, with the states stamped on arrival by a pump thread per parent (the default) and taken by the
    control loop at its tick (`[comms] state_intake = "tick"`: the flood's excess is dropped in Zenoh's ring of
    4 per parent, before Python sees it)."""
    text = fleet_text() + ("" if intake == "arrival" else '[comms]\nstate_intake = "tick"\n')
    with ProcFleet(text, tmp_path, speed=SPEED) as fleet:
        fly_to_formation(fleet)
        st0, _ = fleet.snapshot()
        hostile = subprocess.Popen([sys.executable, "-c", HOSTILE, fleet.sc.fleet, "2", "2.0", "10000",
                                    fleet.marker], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   env=fleet._env())
        worst = 0.0
        degraded = set()
        try:
            while hostile.poll() is None:  # watch the formation while the attack runs
                e = fleet.truth_error()
                worst = max(worst, e or 0.0)
                st, _ = fleet.snapshot()
                degraded |= {i for i, s in st.items() if s.get("degraded") or s.get("phase") != "FORMATION"}
                time.sleep(0.05)
            out, err = hostile.communicate(timeout=30)
        finally:
            if hostile.poll() is None:
                hostile.kill()
                hostile.wait()
        assert hostile.returncode == 0, err
        st, _ = fleet.snapshot()
        print({i: (s["phase"], s["mode"], s["failsafe"], s["degraded"], s["comms"]["parents"]) for i, s in st.items()})
        sent = json.loads(out.strip().splitlines()[-1])
        fleet.advance(2.0)
        st, _ = fleet.snapshot()
        rej = {i: st[i]["comms"]["rejected"] for i in (3, 4)}
        print(f"\nsent {sent}\nrejected by 3: {rej[3]}\nrejected by 4: {rej[4]}\nformation error worst during the "
              f"attack {worst:.4f} m; degraded at some point: {sorted(degraded)}")
        for i in (3, 4):
            r = rej[i]
            assert r.get("decode", 0) + r.get("not_map", 0) + r.get("version", 0) + r.get("field", 0) > 0
            for reason in ("non_finite", "range", "id", "seq"):
                assert r.get(reason, 0) > 0, (i, reason, r)
            assert sum(r.values()) <= sum(v for k, v in sent.items() if k != "flood_rate")
            assert st[i]["phase"] == "FORMATION" and st[i]["mode"] == "OFFBOARD" and st[i]["degraded"] is None
            assert st[i]["refused_setpoints"] == 0
        assert sent["flood_rate"] > 5000
        assert worst < 0.10, worst
        # 3's only parent is the flooded key: while 10k junk msgs/s push 2's real samples out of its inbox it may
        # hold (degraded, PX4 Hold: still flying, still safe); 3 and 4 are back in formation once the flood ends
        # (asserted above). That the flood on 2's key does not push 4's other parent out of its inbox is
        # tests/test_deploy_qos.py's per-parent inbox test. Here a loaded CI machine once saw 4 out of formation for
        # a moment during the flood (back by the end): lost_after is 0.25 s of wall time at speed 2, and the flood
        # costs every child CPU; that is the machine, and not asserted.
        print(f"degraded or out of FORMATION at some point during the attack: {sorted(degraded)}")
        e = fleet.truth_error()
        assert e is not None and e < 0.05, e
        counts = assert_setpoints_clean(fleet)
        print("setpoints checked on the wire:", counts)
