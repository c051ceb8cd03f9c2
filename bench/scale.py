"""Real-time scale benchmark: N `formation-agent` + N `formation-sim` processes on this machine.

    python -m bench.scale --vehicles N --rate HZ --duration S [--json]

Flies the generated N-vehicle scenario (bench/scenario_gen.py: leader + followers with 1-3 lower-id parents)
as `formation launch` does (launcher.launch.MultiProcessFleet processes, launcher.sequence.Sequencer commands:
ready -> takeoff -> start -> land), without the recorder, at 1 kHz physics and HZ control, real time.
Measurement window: S seconds of the formation phase, starting 0.5 s after the start; then 2 s over which
the formation error is sampled (10 Hz, max over edges, mean over the samples) before landing.

Figures (all over the window):
- achieved_rate_hz: ticks / run time between two statuses of each agent; min and median over agents.
- deadline_miss_fraction: periods skipped / periods due, summed over agents.
- state_age_ms: receive time minus the sender's t of every accepted parent sample (the agents' latency probe,
  agent/probe.py, 0.1 ms bins); e2e_latency_ms: the parent's sample t -> the child's setpoint leaving it.
- cpu_percent: utime + stime from /proc/<pid>/stat, % of one core; agent and sim means per vehicle (a process
  of K vehicles' agents or sims counts its CPU / K for each), total of all of them; agent_by_parents, the mean
  agent CPU by parent count, only with one agent per process (null otherwise: a process of K cannot be split).
- rss_mb: VmRSS at the end of the window, max over agent processes and over sim processes.
- zenoh_baseline_us: a bare Zenoh pub/sub pair (bench/zenoh_pair.py) of two more processes at HZ, same window.
- topology (`--topology`): "mesh", every session a Zenoh peer of every other (the launcher's default), or
  "router", every session (agents, operator, the baseline pair) a client of one `formation router` process,
  whose CPU is in the total and in router_cpu_percent. "auto" (default): the mesh up to 16 vehicles.
- zenoh_link (`--zenoh-link`): the launcher's, "tcp" (loopback ports; the default) or "unix" (each session on a
  Unix domain socket). The baseline pair takes the run's [network], so it goes over the same links.
- in_formation: vehicles whose last status at the window's end shows them flying the formation (phase FORMATION,
  not degraded, no failsafe). Below N, the other figures are not a working fleet's: a saturated machine keeps the
  agents' rate and the age of the samples that do arrive while others are dropped, and agents hold for lost parents.
- tick_stagger_ms: the agents' [comms] tick_stagger_ms as flown (`--tick-stagger-ms`; by default the launcher's,
  parents first 1 ms apart; 0: each agent from its own start).
- host_steal_percent: what the VM's host took from this machine's CPUs over the window (bench/host_steal.py);
  host_speed: how fast this host ran interpreted Python and compiled code just before and just after the window
  (bench/host_speed.py), to read the run against the hour it ran in.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from agent.formation import FormationPlan
from bench.host_speed import SpeedWindow
from bench.host_steal import CLK_TCK, StealWindow
from bench.scenario_gen import write
from bench.sim_kernel import ensure_aot_kernel
from launcher.argtypes import at_least, positive
from launcher.launch import MAX_ID, ZENOH_LINKS, LaunchError, LaunchOptions, MultiProcessFleet, prepare, zenoh_link_of
from launcher.metrics import edge_errors_now
from launcher.sequence import RunAborted, Sequencer
from launcher.supervise import Supervisor

WINDOW_LEAD_S = 0.5
ROUTER_ABOVE = 16  # --topology auto: a peer mesh up to this many vehicles, one router beyond
ERROR_S = 2.0


def cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def cpu_and_time_s(pid: int) -> tuple[float, float]:
    """(cpu_s(pid), the monotonic time just after it was read)."""
    return cpu_s(pid), time.monotonic()


def cpu_percent(before: tuple[float, float], after: tuple[float, float]) -> float:
    """% of one core between two cpu_and_time_s readings of one process, over that process's own interval, not the
    window's: on a saturated machine this process may take long over reading ~100 processes' /proc files, and a
    process read early in the first pass and late in the second then had more time than the window's span to run.
    That is the likeliest reading of a 32-vehicle run of 2026-12-23 that summed to 231 % of the 2 cores, with every
    process's share 1.2-1.3x the same configuration's in other runs."""
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def has_environment(pid: int, name: str) -> bool:
    """Whether process pid was started with the variable `name` in its environment."""
    return any(e.startswith(name.encode() + b"=") for e in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0"))


def thread_cpu_ns(pid: int) -> dict[int, tuple[str, int]]:
    """tid -> (thread name, CPU ns so far) of every thread of pid. The main thread is named "main", and the other
    threads that Python started "python": on Linux they keep the process's name (python, python3, python3.11:
    whatever the interpreter was started as), where Zenoh's are named by their runtime (rx-0, net-0, ...)."""
    try:
        proc_name = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return {}
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            ns = int((task / "schedstat").read_text().split()[0])
            name = "main" if int(task.name) == pid else (task / "comm").read_text().strip()
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
        out[int(task.name)] = ("python" if name == proc_name else name, ns)
    return out


