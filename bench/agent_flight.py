"""One real agent in formation flight, alone on the machine: the CPU the issue's "one agent" target is about.

`python -m bench.agent` runs it as `flight` (`--flight-seconds S`, 0 to skip). What runs:
- a real `formation-sim` (vehicle 8 of the generated 8-vehicle scenario, 1 kHz physics, real time) and a real
  `formation-agent` for it, meeting over MAVLink on UDP loopback (no relay between them);
- this process, in the role of the rest of the fleet: one Zenoh session publishing the states of vehicle 8's
  three parents (4, 6, 7) at the control rate, at their slots (the scenario's centre is static), with the wire
  format and Zenoh QoS the agents use (a `ZenohBus` for each); the operator's `takeoff` and `start`; and, as the
  operator and the children do, a subscriber on the agent's own state (`state_out_hz`: what reached it).
The agent takes off, starts the formation, then its whole process's CPU (every thread: `/proc/<pid>/task/*/
schedstat`, ns) is read over S seconds of formation flight, after 3 s for the transient. Also reported: the
same by thread name (the main thread is "main"), its RSS, the loop's rate from its status, and the sim process's
CPU over the same window (`sim_cpu_percent`: one vehicle's simulator, alone).

Unlike `bench.scale`'s `agent_by_parents`, no other agent or sim shares the machine: this is the figure for an
agent onboard its companion computer. The parents' publishers (this process) and the sim are on the same two
cores; the agent is the only control loop.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from agent import wire
from agent.bus import ZenohBus, cmd_key, state_key, status_key, zenoh_config
from agent.clock import RunClock
from agent.formation import FormationPlan
from agent.scenario import load_scenario
from bench.host_steal import StealWindow
from bench.scale import flying_formation, rss_mb, thread_cpu_ns
from launcher.launch import sim_argv
from launcher.supervise import dies_with_this_process
from sim.ports import free_udp_port

VID = 8
WARMUP_S = 3.0
AGENT_UNIT = Path(__file__).resolve().parents[1] / "deploy" / "formation-agent@.service"


def unit_environment(name: str, unit: Path = AGENT_UNIT) -> str | None:
    """The value that the systemd unit's `Environment=` lines give variable `name` (the last one wins, as in
    systemd), or None: what the agent runs with onboard, for a benchmark to run it the same way."""
    value = None
    for line in unit.read_text().splitlines():
        if line.startswith("Environment="):
            assignment = line.removeprefix("Environment=").strip()
            if assignment.startswith('"') and assignment.endswith('"'):
                assignment = assignment[1:-1]
            key, sep, val = assignment.partition("=")
            if sep and key == name:
                value = val
    return value


def onboard_environment() -> dict[str, str]:
    """The variables of the systemd unit's environment that change how the agent runs (ZENOH_RUNTIME: Zenoh's
    runtimes on one thread), for a benchmark to run the agent as onboard; empty if the unit sets none."""
    runtime = unit_environment("ZENOH_RUNTIME")
    return {} if runtime is None else {"ZENOH_RUNTIME": runtime}


def stream_links(pid: int) -> dict[str, int]:
    """The connected stream sockets that process `pid` holds, by kind: {"tcp": n, "unix": n} (its Zenoh links; the
    MAVLink link is UDP). Read off /proc/<pid>/fd and the kernel's socket tables."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = {"tcp": 0, "unix": 0}
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            out["tcp"] += f[3] == "01" and f[9] in inodes  # ESTABLISHED
    for line in Path("/proc/net/unix").read_text().splitlines()[1:]:
        f = line.split()
        out["unix"] += f[4] == "0001" and f[5] == "03" and f[6] in inodes  # a connected stream socket
    return out


class StateListener:
    """A subscriber on one vehicle's state, as the operator (launcher/operator.py) and the children have: the
    state then goes somewhere, as in any flight, and `count` says how much of it arrived."""

    def __init__(self, session, fleet: str, vid: int):
        self.count = 0
        self._sub = session.declare_subscriber(state_key(fleet, vid), self._on_state)

    def _on_state(self, _sample) -> None:
        self.count += 1  # Zenoh's one callback thread for this subscriber: no other writer

    def undeclare(self) -> None:
        self._sub.undeclare()


class _Parents:
    """The parents' state streams at the control rate (a thread), each through its own ZenohBus."""

    def __init__(self, session, sc, parents: list[int], clock: RunClock, rate_hz: float):
        self.buses = [ZenohBus(session, sc.fleet, p, (), clock) for p in parents]
        self.encoders = [wire.StateEncoder(p) for p in parents]
        plan = FormationPlan(sc)
        self.slots = [plan.desired(p, 0.0) for p in parents]
        self.clock, self.period_s = clock, 1.0 / rate_hz
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="parents", daemon=True)

    def _run(self) -> None:
        t_next = self.clock.now()
        while not self.stop.is_set():
            for bus, enc, (p, v, a) in zip(self.buses, self.encoders, self.slots, strict=True):
                bus.publish_state(enc.encode(self.clock.now(), tuple(p), tuple(v), tuple(a), "FORMATION"))
            t_next += self.period_s
            self.stop.wait(max(0.0, t_next - self.clock.now()))

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()
        for bus in self.buses:
            bus.close()


