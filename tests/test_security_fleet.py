"""A secure fleet on real Zenoh sessions: mTLS clients of one router that enforces access control by CN.

Processes (module fixture, started once): the router (`python -m launcher.secure router`, ACL decisions
traced to its log), the real `formation-agent` of virtual vehicle 1 (`--zenoh agent-1.json5`), and a
"listener" that is vehicle 3's agent bus (agent.bus.ZenohBus, the exact declarations an agent makes; this
file run as a script) printing every sample it gets. The test process plays vehicle 2, the operator, and
the attackers. Every wait is on a signal (a line from a child, a matching status, a received sample) with
a timeout; no process is left behind (checked at the end).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_TOML = (ROOT / "tests" / "scenarios" / "secure-triangle.toml").read_text()
FLEET = "test"
ACL_TRACE = "zenoh::net::routing::interceptor::access_control=trace"


# ------------------------------------------------------------------------------------------------ helpers


class Child:
    """A child process whose stdout lines are collected by a thread (JSON lines parsed when they are)."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None):
        self.name = name
        self.err_path = log_dir / f"{name}.stderr"
        self.lines: list = []
        self._cv = threading.Condition()
        self._err = open(self.err_path, "wb")  # noqa: SIM115 (closed in stop)
        self.p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            try:
                item = json.loads(line)
            except ValueError:
                item = line.rstrip("\n")
            with self._cv:
                self.lines.append(item)
                self._cv.notify_all()

    def wait_line(self, pred, timeout_s: float):
        """The first collected line for which pred is true, waiting up to timeout_s (None if none)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for x in self.lines:
                    if pred(x):
                        return x
                left = deadline - time.monotonic()
                if left <= 0 or self.p.poll() is not None:
                    return None
                self._cv.wait(left)

    def snapshot(self) -> list:
        with self._cv:
            return list(self.lines)

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(5)
        self._err.close()

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def output(self) -> str:
        """stdout (where Zenoh's tracing goes) and stderr, as text."""
        return "\n".join(map(str, self.snapshot())) + "\n" + self.stderr()


def wait_until(pred, timeout_s: float, poll_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())


def zcfg(d: dict):
    import zenoh

    return zenoh.Config.from_json5(json.dumps(d))


def states_from(lines, parent: int) -> list[dict]:
    import msgpack

    return [msgpack.unpackb(bytes.fromhex(x["data"])) for x in lines if isinstance(x, dict)
            and x.get("state") == parent]


def commands(lines) -> list[dict]:
    import msgpack

    return [msgpack.unpackb(bytes.fromhex(x["cmd"])) for x in lines if isinstance(x, dict) and "cmd" in x]


# ----------------------------------------------------------------------------------------------- fixture


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    from agent.scenario import load_scenario
    from launcher import keys, secure
    from tests.procutil import pids_with

    base = tmp_path_factory.mktemp("securefleet")
    kd = base / "keys"
    keys.init_ca(kd)
    for cn in ["vehicle-1", "vehicle-2", "vehicle-3", "operator", "recorder", "router", "vehicle-9"]:
        keys.issue(kd, cn)
    foreign = base / "foreign"  # a CA the fleet does not know, issuing a look-alike vehicle-2
    keys.init_ca(foreign)
    keys.issue(foreign, "vehicle-2")
    scenario = base / "scenario.toml"
    scenario.write_text(SCENARIO_TOML)
    sc = load_scenario(str(scenario))
    run = base / "run"
    cfgs = secure.prepare_secure_run(kd, sc, run)
    logs = base / "logs"
    logs.mkdir()
    py = sys.executable
    children: list[Child] = []
    try:
        router = Child("router", [py, "-m", "launcher.secure", "router", str(cfgs["router"])], logs,
                       {"RUST_LOG": ACL_TRACE})
        children.append(router)
        assert router.wait_line(lambda x: isinstance(x, str) and x.startswith("router ready"), 10), router.stderr()
        agent1 = Child("agent-1", [py, "-m", "agent.main", "--scenario", str(scenario), "--id", "1", "--zenoh",
                                   str(cfgs["agent"][1]), "--speed", "1", "--epoch", repr(time.time())], logs)
        children.append(agent1)
        listener = Child("listener-3", [py, str(Path(__file__).resolve()), "listen", str(cfgs["agent"][3]), FLEET,
                                        "3", "2,1"], logs)
        children.append(listener)
        assert listener.wait_line(lambda x: x == {"ready": True}, 10), listener.stderr()
        yield {"keys": kd, "foreign": foreign, "cfgs": cfgs, "port": cfgs["port"], "router": router,
               "agent1": agent1, "listener": listener, "base": base, "scenario": sc}
    finally:
        for c in reversed(children):
            c.stop()
    assert wait_until(lambda: not pids_with(str(base)), 5), f"left behind: {pids_with(str(base))}"


def member_session(fleet, cn: str, keys_dir=None):
    import zenoh

    from launcher import secure

    return zenoh.open(zcfg(secure.client_config(keys_dir or fleet["keys"], cn, fleet["port"])))


# ------------------------------------------------------------------------------------------------- tests


def test_legitimate_flows(fleet):
    """Parent state reaches its child, operator commands reach every agent (the real one acknowledges),
    liveliness tokens of parents are seen, statuses reach the operator."""
    from agent import wire
    from agent.bus import alive_key, state_key
    from agent.clock import RunClock
    from launcher.operator import Operator

    lis = fleet["listener"]
    # the real agent 1 (virtual leader) streams its state to vehicle 3 at the control rate
    assert lis.wait_line(lambda x: isinstance(x, dict) and x.get("state") == 1, 10), fleet["agent1"].stderr()
    assert lis.wait_line(lambda x: isinstance(x, dict) and x.get("alive") == [1, True], 5)
    with member_session(fleet, "vehicle-2") as s2:
        token = s2.liveliness().declare_token(alive_key(FLEET, 2))
        pub = s2.declare_publisher(state_key(FLEET, 2))
        assert wait_until(lambda: pub.matching_status.matching, 5), "vehicle 2 sees no subscriber"
        enc = wire.StateEncoder(2, run=7)
        n = 20
        for k in range(n):  # paced at 200 Hz: the bus keeps only the newest 16 samples between two drains
            pub.put(enc.encode(100.0 + k, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), phase="legit"))
            time.sleep(0.005)
        assert lis.wait_line(lambda x: isinstance(x, dict) and len(states_from([x], 2)) == 1
                             and states_from([x], 2)[0]["seq"] == n - 1, 5)
        got = states_from(lis.snapshot(), 2)
        assert [m["seq"] for m in got] == list(range(n))  # all 20, in order, none twice
        v = wire.StateValidator()
        assert all(v.decode(2, bytes.fromhex(x["data"])) is not None for x in lis.snapshot()
                   if isinstance(x, dict) and x.get("state") == 2)  # what arrived is valid wire v1
        assert lis.wait_line(lambda x: isinstance(x, dict) and x.get("alive") == [2, True], 5)
        token.undeclare()
        pub.undeclare()

    with Operator(FLEET, RunClock(), zenoh_file=str(fleet["cfgs"]["operator"])) as op:
        assert wait_until(lambda: 1 in op.snapshot()[0], 10), "no status from the real agent"
        assert wait_until(op.matching, 5)
        cmd = op.send("hold", cid="legit-hold-1")
        # the listener (vehicle 3's bus) gets exactly this command once, and the real agent 1 acks it
        assert lis.wait_line(lambda x: isinstance(x, dict) and "cmd" in x
                             and commands([x])[0].get("cid") == cmd.cid, 5)
        assert wait_until(lambda: op.snapshot()[0].get(1, {}).get("ack") == cmd.cid, 5), op.snapshot()[0].get(1)
        assert [c["cid"] for c in commands(lis.snapshot())].count(cmd.cid) == 1
        assert wire.decode_command(wire.encode_command(cmd), wire.Rejections()) is not None


