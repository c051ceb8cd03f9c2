"""QoS on the wire: state samples are latest-value (congestion DROP, express, REAL_TIME priority, above status and
anything at DATA or below), commands are reliable (BLOCK) and acknowledged; `formation cmd` names who did not
ack within the timeout and who refused. Real Zenoh sessions on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from agent.bus import INBOX, STATE_QOS, STATUS_QOS, URGENT_STATUS_QOS, ZenohBus, zenoh_config
from agent.clock import RunClock
from agent.command import send_command
from agent.loop import Agent
from agent.scenario import Network, load_scenario

ROOT = Path(__file__).resolve().parents[1]

SCEN = """
name = "qos"
fleet = "{fleet}"
duration = 10.0
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [1.0, 0.0, 1.0]
mavlink = "udpin:127.0.0.1:1"
[[edges]]
from = 1
to = 2
"""


def test_publisher_settings():
    with zenoh.open(zenoh_config()) as s:
        bus = ZenohBus(s, f"q{uuid.uuid4().hex[:6]}", 2, [1], RunClock())
        try:
            st, ss = bus.pub_state, bus.pub_status
            assert st.congestion_control == zenoh.CongestionControl.DROP
            assert st.priority == zenoh.Priority.REAL_TIME
            assert ss.congestion_control == zenoh.CongestionControl.DROP
            assert ss.priority == zenoh.Priority.DATA
            # lower value = higher priority in Zenoh: state above status above logs (DATA_LOW / BACKGROUND)
            assert int(st.priority) < int(ss.priority) < int(zenoh.Priority.DATA_LOW)
            assert STATE_QOS == {"congestion": "DROP", "express": True, "priority": "REAL_TIME"}
            assert STATUS_QOS["priority"] == "DATA"
            # the status that answers a command: at once, at the commands' priority
            su = bus.pub_status_urgent
            assert su.congestion_control == zenoh.CongestionControl.DROP  # never BLOCK in the control loop
            assert su.priority == zenoh.Priority.INTERACTIVE_HIGH
            assert URGENT_STATUS_QOS == {"congestion": "DROP", "express": True, "priority": "INTERACTIVE_HIGH"}
        finally:
            bus.close()


def test_network_keys_reach_the_zenoh_config():
    n = Network(mode="client", listen=(), connect=("tcp/10.88.0.3:7447",), multicast=False, lease_ms=600,
                keep_alive=4, connect_retry_ms=200)
    c = zenoh_config(n)
    assert c.get_json("mode") == '"client"'
    assert c.get_json("transport/link/tx/lease") == "600" and c.get_json("transport/link/tx/keep_alive") == "4"
    assert '"period_init_ms":200' in c.get_json("connect/retry").replace(" ", "")
    d = zenoh_config(Network())  # defaults unchanged: loopback only, Zenoh's own lease
    assert d.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]' and d.get_json("transport/link/tx/lease") == "10000"


def test_latest_value_state_subscriber_never_grows():
    """A parent that publishes far faster than the child drains: the child keeps only the newest samples."""


    fleet = f"q{uuid.uuid4().hex[:6]}"
    clock = RunClock()
    with zenoh.open(zenoh_config()) as s1, zenoh.open(zenoh_config()) as s2:
        parent = ZenohBus(s1, fleet, 1, [], clock)
        child = ZenohBus(s2, fleet, 2, [1], clock)
        try:
            end = time.monotonic() + 10.0
            while not parent.pub_state.matching_status.matching and time.monotonic() < end:
                time.sleep(0.02)
            for i in range(2000):
                parent.publish_state(str(i).encode())
            # The state publisher's DROP congestion control may drop the burst's tail while the tx queue is full
            # (a CI run kept 752 as the newest). Once the queue has drained, one more sample must arrive and be
            # the newest one kept.
            while time.monotonic() < end + 10.0:
                time.sleep(0.05)
                parent.publish_state(b"last")
                if any(data == b"last" for _, _, data in child._states):
                    break
            got = child.drain_states()
            assert 0 < len(got) <= INBOX and got[-1][2] == b"last", (len(got), got[-1:])
        finally:
            parent.close()
            child.close()


def test_a_flood_on_one_parent_key_does_not_push_the_other_parents_samples_out():
    """Per-parent inboxes: 2000 samples on parent 1's key, then parent 3's one sample is still there to be drained
    (a shared inbox of INBOX samples would have lost it under the flood)."""
    fleet = f"q{uuid.uuid4().hex[:6]}"
    clock = RunClock()
    with zenoh.open(zenoh_config()) as s1, zenoh.open(zenoh_config()) as s3, zenoh.open(zenoh_config()) as s4:
        p1, p3 = ZenohBus(s1, fleet, 1, [], clock), ZenohBus(s3, fleet, 3, [], clock)
        child = ZenohBus(s4, fleet, 4, [1, 3], clock)
        try:
            end = time.monotonic() + 10.0
            while not (p1.pub_state.matching_status.matching and p3.pub_state.matching_status.matching) \
                    and time.monotonic() < end:
                time.sleep(0.02)
            p3.publish_state(b"three")
            while not any(v == 3 for v, _, _ in child._states) and time.monotonic() < end:
                time.sleep(0.01)
            for i in range(2000):
                p1.publish_state(str(i).encode())
            while not any(v == 1 for v, _, _ in child._states) and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(0.3)  # let the flood's tail arrive
            got = child.drain_states()
            assert [data for vid, _, data in got if vid == 3] == [b"three"], got
            assert 0 < sum(1 for vid, _, _ in got if vid == 1) <= INBOX
        finally:
            p1.close()
            p3.close()
            child.close()


class _SlowClock(RunClock):
    """A child starved of CPU: every sample costs it 4 ms to take in (the pump thread stamps it with now())."""

    def now(self) -> float:
        time.sleep(0.004)
        return super().now()


def test_a_starved_child_reads_its_parents_newest_state_not_a_backlog():
    """1 kHz of states into a child that takes in 250 a second: it must see the newest ones as the stream goes
    on, not work through a queue (zenoh-python's callback queue is unbounded: 0.75 s behind after 1 s here)."""
    fleet = f"q{uuid.uuid4().hex[:6]}"
    with zenoh.open(zenoh_config()) as s1, zenoh.open(zenoh_config()) as s2:
        parent = ZenohBus(s1, fleet, 1, [], RunClock())
        child = ZenohBus(s2, fleet, 2, [1], _SlowClock())
        try:
            end = time.monotonic() + 10.0
            while not parent.pub_state.matching_status.matching and time.monotonic() < end:
                time.sleep(0.02)
            behind = []
            for i in range(1000):
                parent.publish_state(str(i).encode())
                time.sleep(0.001)
                if i % 100 == 99:
                    got = child.drain_states()
                    behind.append(i - int(got[-1][2]) if got else None)
            print(f"\nsamples behind the parent at every 100th: {behind}")
            assert all(b is not None and b <= 30 for b in behind[2:]), behind
        finally:
            parent.close()
            child.close()


@pytest.mark.slow
def test_every_agent_acks_commands_and_cmd_names_the_silent_and_the_refusals(tmp_path):
    fleet = f"q{uuid.uuid4().hex[:8]}"
    path = tmp_path / "qos.toml"
    path.write_text(SCEN.format(fleet=fleet))
    sc = load_scenario(path)
    clock = RunClock()
    with zenoh.open(zenoh_config()) as s1, zenoh.open(zenoh_config()) as s2:
        agents = [Agent(sc, 1, ZenohBus(s1, fleet, 1, [], clock), clock, None, late_join=False)]
        # vehicle 2 without an autopilot: it still answers every command (refusing what it cannot do)
        from agent.mavlink_link import MavlinkLink

        class _Silent:
            def send(self, data):
                pass

            def recv(self):
                return []

        agents.append(Agent(sc, 2, ZenohBus(s2, fleet, 2, [1], clock),
                            clock, MavlinkLink(_Silent(), clock, sysid=2), late_join=False))
        stop = [False]
        import threading

        threads = [threading.Thread(target=a.run, args=(lambda: stop[0],), daemon=True) for a in agents]
        for t in threads:
            t.start()
        try:
            r = send_command(fleet, "land", expect=[1, 2, 9], timeout_s=1.0, discover_s=3.0)
            assert r.missing == (9,) and set(r.acked) == {1, 2}
            assert r.acked[1].startswith("ignored") and r.acked[2].startswith("ignored")  # on the ground
            r = send_command(fleet, "takeoff", expect=[1, 2], timeout_s=1.0, discover_s=3.0)
            assert r.ok and r.acked == {1: "ok", 2: "ok"}
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            p = subprocess.run([sys.executable, "-m", "launcher.cli", "cmd", "takeoff", "--fleet", fleet,
                                "--expect", "1,2,9"], cwd=ROOT, env=env, capture_output=True, text=True,
                               timeout=30, start_new_session=True)
            assert p.returncode == 1, (p.stdout, p.stderr)
            assert "no ack within 1 s from vehicle(s) 9" in p.stderr, p.stderr
            assert "vehicle 2 refused takeoff: ignored: TAKEOFF" in p.stderr, p.stderr  # already taking off
        finally:
            stop[0] = True
            for t in threads:
                t.join(timeout=5)
            for a in agents:
                a.bus.close()