def _wait_for(statuses: dict, pred, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = statuses.get("last")
        if st is not None and pred(st):
            return st
        time.sleep(0.05)
    st = statuses.get("last")
    raise RuntimeError(f"the agent did not {what} within {timeout_s:g} s (last status: "
                       f"{None if st is None else {k: st.get(k) for k in ('phase', 'mode', 'failsafe', 'degraded')}})")


def flight(scenario_path: Path, seconds: float, agent_argv: list[str] | None = None,
           agent_env: dict[str, str] | None = None) -> dict:
    """One run: sim + agent processes, the parents from here; the agent's CPU over `seconds` in formation.
    agent_argv: how to start the agent instead of `python -m agent.main` (A/B runs of another checkout);
    agent_env: variables added to this process's environment for the agent alone (`onboard_environment()`)."""
    import zenoh

    sc = load_scenario(scenario_path)
    parents = [e.parent for e in sc.parents(VID)]
    sim_port, agent_port = free_udp_port(), free_udp_port()
    procs: list[subprocess.Popen] = []
    statuses: dict = {}
    clock = RunClock()
    try:
        sim = sim_argv(sys.executable, str(scenario_path), [VID], {VID: (agent_port, sim_port)})
        # Children that die with this process: a benchmark killed mid-flight leaves no sim or agent flying.
        sim_proc = subprocess.Popen(sim, stderr=subprocess.DEVNULL, preexec_fn=dies_with_this_process())
        procs.append(sim_proc)
        agent = subprocess.Popen((agent_argv or [sys.executable, "-m", "agent.main"])
                                 + ["--scenario", str(scenario_path), "--id", str(VID),
                                    "--mavlink", f"udpin:127.0.0.1:{agent_port}"],
                                 stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 env=None if agent_env is None else {**os.environ, **agent_env},
                                 preexec_fn=dies_with_this_process())
        procs.append(agent)
        with zenoh.open(zenoh_config(sc.network)) as zs, _Parents(zs, sc, parents, clock, sc.control.rate_hz):

            def on_status(sample) -> None:
                statuses["last"] = wire.decode_status(sample.payload.to_bytes())

            sub = zs.declare_subscriber(status_key(sc.fleet, VID), on_status)
            # Delivering the agent's state is part of its CPU (~0.4 points at 50 Hz, 15th pass); before that
            # pass nobody here listened, and its puts went nowhere.
            listener = StateListener(zs, sc.fleet, VID)
            pub = zs.declare_publisher(cmd_key(sc.fleet), congestion_control=zenoh.CongestionControl.BLOCK)

            deadline = time.monotonic() + 20.0
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)

            def send(cmd: str, **kw) -> None:
                now = clock.now()
                pub.put(wire.encode_command(wire.Command(cmd, f"bench-{cmd}", now, **kw)))

            _wait_for(statuses, lambda st: st.get("phase") == "IDLE" and st.get("ready"), 20.0, "report ready")
            send("takeoff")
            _wait_for(statuses, lambda st: st.get("phase") == "READY", 30.0, "take off")
            send("start", start_t=clock.now() + 0.5)
            _wait_for(statuses, flying_formation, 10.0, "fly in formation")
            time.sleep(WARMUP_S)
            t0, cpu0, sim0 = time.monotonic(), thread_cpu_ns(agent.pid), thread_cpu_ns(sim_proc.pid)
            stolen = StealWindow()
            out0 = listener.count
            time.sleep(seconds)
            t1, cpu1, sim1 = time.monotonic(), thread_cpu_ns(agent.pid), thread_cpu_ns(sim_proc.pid)
            steal_percent = stolen.percent()
            out1 = listener.count
            rss = rss_mb(agent.pid)
            links = stream_links(agent.pid)
            st = _wait_for(statuses, lambda st: st.get("t", 0.0) > clock.now() - 1.0, 2.0, "report its status")
            sub.undeclare()
            listener.undeclare()
            pub.undeclare()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    if not flying_formation(st):
        raise RuntimeError(f"the agent left formation during the measurement: phase {st.get('phase')}, "
                           f"degraded {st.get('degraded')}, failsafe {st.get('failsafe')}")
    wall_ns = (t1 - t0) * 1e9
    by_name: Counter[str] = Counter()
    for tid, (name, ns) in cpu1.items():
        by_name[name] += ns - cpu0.get(tid, (name, 0))[1]
    total = sum(by_name.values())
    sim_ns = sum(ns - sim0.get(tid, (name, 0))[1] for tid, (name, ns) in sim1.items())
    return {"seconds": round(t1 - t0, 2), "parents": len(parents), "rate_hz": st["loop"]["rate_hz"],
            "cpu_percent": round(100.0 * total / wall_ns, 2),
            "cpu_percent_by_thread": {k: round(100.0 * v / wall_ns, 2) for k, v in by_name.most_common()},
            "rss_mb": round(rss, 1), "sim_cpu_percent": round(100.0 * sim_ns / wall_ns, 2),
            "state_out_hz": round((out1 - out0) / (t1 - t0), 1), "host_steal_percent": steal_percent,
            "zenoh_links": links}