def test_valid_certificates_cannot_forge(fleet):
    """vehicle-2 on vehicle 1's state key, vehicle-2 / recorder / an unknown CN on `cmd`, vehicle-9 (valid
    CA, not in the fleet) on vehicle 2's key: each put is sent (the forger sees a matching subscriber),
    refused at the router's ingress (its trace says so, naming the CN), and never reaches the agent."""
    from agent import wire
    from agent.bus import alive_key, cmd_key, state_key

    lis, router = fleet["listener"], fleet["router"]
    attempts = [("vehicle-2", state_key(FLEET, 1)), ("vehicle-2", cmd_key(FLEET)), ("recorder", cmd_key(FLEET)),
                ("vehicle-9", state_key(FLEET, 2)), ("vehicle-9", cmd_key(FLEET))]
    forged_state = wire.StateEncoder(1, run=666)
    forged_cmd = wire.encode_command(wire.Command("land", "forged-land", 1e6))
    per_attempt = 10
    sessions = {cn: member_session(fleet, cn) for cn in {cn for cn, _ in attempts} | {"vehicle-1"}}
    try:
        # vehicle 1's certificate claims vehicle 2 is alive (vehicle 2 left in the previous test)
        alive2 = lambda: [x for x in lis.snapshot() if isinstance(x, dict) and x.get("alive") == [2, True]]  # noqa: E731
        n_alive2 = len(alive2())
        token = sessions["vehicle-1"].liveliness().declare_token(alive_key(FLEET, 2))
        for cn, key in attempts:
            pub = sessions[cn].declare_publisher(key)
            if cn != "vehicle-9":  # the fleet's declarations are visible to members: the forgery is sent
                assert wait_until(lambda p=pub: p.matching_status.matching, 5), (cn, key)
            for _ in range(per_attempt):
                pub.put(forged_cmd if key.endswith("/cmd") else
                        forged_state.encode(1e6, (0.0, 0.0, 50.0), (0.0, 0.0, 0.0), phase="FORGED"))
            pub.undeclare()
        for cn, key in attempts[:3]:  # the refusals happened at the router, by certificate name
            needle = f"CertCommonName({cn})+Transport(Tls)"
            assert wait_until(lambda n=needle, k=key: any(n in line and f"unauthorized to Put (ingress) on {k}" in line
                                                        for line in router.output().splitlines()), 5), (cn, key)
        token.undeclare()
        # markers from the legitimate members, sent after every forgery: once they are in, nothing else is due
        with member_session(fleet, "vehicle-2") as s2, member_session(fleet, "operator") as sop:
            p2 = s2.declare_publisher(state_key(FLEET, 2))
            pc = sop.declare_publisher(cmd_key(FLEET))
            assert wait_until(lambda: p2.matching_status.matching and pc.matching_status.matching, 5)
            p2.put(wire.StateEncoder(2, run=8).encode(200.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), phase="marker"))
            pc.put(wire.encode_command(wire.Command("hold", "marker-hold", 200.0)))
            assert lis.wait_line(lambda x: isinstance(x, dict) and x.get("state") == 2
                                 and states_from([x], 2)[0].get("phase") == "marker", 5)
            assert lis.wait_line(lambda x: isinstance(x, dict) and "cmd" in x
                                 and commands([x])[0]["cid"] == "marker-hold", 5)
            p2.undeclare()
            pc.undeclare()
        seen = lis.snapshot()
        assert [m for p in (1, 2) for m in states_from(seen, p) if m.get("phase") == "FORGED"] == []
        assert [c for c in commands(seen) if c["cid"] == "forged-land"] == []
        assert len(alive2()) == n_alive2  # the forged token never showed vehicle 2 as alive
        # the real agent 1's own stream was untouched: its samples keep arriving with its own seqs only
        ones = states_from(seen, 1)
        assert len(ones) > 10 and all(m.get("run") != 666 for m in ones)
    finally:
        for s in sessions.values():
            s.close()


