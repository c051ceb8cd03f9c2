"""Agent micro-benchmarks and start-up time: `python -m bench.agent [--json] [--startup-runs K]`.

Micro-benchmarks (plain loops in this process, median of 5 repetitions, us per call):
- control_law_us: agent.controller.VehicleController.update of vehicle 8 of the generated 8-vehicle scenario
  (3 parents: 4, 6, 7), formation time advancing at 50 Hz;
- state_encode_us / state_decode_us: agent.wire.StateEncoder.encode and StateValidator.decode (full
  validation, increasing seq) of one state with acceleration;
- setpoint_encode_us: agent.mavlink_link.MavlinkLink.send_attitude (checks, frame change, pymavlink pack +
  CRC) into a transport that drops the bytes.

Tick CPU (`tick_cpu_us`: "back_to_back", "after_1ms", "after_10ms", "after_10ms_spinning"): the thread CPU time
of one whole `Agent.tick` of vehicle 8 in its formation phase, in a lockstep fleet of the same 8 vehicles (memory
transports: no socket, no Zenoh), median over its ticks. Back to back, its ticks follow each other's with only the
fleet's own work in between, as in `--inproc`; "after_1ms" / "after_10ms": this process sleeps that long right
before each of vehicle 8's ticks, as a real-time agent's loop does between its ticks (20 ms at 50 Hz);
"after_10ms_spinning": it spins 10 ms in C instead (no interpreter loop, no memory traffic), never leaving the CPU.
The code is the same in every case; the difference is what the core's caches and predictors lost meanwhile: the
cost a real-time agent pays at every tick. Spinning tells the part lost to time passing (other work on the same
physical core, such as a VM host's) from the part lost to sleeping.

Host costs (`host_us`: "syscall", "udp_send_recv", "thread_wake", "udp_read_[nothing_]after_sleep_polled" /
"_eagain"): what this machine charges for a trivial system call, a loopback datagram sent and read back, a
hand-over between two threads, and the link's read after a tick's sleep, of one datagram or of none
(bench/host_costs.py); with `tick_cpu_us`, what an agent's CPU on this machine is made of besides its Python.
`host_speed`: this host's interpreter and compiled-code speed before the first micro-benchmark and after the last
flight (bench/host_speed.py): a fixed yardstick, where the control law changes with our code.

Start-up to first setpoint, defined as: a restarted agent of an airborne vehicle. A real `formation-sim`
process (1 kHz physics, real time) is armed, taken off and left hovering in Hold by this benchmark; the fleet
is in its formation phase (a Zenoh queryable here answers the late-join query with the fleet's last `start`
command). Then `formation-agent` for that vehicle is exec'd; the figure is the wall time from the exec to the
first SET_ATTITUDE_TARGET arriving at the simulator's port (this process relays the UDP datagrams between
the two and stamps them). Also reported: exec -> the agent's first MAVLink datagram (its process is up, the
scenario loaded, Zenoh open). Median of --startup-runs runs.

Flight (`flight`, `--flight-seconds S`, 0 to skip): one real agent with three parents in formation flight against a
real sim, alone on the machine; its whole process's CPU, by thread, RSS and loop rate (bench/agent_flight.py).
`flight_tick`: the same flight right after it, with `[comms] state_intake = "tick"` (the control loop takes the
parents' states from Zenoh at its tick: no pump thread per parent, agent/bus.py). `flight_onboard`: then as the
onboard service runs it, "tick" and the environment of deploy/formation-agent@.service (ZENOH_RUNTIME: Zenoh's
runtimes on one thread). `flight_onboard_unix`: that, with the scenario's `[network] listen` on a Unix socket per
session (agent.scenario.LOCAL_LISTEN, as `formation launch` runs): the agent and this process, its only Zenoh peer,
meet over a Unix socket instead of loopback TCP. Onboard that is the shape of an agent whose peer is a router on the
companion computer (docs/DEPLOY.md); the router's own CPU is not in the figure (here this process stands in for it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from agent import wire
from agent.controller import VehicleController
from agent.formation import FormationPlan
from agent.scenario import LOCAL_LISTEN, load_scenario
from bench.agent_flight import flight, onboard_environment
from bench.host_costs import host_costs, median_us
from bench.host_speed import SpeedWindow
from bench.scenario_gen import write
from launcher.argtypes import at_least
from launcher.launch import sim_argv
from launcher.supervise import dies_with_this_process
from sim.ports import free_udp_port

VID = 8
LOOP_SCALE = 1.0


REPS = 5


def _median_us(fn, n: int, reps: int | None = None) -> float:
    return median_us(fn, n, REPS if reps is None else reps)


def micro(scenario_path: Path) -> dict:
    sc = load_scenario(scenario_path)
    plan = FormationPlan(sc)
    ctl = VehicleController(sc, VID, plan)
    parents = {p: ((0.1 * p, 1.5, 1.0), (0.0, 0.01, 0.0)) for p in (e.parent for e in sc.parents(VID))}
    assert len(parents) == 3
    p, v = (0.3, 3.2, 0.9), (0.01, -0.02, 0.0)

    def control(n):
        t = 0.0
        for _ in range(n):
            t += 0.02
            ctl.update(t, p, v, parents, 0.02)

    enc = wire.StateEncoder(VID)

    def encode(n):
        for k in range(n):
            enc.encode(1000.0 + k, p, v, (0.1, 0.2, 0.3), "FORMATION")

    e2 = wire.StateEncoder(VID, run=7)  # increasing seq: every decode is accepted
    msgs = [e2.encode(1000.0 + k * 0.01, p, v, (0.1, 0.2, 0.3), "FORMATION") for k in range(20000)]
    def decode(n):
        val = wire.StateValidator()
        for k in range(n):
            val.decode(VID, msgs[k])

    from agent.clock import ManualClock
    from agent.mavlink_link import MavlinkLink

    class _Null:
        def send(self, data):
            pass

        def recv(self):
            return []

    link = MavlinkLink(_Null(), ManualClock(1000.0), sysid=VID)
    q = (0.9998, 0.01, -0.01, 0.0099)

    def setpoint(n):
        for _ in range(n):
            link.send_attitude(q, 0.47, 1000.5)

    n1, n2 = max(10, int(5000 * LOOP_SCALE)), max(10, int(20000 * LOOP_SCALE))
    return {"control_law_us": _median_us(control, n1), "state_encode_us": _median_us(encode, n2),
            "state_decode_us": _median_us(decode, n2), "setpoint_encode_us": _median_us(setpoint, n2)}


# ----------------------------------------------------------------------------------------------- tick CPU

TICK_GAPS = {"back_to_back": (0.0, False), "after_1ms": (0.001, False), "after_10ms": (0.01, False),
             "after_10ms_spinning": (0.01, True)}


def tick_sections(scenario_path: Path, tmp: Path, flight_s: float) -> dict:
    """The sections of vehicle VID's formation ticks (bench/tick_sections.py): in a lockstep fleet back to back,
    and in a real agent process flying alone (the `flight` set-up, its CPU figure not reported: the timers add
    their own)."""
    from bench import tick_sections as ts
    from launcher.inproc import InProcFleet
    from launcher.sequence import Sequencer

    sc = load_scenario(scenario_path)
    fleet = InProcFleet(sc, scenario_path, frameless=False)  # framed, as the real-time agent's UDP link is
    try:
        with ts.installed(VID) as timer:
            Sequencer(sc, fleet, poll_s=0.1).run()
    finally:
        fleet.close()
    out = {"lockstep": timer.report()}
    flight_path, report = tmp / "sections8.toml", tmp / "sections.json"
    write(flight_path, 8, rate_hz=50.0, duration_s=600.0, fleet=sc.fleet)
    flight(flight_path, flight_s, [sys.executable, "-m", "bench.tick_sections", "--out", str(report),
                                   "--vid", str(VID), "--"])
    if not report.exists():
        raise RuntimeError("the agent under bench.tick_sections exited without writing its sections")
    out["real_time"] = json.loads(report.read_text())
    return out


def _spinner(seconds: float):
    """A function that keeps this thread busy in C for about `seconds` (calibrated here): no interpreter loop
    and no memory traffic, so what it evicts from the caches is next to nothing."""
    import collections
    import itertools

    def spin(n):
        collections.deque(itertools.repeat(None, n), maxlen=0)

    n = 100_000
    t0 = time.perf_counter()
    spin(n)
    n = max(1, int(n * seconds / max(time.perf_counter() - t0, 1e-6)))
    return lambda: spin(n)


def tick_cpu(scenario_path: Path) -> dict:
    """Thread CPU of vehicle VID's Agent.tick in a lockstep fleet, per gap slept before each of its ticks."""
    from agent.phases import Phase
    from launcher.inproc import InProcFleet
    from launcher.sequence import Sequencer

    sc = load_scenario(scenario_path)
    out = {}
    for name, (gap_s, spinning) in TICK_GAPS.items():
        # Framed MAVLink pipes: the tick does the work of a real-time agent's tick over UDP, as in earlier passes.
        fleet = InProcFleet(sc, scenario_path, frameless=False)
        agent = next(a for a in fleet.agents if a.vid == VID)
        tick, cpu_ns = agent.tick, []
        gap = _spinner(gap_s) if spinning else (lambda gap_s=gap_s: time.sleep(gap_s)) if gap_s else None

        def measured(now=None, tick=tick, gap=gap, cpu_ns=cpu_ns, agent=agent):
            if agent.phase != Phase.FORMATION:  # take-off and landing: not measured, no gap
                tick(now)
                return
            if gap is not None:
                gap()
            c0 = time.thread_time_ns()
            tick(now)
            cpu_ns.append(time.thread_time_ns() - c0)

        agent.tick = measured  # this instance only: the fleet's other agents tick unchanged
        try:
            Sequencer(sc, fleet, poll_s=0.1).run()
        finally:
            fleet.close()
        if not cpu_ns:
            raise RuntimeError(f"vehicle {VID} never ticked in its formation phase")
        out[name] = round(statistics.median(cpu_ns) / 1e3, 1)
    return out