def worker_threads(pid: int) -> list[str]:
    """The names of process pid's threads but its main one, sorted (Zenoh's: "net-0", "rx-1", ...)."""
    return sorted(name for tid, (name, _) in thread_cpu_ns(pid).items() if tid != pid)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def sims_on_kernel(logs: Path, backend: str) -> int:
    """Simulated vehicles whose formation-sim announced `backend` ("formation-sim: vehicle N udp ... kernel K", one
    line per vehicle of the process): what the sims ran, not what they were asked to."""
    n = 0
    for f in [*logs.glob("sim-*.log"), *logs.glob("sims-*.log")]:  # "sim-7", or "sims-2-3" for a group
        n += sum(line.startswith("formation-sim: vehicle ") and line.rstrip().endswith(f" kernel {backend}")
                 for line in f.read_text(errors="replace").splitlines())
    return n


class BenchFleet(MultiProcessFleet):
    """The launcher's multi-process fleet without the recorder, agents with the latency probe on."""

    sim_kernel = "python"  # what runs the sims' inner loop (sim.kernel: python, numba, aot; FORMATION_SIM_KERNEL)
    # More variables for the vehicles' processes, not the router (--onboard-agents); the sims have no Zenoh session.
    vehicle_env: dict[str, str] = {}

    def start_processes(self) -> None:
        from launcher.operator import Operator

        py = sys.executable
        scen = str(self.out / "scenario.toml")
        env = {"FORMATION_EPOCH": repr(self.epoch), "FORMATION_SPEED": repr(self.opts.speed),
               "PYTHONUNBUFFERED": "1", "FORMATION_PROBE": "1",
               "FORMATION_SIM_NUMBA": "0", "FORMATION_SIM_KERNEL": self.sim_kernel}
        clock_args = ["--epoch", repr(self.epoch), "--speed", repr(self.opts.speed)]
        if self.opts.router:
            self._start_router(py, env)  # at the launcher's ROUTER_NICE
        self.operator = Operator(self.sc.fleet, self.clock, self.sc.network, watch_states=False)
        self._start_vehicles(py, scen, {**env, **self.vehicle_env}, clock_args)


def _hist_diff(a: dict | None, b: dict | None) -> dict[int, int]:
    a, b = a or {}, b or {}
    out = {}
    for k, n in b.items():
        d = n - a.get(k, 0)
        if d > 0:
            out[int(k)] = d
    return out


def hist_stats_ms(h: dict[int, int], bin_ms: float = 0.1) -> dict:
    """p50 / p99 / max of a binned histogram (bin centres; max = the top edge of the last bin)."""
    total = sum(h.values())
    if total == 0:
        return {"p50": None, "p99": None, "max": None}
    keys = sorted(h)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99)):
        target = q * total
        acc = 0
        for k in keys:
            acc += h[k]
            if acc >= target:
                out[name] = round((k + 0.5) * bin_ms, 2)
                break
    out["max"] = round((keys[-1] + 1) * bin_ms, 2)
    return out


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def topology_for(n: int, topology: str = "auto") -> str:
    """"mesh" (every session a peer of every other: N(N-1)/2 links) or "router" (every session a client of one
    `formation router`: N links); "auto" picks the mesh up to ROUTER_ABOVE vehicles."""
    if topology == "auto":
        return "router" if n > ROUTER_ABOVE else "mesh"
    return topology