def test_rogue_without_fleet_certificate(fleet):
    """No certificate, or one from another CA: a client cannot open at all; a peer opens but stays
    isolated (reads nothing, gets nothing in) while vehicle 3 keeps receiving vehicle 1's state."""
    import zenoh

    from agent import wire
    from agent.bus import cmd_key, state_key
    from launcher import secure

    port = fleet["port"]
    no_cert = secure.client_config(fleet["keys"], "vehicle-1", port)
    for k in ("connect_certificate", "connect_private_key", "listen_certificate", "listen_private_key"):
        del no_cert["transport"]["link"]["tls"][k]
    no_cert["connect"]["timeout_ms"] = 1500
    foreign = secure.client_config(fleet["foreign"], "vehicle-2", port)
    foreign["transport"]["link"]["tls"]["root_ca_certificate"] = str(fleet["keys"] / "ca.pem")  # trusts us
    foreign["connect"]["timeout_ms"] = 1500
    for cfg in (no_cert, foreign):
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(zcfg(cfg))
        assert time.monotonic() - t0 < 5
    # a rogue peer (opens without connecting) and an unknown CN with a valid fleet certificate
    peer = dict(no_cert, mode="peer", listen={"endpoints": []})
    peer["connect"] = {"endpoints": [f"tls/127.0.0.1:{port}"]}
    lis = fleet["listener"]
    with zenoh.open(zcfg(peer)) as rogue, member_session(fleet, "vehicle-9") as stranger:
        heard = {"rogue": 0, "stranger": 0}

        own_cmd = wire.encode_command(wire.Command("land", "rogue-land", 1e6))
        own_state = wire.StateEncoder(1, run=999).encode(1e6, (0, 0, 9), (0, 0, 0))

        def counter(who):  # a session hears its own puts locally: count only what came from the fleet
            def cb(sample):
                if sample.payload.to_bytes() not in (own_cmd, own_state):
                    heard[who] += 1
            return cb

        subs = [s.declare_subscriber(f"formation/{FLEET}/**", counter(who))
                for who, s in (("rogue", rogue), ("stranger", stranger))]
        before = len(states_from(lis.snapshot(), 1))
        for s in (rogue, stranger):
            for _ in range(10):
                s.put(cmd_key(FLEET), own_cmd)
                s.put(state_key(FLEET, 1), own_state)
        # positive control: in the same window vehicle 3 receives >= 25 new samples of vehicle 1 (50 Hz)
        assert wait_until(lambda: len(states_from(lis.snapshot(), 1)) >= before + 25, 5)
        assert heard == {"rogue": 0, "stranger": 0}
        assert list(rogue.info.routers_zid()) == [] and list(rogue.info.peers_zid()) == []
        for sub in subs:
            sub.undeclare()
    seen = lis.snapshot()
    assert [c for c in commands(seen) if c["cid"] == "rogue-land"] == []
    assert [m for m in states_from(seen, 1) if m.get("run") == 999] == []