# ----------------------------------------------------------------------------------------------- start-up


def _msgid(b: bytes) -> int | None:
    if len(b) >= 10 and b[0] == 0xFD:
        return b[7] | (b[8] << 8) | (b[9] << 16)
    if len(b) >= 6 and b[0] == 0xFE:
        return b[5]
    return None


def startup(scenario_path: Path, fleet: str) -> dict:
    """One run: airborne sim in Hold, fleet in formation, exec the agent; times in s."""
    import zenoh

    from agent.bus import lastcmd_key, zenoh_config
    from sim.testing import Client

    sc = load_scenario(scenario_path)
    sim_port, relay_port, agent_port = free_udp_port(), free_udp_port(), free_udp_port()
    sim = subprocess.Popen(sim_argv(sys.executable, str(scenario_path), [VID], {VID: (relay_port, sim_port)}),
                           stderr=subprocess.DEVNULL, preexec_fn=dies_with_this_process())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", relay_port))
    sock.settimeout(0.05)
    sim_addr, agent_addr = ("127.0.0.1", sim_port), ("127.0.0.1", agent_port)
    agent = None

    class _T:
        def send(self, data):
            sock.sendto(data, sim_addr)

        def recv(self):
            out = []
            try:
                while True:
                    out.append(sock.recv(65535))
                    sock.settimeout(0.0)
            except (BlockingIOError, TimeoutError, OSError):
                pass
            sock.settimeout(0.05)
            return out

    try:
        client = Client(_T(), VID)
        deadline = time.monotonic() + 20.0
        while not client.of_type("HEARTBEAT") and time.monotonic() < deadline:
            client.poll()
        client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        while time.monotonic() < deadline:
            client.poll()
            hb = [m for m in client.received if m.get_type() == "HEARTBEAT"]
            lp = [m for m in client.received if m.get_type() == "LOCAL_POSITION_NED"]
            if hb and lp and hb[-1].custom_mode == 0x03040000 and lp[-1].z < -0.8:
                break
        else:
            raise RuntimeError("the simulated vehicle did not reach Hold at take-off altitude")
        with zenoh.open(zenoh_config(sc.network)) as zs:
            now = time.time()
            start = wire.Command("start", "bench-start", now - 5.0, start_t=now - 4.0)
            data = wire.encode_command(start)
            qb = zs.declare_queryable(lastcmd_key(sc.fleet, 1), lambda q: q.reply(lastcmd_key(sc.fleet, 1), data))
            sock.settimeout(0.01)
            t_exec = time.monotonic()
            agent = subprocess.Popen([sys.executable, "-m", "agent.main", "--scenario", str(scenario_path),
                                      "--id", str(VID), "--mavlink", f"udpin:127.0.0.1:{agent_port}"],
                                     stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     preexec_fn=dies_with_this_process())
            first_any = first_sp = None
            end = t_exec + 15.0
            while first_sp is None and time.monotonic() < end:
                try:
                    b, addr = sock.recvfrom(65535)
                except (TimeoutError, BlockingIOError):
                    continue
                t = time.monotonic()
                if addr == sim_addr:
                    sock.sendto(b, agent_addr)
                    continue
                if first_any is None:
                    first_any = t
                sock.sendto(b, sim_addr)
                if _msgid(b) == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                    first_sp = t
            qb.undeclare()
    finally:
        for p in (agent, sim):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    p.kill()
        sock.close()
    if first_sp is None:
        raise RuntimeError("the agent sent no SET_ATTITUDE_TARGET within 15 s")
    return {"to_first_mavlink_s": first_any - t_exec, "to_first_setpoint_s": first_sp - t_exec}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.agent", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--startup-runs", type=at_least(1), default=3)
    ap.add_argument("--flight-seconds", type=at_least(0.0, float), default=10.0,
                    help="CPU of one agent in formation flight over this long (0: skip; bench/agent_flight.py)")
    ap.add_argument("--sections", action="store_true",
                    help="also time a formation tick's sections, lockstep and real time (bench/tick_sections.py)")
    ap.add_argument("--quick", action="store_true", help="1 repetition, short loops (a smoke test)")
    a = ap.parse_args(argv)
    global REPS, LOOP_SCALE
    if a.quick:
        REPS, LOOP_SCALE = 1, 0.05
    try:
        res = _measure(a)
    except RuntimeError as e:  # a sim or agent that did not get where the measurement needs it
        print(f"bench.agent: {e}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


def _measure(a) -> dict:
    speed = SpeedWindow()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench8.toml"
        fleet = f"benchagent{os.getpid()}"
        write(path, 8, rate_hz=50.0, fleet=fleet)
        res = micro(path)
        tick_path = Path(d) / "tick8.toml"
        write(tick_path, 8, rate_hz=50.0, duration_s=1.0 if a.quick else 6.0, fleet=fleet)
        res["tick_cpu_us"] = tick_cpu(tick_path)
        res["host_us"] = host_costs(LOOP_SCALE, REPS)
        runs = [startup(path, fleet) for _ in range(a.startup_runs)]
        if a.flight_seconds > 0:
            unix = {"listen": [LOCAL_LISTEN]}
            for key, intake, env, network in (("flight", "arrival", None, None), ("flight_tick", "tick", None, None),
                                              ("flight_onboard", "tick", onboard_environment(), None),
                                              ("flight_onboard_unix", "tick", onboard_environment(), unix)):
                flight_path = Path(d) / f"{key}8.toml"
                write(flight_path, 8, rate_hz=50.0, duration_s=600.0, fleet=fleet, comms={"state_intake": intake},
                      network=network)
                res[key] = flight(flight_path, 1.0 if a.quick else a.flight_seconds, agent_env=env)
        if a.sections:
            res["tick_sections"] = tick_sections(tick_path, Path(d), 1.0 if a.quick else max(a.flight_seconds, 5.0))
    res["startup_to_first_setpoint_s"] = round(statistics.median(r["to_first_setpoint_s"] for r in runs), 3)
    res["startup_to_first_mavlink_s"] = round(statistics.median(r["to_first_mavlink_s"] for r in runs), 3)
    res["startup_runs"] = [round(r["to_first_setpoint_s"], 3) for r in runs]
    res["host_speed"] = speed.result()  # before the first micro-benchmark and after the last flight
    return res


if __name__ == "__main__":
    sys.exit(main())