def run(n: int, rate_hz: float, duration_s: float, port_offset: int = 5000, log=None,
        error_s: float = ERROR_S, topology: str = "auto", keep_logs: str | None = None,
        sim_kernel: str = "python", sims_per_process: int = 1, pin_cpus: bool = False,
        agents_per_process: int = 1, onboard_agents: bool = False, tick_stagger_ms: float | None = None,
        zenoh_link: str | None = None) -> dict:
    log = log or (lambda msg: None)
    topology = topology_for(n, topology)
    if sim_kernel == "numba":
        from sim import kernel

        if not kernel.enable_numba():
            raise RuntimeError("--sim-kernel numba needs numba (pip install -e '.[fast]')")
        kernel.warm_up()  # compiles into numba's on-disk cache once, so N sims only load it
    elif sim_kernel == "aot":
        ensure_aot_kernel()
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as d:
        d = Path(d)
        src = d / "gen.toml"
        fleet_name = f"bench{os.getpid()}"
        # Every process here reads the same host clock: the agents' clock-offset check (NTP-style pings) can only
        # see load-induced asymmetric delays, which reach 20-30 ms at 32+ vehicles on 2 cores; do not let them
        # refuse the start.
        comms = {"max_clock_offset_ms": 1000.0}
        if onboard_agents:  # the onboard unit's settings: the states taken at the tick (so their age is taken there)
            comms["state_intake"] = "tick"
        if tick_stagger_ms is not None:  # [comms] tick_stagger_ms; None: the launcher's (parents first, 1 ms apart)
            comms["tick_stagger_ms"] = tick_stagger_ms
        write(src, n, rate_hz=rate_hz, duration_s=WINDOW_LEAD_S + duration_s + error_s + 1.0, fleet=fleet_name,
              comms=comms)
        # The launcher's --router: the run's scenario then makes every session a client of that router.
        opts = LaunchOptions(scenario=str(src), out=str(d / "run"), port_offset=port_offset, quiet=True,
                             router=topology == "router", sims_per_process=sims_per_process,
                             agents_per_process=agents_per_process, pin_cpus=pin_cpus, zenoh_link=zenoh_link)
        sc, out = prepare(opts)
        plan = FormationPlan(sc)
        sup = Supervisor(out / "logs")
        fleet = BenchFleet(sc, out, opts, sup)
        fleet.sim_kernel = sim_kernel
        if onboard_agents:
            from bench.agent_flight import onboard_environment  # here: bench.agent_flight imports this module

            fleet.vehicle_env = onboard_environment()
        zkey = f"bench/{fleet_name}/zenoh_pair"
        zfile = d / "zenoh_pair.json"
        try:
            t_launch = time.monotonic()
            fleet.start_processes()
            zargs = ["--scenario", str(out / "scenario.toml")]  # the run's links: Unix sockets or TCP, mesh or router
            py = sys.executable
            zsub = sup.spawn("zenoh-sub", [py, "-m", "bench.zenoh_pair", "sub", "--key", zkey, "--out", str(zfile)]
                             + zargs)
            zpub = sup.spawn("zenoh-pub", [py, "-m", "bench.zenoh_pair", "pub", "--key", zkey, "--rate",
                                           repr(rate_hz)] + zargs)
            seq = Sequencer(sc, fleet)
            seq.wait_until("every agent ready", lambda s: all(s.get(i, {}).get("ready") for i in seq.ids),
                           60.0 + 2.0 * n)
            log(f"{n} vehicles ready after {time.monotonic() - t_launch:.1f} s")
            seq.command("takeoff")
            seq.wait_until("every vehicle READY", seq.all_in(seq.ids, "READY"), 60.0)
            start_t = fleet.now() + 1.0
            seq.command("start", start_t=start_t)
            log("formation started")
            # ~0.2 s of this process's CPU, in the lead before the window (and again just after it)
            speed = SpeedWindow()
            _sleep_until(fleet, start_t + WINDOW_LEAD_S)
            agents = {c.name: c.pid for c in fleet.children_by_role["agent"]}
            sims = {c.name: c.pid for c in fleet.children_by_role["sim"]}
            others = [c.pid for c in fleet.children_by_role["router"]]  # its routing is the fleet's cost too
            st0, _ = fleet.snapshot()
            c0 = {pid: cpu_and_time_s(pid) for pid in [*agents.values(), *sims.values(), *others]}
            stolen = StealWindow()
            wall0 = time.time()
            _sleep_until(fleet, start_t + WINDOW_LEAD_S + duration_s)
            c1 = {pid: cpu_and_time_s(pid) for pid in c0}
            steal_percent = stolen.percent()
            wall1 = time.time()
            st1, _ = fleet.snapshot()
            host_speed = speed.result()
            rss_a = max(rss_mb(p) for p in agents.values())
            runtime_set = sum(has_environment(p, "ZENOH_RUNTIME") for p in agents.values())
            router_threads = worker_threads(others[0]) if others else None
            rss_s = max(rss_mb(p) for p in sims.values())
            on_kernel = sims_on_kernel(out / "logs", sim_kernel)
            err = _final_error(fleet, sc, plan, start_t, error_s)
            log(f"window done; final formation error {err}")
            problems = fleet.problems()
            seq.land(40.0)
        except BaseException:
            if keep_logs:  # the temporary run folder goes away: keep the children's logs for the post-mortem
                shutil.copytree(out / "logs", Path(keep_logs), dirs_exist_ok=True)
                log(f"logs kept in {keep_logs}")
            raise
        finally:
            for z in ("zsub", "zpub"):
                if z in locals():
                    sup.stop([locals()[z]])
            fleet.stop()
            sup.stop()
        cpu = {pid: cpu_percent(c0[pid], c1[pid]) for pid in c0}
        rates, ticks, misses = [], 0, 0
        age, e2e = {}, {}
        for vid in sc.ids:
            a, b = st0.get(vid), st1.get(vid)
            if a is None or b is None or b["t"] <= a["t"]:
                continue
            dticks = b["loop"]["ticks"] - a["loop"]["ticks"]
            dmiss = b["loop"]["deadline_misses"] - a["loop"]["deadline_misses"]
            rates.append(dticks / (b["t"] - a["t"]))
            ticks += dticks
            misses += dmiss
            for h, key in ((age, "age"), (e2e, "e2e")):
                for k, v in _hist_diff((a.get("probe") or {}).get(key), (b.get("probe") or {}).get(key)).items():
                    h[k] = h.get(k, 0) + v
        # Flying the formation at the window's end, by each vehicle's last status: a saturated fleet keeps its rate
        # and its fresh samples' age while its agents lose parents (samples dropped on the way) and hold.
        in_formation = sum(1 for vid in sc.ids if (b := st1.get(vid)) is not None and flying_formation(b))
        zrows = json.loads(zfile.read_text()) if zfile.exists() else []
        zlat = [lat * 1e6 for t, lat in zrows if wall0 <= t <= wall1]
        age_s, e2e_s = hist_stats_ms(age), hist_stats_ms(e2e)

        def per_vehicle(pids) -> float:
            pids = list(pids)
            return round(sum(cpu[p] for p in pids) / sum(len(fleet.vehicles_of[p]) for p in pids), 2)

        res = {
            "vehicles": n, "rate_hz": rate_hz, "duration_s": duration_s,
            "achieved_rate_hz": {"min": round(min(rates), 2) if rates else None,
                                 "p50": round(statistics.median(rates), 2) if rates else None},
            "deadline_miss_fraction": round(misses / (ticks + misses), 5) if ticks + misses else None,
            "state_age_ms": age_s,
            "e2e_latency_ms": {"p50": e2e_s["p50"], "p99": e2e_s["p99"]},
            # per vehicle: a process of K vehicles counts K times its CPU / K
            "cpu_percent": {"agent_mean": per_vehicle(agents.values()), "sim_mean": per_vehicle(sims.values()),
                            "total": round(sum(cpu.values()), 1),
                            # the "one agent with 3 parents" target's own figure: agent CPU by its parent count
                            "agent_by_parents": _by_parents(sc, {p: fleet.vehicles_of[p] for p in agents.values()}, cpu)
                            if agents_per_process == 1 else None},
            "rss_mb": {"agent_max": round(rss_a, 1), "sim_max": round(rss_s, 1)},
            "zenoh_baseline_us": {"one_way_p50": round(_pct(zlat, 0.5), 1) if zlat else None,
                                  "one_way_p99": round(_pct(zlat, 0.99), 1) if zlat else None},
            "formation_error_final_m": None if err is None else round(err, 4),
            "topology": topology, "zenoh_link": zenoh_link_of(opts),
            "sim_kernel": sim_kernel,
            "sims_per_process": sims_per_process, "agents_per_process": agents_per_process, "pin_cpus": pin_cpus,
            # what the agents ran with: their scenario's intake, and how many had the unit's Zenoh runtime
            "onboard_agents": onboard_agents, "agent_state_intake": sc.comms.state_intake,
            "tick_stagger_ms": sc.comms.tick_stagger_ms,
            "agents_with_zenoh_runtime": runtime_set,
            # simulated vehicles whose sim process said it runs that kernel (its first stderr lines)
            "sim_vehicles_on_kernel": on_kernel,
            # agents whose statuses bracket the window (the rate, miss and probe figures are theirs), and processes
            # that exited meanwhile: a run with fewer than N or any exit is not a whole fleet's figure
            "agents_reporting": len(rates), "exited": len(problems), "in_formation": in_formation,
            "router_cpu_percent": round(sum(cpu[p] for p in others), 2) if others else None,  # in the total
            # the router's threads (launcher.launch.router_environment: Zenoh's runtimes handed over to "net")
            "router_threads": router_threads,
            # what the VM's host took from this machine's CPUs over the window, % of one core (bench/host_steal.py)
            "host_steal_percent": steal_percent,
            # the host's interpreter and compiled-code speed, before and after the window (bench/host_speed.py)
            "host_speed": host_speed,
        }
        log("cpu % per agent process: " + ", ".join(f"{name}: {cpu[pid]:.2f}" for name, pid in agents.items()))
        log("cpu % per sim process: " + ", ".join(f"{name}: {cpu[pid]:.2f}" for name, pid in sims.items()))
        if len(rates) < n or problems:
            log(f"warning: statuses of {len(rates)}/{n} agents; problems: {problems}")
        if in_formation < n:
            log(f"warning: {n - in_formation} of {n} vehicles not flying the formation at the window's end "
                "(holding for lost parents, or not started)")
        return res