def test_secrets_never_in_logs_or_stdout(fleet):
    """No private key material in any child's stdout or stderr (the router's at ACL trace level), nor in
    the configs (they name key files, mode 0600)."""
    from launcher import keys

    secrets = []
    for key_file in list(fleet["keys"].glob("*.key")) + list(fleet["foreign"].glob("*.key")):
        body = [ln for ln in key_file.read_text().splitlines() if ln and not ln.startswith("-----")]
        secrets += body
        assert key_file.stat().st_mode & 0o777 == keys.KEY_MODE, key_file
    assert len(secrets) >= 8
    texts = {}
    for name in ("router", "agent1", "listener"):
        c = fleet[name]
        texts[name + ".stderr"] = c.stderr()
        texts[name + ".stdout"] = "\n".join(map(str, c.snapshot()))
    for p in fleet["cfgs"]["agent"].values():
        texts[str(p)] = Path(p).read_text()
        assert Path(p).stat().st_mode & 0o777 == 0o600
    assert texts["router.stdout"].count("access_control") > 50  # the ACL trace really ran
    for name, text in texts.items():
        assert "PRIVATE KEY" not in text, name
        for s in secrets:
            assert s not in text, name


# -------------------------------------------------------------------------------------- listener process


def _listen(cfg_path: str, fleet: str, vid: int, parents: list[int]) -> int:
    """Vehicle `vid`'s agent bus on a secure config: print every sample as one JSON line until SIGTERM."""
    import zenoh

    from agent.bus import ZenohBus
    from agent.clock import RunClock

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh.Config.from_file(cfg_path)) as s:
        bus = ZenohBus(s, fleet, vid, parents, RunClock())
        print(json.dumps({"ready": True}), flush=True)
        try:
            while not stop.is_set():
                out = [{"state": p, "data": d.hex()} for p, _, d in bus.drain_states()]
                out += [{"cmd": d.hex()} for d in bus.drain_commands()]
                out += [{"alive": [v, a]} for v, a in bus.drain_liveliness()]
                for x in out:
                    print(json.dumps(x))
                sys.stdout.flush()
                stop.wait(0.02)
        finally:
            bus.close()
    return 0


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "listen":
    sys.exit(_listen(sys.argv[2], sys.argv[3], int(sys.argv[4]), [int(x) for x in sys.argv[5].split(",") if x]))