def flying_formation(status: dict) -> bool:
    """An agent's status says it flies the formation: phase FORMATION, not degraded (holding), no failsafe."""
    return status.get("phase") == "FORMATION" and status.get("degraded") is None and status.get("failsafe") is None


def _by_parents(sc, agent_vehicles: dict[int, list[int]], cpu: dict[int, float]) -> dict[str, float]:
    """Mean CPU % of the agent processes of one vehicle with k parents, by k (a string: a JSON key); the leader has
    none. agent_vehicles: agent process pid -> its vehicles (one each here)."""
    groups: dict[int, list[float]] = {}
    for pid, (vid,) in agent_vehicles.items():
        groups.setdefault(len(sc.parents(vid)), []).append(cpu[pid])
    return {str(k): round(statistics.mean(v), 2) for k, v in sorted(groups.items())}


def _sleep_until(fleet, t: float) -> None:
    while True:
        left = t - fleet.now()
        if left <= 0:
            return
        time.sleep(min(left, 0.2))


def _final_error(fleet, sc, plan, start_t: float, seconds: float) -> float | None:
    """Mean over 10 Hz samples of the max edge error, from the vehicles' latest published states.

    The states come through a ring drained every sample, not a callback: under saturation zenoh-python's
    callback queue falls behind, and the error would be computed from positions seconds old."""
    import msgpack
    import zenoh

    latest: dict[int, tuple] = {}
    sub = fleet.operator._session.declare_subscriber(f"formation/{sc.fleet}/vehicle/*/state",
                                                      zenoh.handlers.RingChannel(8 * len(sc.vehicles)))
    try:
        time.sleep(0.2)
        errs = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            while (sample := sub.try_recv()) is not None:
                try:
                    m = msgpack.unpackb(sample.payload.to_bytes())
                    latest[int(m["id"])] = tuple(m["p"])
                except Exception:
                    pass
            e = edge_errors_now(sc, plan, latest, fleet.now() - start_t)
            if len(e) == len(sc.edges):
                errs.append(max(x[2] for x in e))
            time.sleep(0.1)
    finally:
        sub.undeclare()
    return statistics.mean(errs) if errs else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.scale", description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=at_least(1, hi=MAX_ID), default=16)
    ap.add_argument("--rate", type=at_least(1.0, float, 1000.0), default=100.0, help="control rate, Hz")
    ap.add_argument("--duration", type=positive(), default=20.0, help="measurement window, s")
    ap.add_argument("--port-offset", type=at_least(0), default=5000,
                    help="shifts the MAVLink ports (default 5000: below the ephemeral range 32768+)")
    ap.add_argument("--error-s", type=at_least(0.0, float), default=ERROR_S,
                    help="formation error sampling after the window, s")
    ap.add_argument("--topology", choices=("auto", "mesh", "router"), default="auto",
                    help=f"Zenoh topology: peer mesh, one router, or auto (mesh up to {ROUTER_ABOVE} vehicles)")
    ap.add_argument("--keep-logs", metavar="DIR", help="on a failed run, copy the processes' logs to DIR")
    ap.add_argument("--sim-kernel", choices=("python", "numba", "aot"), default="python",
                    help="what runs the sims' inner loop: plain Python, numba's JIT (the 'fast' extra), or the module "
                    "compiled ahead of time (`formation-sim --build-kernel`; built here first if missing)")
    ap.add_argument("--sim-numba", action="store_const", const="numba", dest="sim_kernel",
                    help="the same as --sim-kernel numba")
    ap.add_argument("--sims-per-process", type=at_least(1), default=1, metavar="K",
                    help="K simulated vehicles per formation-sim process (default 1: a sim per vehicle)")
    ap.add_argument("--agents-per-process", type=at_least(1), default=1, metavar="K",
                    help="K vehicles' agents per formation-agent process (default 1: an agent per vehicle)")
    ap.add_argument("--pin-cpus", action="store_true", help="vehicle i's agent and sim on CPU (i - 1) mod CPUs")
    ap.add_argument("--onboard-agents", action="store_true",
                    help="the agents as the onboard unit runs them: state_intake \"tick\" and its ZENOH_RUNTIME")
    ap.add_argument("--tick-stagger-ms", type=at_least(0.0, float), default=None, metavar="MS",
                    help="the scenario's [comms] tick_stagger_ms (default: the launcher's, parents first 1 ms apart; "
                    "0: each agent ticks from its own start)")
    ap.add_argument("--zenoh-link", choices=ZENOH_LINKS, default=None,
                    help="the sessions' links, as `formation launch --zenoh-link` (default: the launcher's, tcp)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        res = run(a.vehicles, a.rate, a.duration, a.port_offset,
                  log=None if a.json else (lambda m: print(f"[bench.scale] {m}", file=sys.stderr, flush=True)),
                  error_s=a.error_s, topology=a.topology, keep_logs=a.keep_logs, sim_kernel=a.sim_kernel,
                  sims_per_process=a.sims_per_process, pin_cpus=a.pin_cpus,
                  agents_per_process=a.agents_per_process, onboard_agents=a.onboard_agents,
                  tick_stagger_ms=a.tick_stagger_ms, zenoh_link=a.zenoh_link)
    except LaunchError as e:  # refused before anything started
        print(f"bench.scale: {e}", file=sys.stderr)
        return 2
    except (RunAborted, RuntimeError) as e:
        print(f"bench.scale: {a.vehicles} vehicles at {a.rate:g} Hz did not fly: {e}", file=sys.stderr)
        return 1
    print(json.dumps(res) if a.json else json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
