"""`formation launch`: fly a whole scenario on this machine and leave log, report and figures in DIR.

Multi-process (default): one `formation-sim` per physical vehicle, one `formation-agent` per vehicle, and the
recorder, all on the shared run clock (epoch + speed handed to each child); the launcher itself only starts
processes and sends the operator's broadcasts, as a person with `formation cmd` would. `--inproc` runs the
same agents and physics in one process in lockstep (see launcher/inproc.py).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from agent.scenario import (
    LOCAL_LISTEN,
    LOCAL_SOCKET_DIR,
    MAX_VEHICLE_ID,
    UNIX_PREFIX,
    Scenario,
    ScenarioError,
    build_scenario,
    load_raw,
)
from launcher.check import analyse, explain
from launcher.sequence import RunAborted, Sequencer, Timeline
from launcher.supervise import Supervisor, tail

AGENT_PORT_BASE = 14540  # PX4 SITL convention: the offboard client of instance n listens on 14540 + n
SIM_PORT_BASE = 14580  # ... and PX4 instance n binds 14580 + n
MAX_ID = MAX_VEHICLE_ID
# What an agent gets when the launcher dies (SIGKILLed, crashed): SIGKILL, not SIGTERM. The simulators get
# SIGTERM and exit at once, so an agent's landing on exit has nothing left to land. It was chosen when agents
# were left as orphans after that SIGTERM (twice in six clean-clone CI runs): the burst of SIGTERMs one death
# sends (once per launcher thread the child is passed on to) re-entered the agent's handler, which deadlocked in
# threading.Event.set. agent/signals.py has fixed that; SIGKILL stays, as nothing is lost by it. The recorder
# keeps SIGTERM: it must close the log. A launcher that stops normally still sends SIGINT / SIGTERM first
# (Supervisor.stop); a deployed agent is not its child.
AGENT_DEATH_SIGNAL = signal.SIGKILL
ROUTER_PORT = 7447  # --router: Zenoh's default router port (+ --port-offset)
# A multi-process run's agents tick parents first, this many ms of wall time apart ([comms] tick_stagger_ms, in run
# clock ms: x --speed), unless the scenario sets it: on one machine a parent's state reaches its children within a
# fraction of a millisecond, so each child uses its parents' states of the same period (docs/PERFORMANCE.md, "Scale").
LAUNCH_TICK_STAGGER_WALL_MS = 1.0
# --router on one machine: the router's priority (nice, and its session's autogroup). Nice -10 is ~9x the weight of
# a default session; the router needs 10-15 % of a core at 32 vehicles @ 50 Hz, so it takes no more than it uses.
ROUTER_NICE = -10
# --port-offset moves the MAVLink ports (AGENT_PORT_BASE up to two MAX_ID ranges above it) and the router's port.
PORT_OFFSET_RANGE = (1024 - min(ROUTER_PORT, AGENT_PORT_BASE), 65535 - (AGENT_PORT_BASE + 2 * MAX_ID))


def mavlink_ports(vid: int, max_vid: int, offset: int = 0) -> tuple[int, int]:
    """(agent port, sim port) of vehicle vid: PX4 SITL's 14540 + n / 14580 + n (n = vid - 1) while every id is
    <= 40; beyond that the two ranges would overlap, so the sims move above every possible agent port."""
    n = vid - 1
    sim_base = SIM_PORT_BASE if max_vid <= 40 else AGENT_PORT_BASE + MAX_ID
    return AGENT_PORT_BASE + n + offset, sim_base + n + offset


@dataclass(frozen=True)
class LaunchOptions:
    scenario: str
    out: str | None = None
    speed: float = 1.0
    inproc: bool = False
    overrides: tuple[str, ...] = ()
    force: bool = False
    overwrite: bool = False
    port_offset: int = 0  # shifts every MAVLink port (two runs side by side)
    quiet: bool = False
    secure: str | None = None  # fleet keys folder: mTLS + access control through a fleet router
    router: bool = False  # every session a client of one local `formation router` instead of a peer mesh
    workers: int = 1  # --inproc: the lockstep run split over this many processes (launcher/inproc_workers.py)
    sims_per_process: int = 1  # simulated vehicles per formation-sim process (sim/main.py: shared wake-ups)
    agents_per_process: int = 1  # vehicles' agents per formation-agent process (agent/main.py: shared wake-ups)
    pin_cpus: bool = False  # each vehicle's agent and sim on one CPU (vehicle_cpus)
    # The processes' Zenoh links on this machine (ZENOH_LINKS): "tcp" or "unix"; None is the default, "tcp".
    zenoh_link: str | None = None
    extra_agent_args: tuple[str, ...] = field(default_factory=tuple)


# `--zenoh-link`: how the sessions of a multi-process run on this machine meet. "tcp" (the default): on loopback ports.
# "unix": every session listens on a Unix domain socket of its own in agent.scenario.LOCAL_SOCKET_DIR (the router of
# `--router` on one named after its port). A scenario's own `[network] listen` is kept either way. What unix changes
# (docs/PERFORMANCE.md, twenty-third pass): one agent alone takes 0.3-0.5 points of a core less (24 alternated rounds),
# the router of 32 @ 50 Hz ~1.5 points less; but the peer mesh of 16 @ 100 Hz had a longer state-age tail in 7 of 9
# alternated rounds and no CPU saved, so the targets' fleets stay on TCP until a quicker hour tells them apart.
ZENOH_LINKS = ("tcp", "unix")


class LaunchError(RuntimeError):
    """Refused before anything started (exit 2)."""


def _check_options(opts: LaunchOptions) -> None:
    """The options that cannot go together or are out of range, refused before anything is read or written (the
    CLI and bench.scale share them)."""
    if opts.workers < 1:
        raise LaunchError(f"--workers must be >= 1, got {opts.workers}")
    if opts.workers != 1 and not opts.inproc:
        raise LaunchError("--workers splits the lockstep run (--inproc) over processes; add --inproc")
    if opts.sims_per_process < 1:
        raise LaunchError(f"--sims-per-process must be >= 1, got {opts.sims_per_process}")
    if opts.inproc and opts.sims_per_process != 1:
        raise LaunchError("--sims-per-process groups the simulator processes of a multi-process run; --inproc has "
                          "none")
    if opts.agents_per_process < 1:
        raise LaunchError(f"--agents-per-process must be >= 1, got {opts.agents_per_process}")
    if opts.inproc and opts.agents_per_process != 1:
        raise LaunchError("--agents-per-process groups the agent processes of a multi-process run; --inproc has "
                          "none")
    if opts.inproc and opts.pin_cpus:
        raise LaunchError("--pin-cpus places the processes of a multi-process run; --inproc has none")
    if opts.secure and opts.inproc:
        raise LaunchError("--secure secures the network between processes; it has no meaning with --inproc")
    if opts.router and opts.secure:
        raise LaunchError("--router with --secure: a secure run already goes through its fleet router")
    if opts.router and opts.inproc:
        raise LaunchError("--router is for the multi-process run; --inproc has no network")
    if opts.zenoh_link is not None:
        if opts.zenoh_link not in ZENOH_LINKS:
            raise LaunchError(f"--zenoh-link must be one of {', '.join(ZENOH_LINKS)}, got {opts.zenoh_link!r}")
        if opts.inproc:
            raise LaunchError("--zenoh-link chooses the links between processes; --inproc has no network")
        if opts.secure:
            raise LaunchError("--zenoh-link with --secure: a secure run's links are the TLS endpoints of its keys")
    lo, hi = PORT_OFFSET_RANGE
    if not lo <= opts.port_offset <= hi:
        raise LaunchError(f"--port-offset must be {lo}..{hi} (every port it moves within 1024..65535), got "
                          f"{opts.port_offset}")


def prepare(opts: LaunchOptions) -> tuple[Scenario, Path]:
    """Validate, check convergence, create DIR and write DIR/scenario.toml. Nothing is started or overwritten
    when this fails."""
    _check_options(opts)
    raw = load_raw(opts.scenario, opts.overrides)
    if opts.router:
        # The run folder's scenario.toml then says how this run was wired.
        raw = {**raw, "network": {"mode": "client", "listen": [], "connect": [router_endpoint(opts)],
                                  "multicast": False}}
    elif _unix_links(opts):
        network = raw.get("network")
        network = network if isinstance(network, dict) else {}
        if "listen" not in network and network.get("mode", "peer") == "peer":  # a listen of the scenario's own stays
            raw = {**raw, "network": {**network, "listen": [LOCAL_LISTEN]}}
    comms = raw.get("comms") or {}
    if not opts.inproc and "tick_stagger_ms" not in comms:  # the lockstep ticks parents first by its own order
        raw = {**raw, "comms": {**comms, "tick_stagger_ms": LAUNCH_TICK_STAGGER_WALL_MS * opts.speed}}
    sc = build_scenario(raw, opts.scenario)
    _check_sim_sections(raw, opts.scenario, sc)
    result = analyse(sc)
    if not result["configured"]["converges"] and not opts.force:
        reasons = "; ".join(explain(sc, result)) or "the configured gains do not converge"
        raise LaunchError(f"{opts.scenario}: refusing to fly: {reasons} (formation check explains; --force flies "
                          "anyway)")
    if not opts.speed > 0 or opts.speed > 50:
        raise LaunchError(f"--speed must be in (0, 50], got {opts.speed:g}")
    out = Path(opts.out) if opts.out else Path("runs") / f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if out.exists() and any(out.iterdir()) and not opts.overwrite:
        raise LaunchError(f"{out}: output folder exists and is not empty (choose another --out, or --overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(tomli_w.dumps(raw), encoding="utf-8")
    return sc, out


def zenoh_link_of(opts: LaunchOptions) -> str:
    """The run's `--zenoh-link`, its default filled in."""
    return opts.zenoh_link or ZENOH_LINKS[0]


def _unix_links(opts: LaunchOptions) -> bool:
    return not opts.inproc and not opts.secure and zenoh_link_of(opts) == "unix"


def router_endpoint(opts: LaunchOptions) -> str:
    """Where `--router` runs the fleet's router: Zenoh's usual port, moved with --port-offset; with Unix links, a
    socket named after that port (two runs side by side keep theirs apart the same way)."""
    port = ROUTER_PORT + opts.port_offset
    if _unix_links(opts):
        return f"{UNIX_PREFIX}{LOCAL_SOCKET_DIR}/router-{port}.sock"
    return f"tcp/127.0.0.1:{port}"


def _check_sim_sections(raw: dict, source: str, sc: Scenario) -> None:
    """The simulator reads [sim] and the vehicles' model/disturbance itself; check them before starting."""
    try:
        from sim.config import load_vehicle_config
    except ImportError:  # the simulator is optional on a companion computer
        return
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(tomli_w.dumps(raw))
        tmp = f.name
    try:
        for v in sc.vehicles:
            if v.role != "virtual":
                try:
                    load_vehicle_config(tmp, v.id)
                except Exception as exc:  # the sim's own one-line error
                    raise ScenarioError(str(exc).replace(tmp, source)) from None
    finally:
        os.unlink(tmp)


# ------------------------------------------------------------------------------------------ multi-process


def sim_groups(vehicles, per_process: int, n_cpus: int = 1) -> list[list[int]]:
    """The simulated (non-virtual) vehicles' ids, in id order, in groups of per_process: one formation-sim
    process each (one, the PX4 SITL shape, by default). With n_cpus > 1 (--pin-cpus) a group only holds vehicles
    of one CPU (vehicle_cpus), so the process can be pinned with their agents."""
    return id_groups([v.id for v in vehicles if v.role != "virtual"], per_process, n_cpus)


def agent_groups(vehicles, per_process: int, n_cpus: int = 1) -> list[list[int]]:
    """Every vehicle's id (virtual leaders included: they have an agent), grouped as sim_groups groups the sims."""
    return id_groups([v.id for v in vehicles], per_process, n_cpus)


def id_groups(ids: list[int], per_process: int, n_cpus: int = 1) -> list[list[int]]:
    out = []
    for cpu in range(n_cpus):
        mine = [vid for vid in ids if (vid - 1) % n_cpus == cpu]
        out += [mine[i:i + per_process] for i in range(0, len(mine), per_process)]
    return sorted(out)


def sim_argv(py: str, scen: str, ids: list[int], ports: dict[int, tuple[int, int]]) -> list[str]:
    """formation-sim for the vehicles `ids`; ports[vid] = (its agent's port, its own port) on 127.0.0.1."""
    argv = [py, "-m", "sim.main", "--scenario", scen]
    for vid in ids:
        argv += ["--id", str(vid)]
    for vid in ids:
        argv += ["--bind", f"127.0.0.1:{ports[vid][1]}"]
    for vid in ids:
        argv += ["--remote", f"127.0.0.1:{ports[vid][0]}"]
    return argv


def agent_environment(env: dict[str, str], ids: list[int], inherited: dict[str, str] | None = None) -> dict[str, str]:
    """The variables an agent process of the vehicles `ids` is given on top of this process's environment
    (`inherited`, default os.environ): `env`, and for one vehicle the onboard unit's ZENOH_RUNTIME (Zenoh's runtimes
    on one thread, agent.bus.ONE_AGENT_ZENOH_RUNTIME), unless ZENOH_RUNTIME is set already (the user's wins)."""
    from agent.bus import ONE_AGENT_ZENOH_RUNTIME  # not at import: agent.bus loads Zenoh

    return _with_zenoh_runtime(env, ONE_AGENT_ZENOH_RUNTIME, inherited) if len(ids) == 1 else env


# The launcher's router runs Zenoh's runtimes handed over to one; with up to this many agent sessions on one worker
# thread, above it on two. With an agent process per vehicle, a router of one worker stalled in 8 of 9 runs at 64
# and in 1 of 4 at 48 (twenty-fifth pass: ~5 % of a core, every state 65-100 ms old, the bare Zenoh pair's one-way
# p50 54-80 ms), and with two workers none of 10 did; at 32 one worker took ~4 points less than two, with every
# state on time in dozens of runs since the twentieth pass (docs/PERFORMANCE.md, "Scale"). Likely Zenoh's blocking
# push into a full tx queue holding the only worker that drains it (eclipse-zenoh/zenoh#1876); not proven here.
ROUTER_ONE_WORKER_SESSIONS = 32


def router_environment(env: dict[str, str], agent_sessions: int, inherited: dict[str, str] | None = None
                       ) -> dict[str, str]:
    """The variables the launcher's own router (`--router`, `--secure`) is given on top of this process's environment:
    `env`, and Zenoh's runtimes handed over to one, unless ZENOH_RUNTIME is set already: of one worker thread
    (agent.bus.ONE_AGENT_ZENOH_RUNTIME) for up to ROUTER_ONE_WORKER_SESSIONS agent processes, of two beyond. That
    router shares this one machine with every vehicle's processes, and so it routes a 32 @ 50 Hz fleet for ~14 % of a
    core instead of ~19 % (docs/PERFORMANCE.md, twentieth pass). A fleet router on a machine of its own (`formation
    router`, deploy/formation-router.service) keeps Zenoh's worker threads."""
    from agent.bus import ONE_AGENT_ZENOH_RUNTIME  # not at import: agent.bus loads Zenoh

    runtime = ONE_AGENT_ZENOH_RUNTIME
    if agent_sessions > ROUTER_ONE_WORKER_SESSIONS:
        runtime = runtime[:-1] + ", net: (worker_threads: 2))"
    return _with_zenoh_runtime(env, runtime, inherited)


def _with_zenoh_runtime(env: dict[str, str], runtime: str, inherited: dict[str, str] | None) -> dict[str, str]:
    """`env` with ZENOH_RUNTIME = `runtime`, unless ZENOH_RUNTIME is in it or in `inherited` (default os.environ)
    already: the user's wins."""
    inherited = os.environ if inherited is None else inherited
    if "ZENOH_RUNTIME" in env or "ZENOH_RUNTIME" in inherited:
        return env
    return {**env, "ZENOH_RUNTIME": runtime}


def vehicle_cpus(ids: list[int], cpus: list[int]) -> frozenset[int] | None:
    """The CPUs a process serving the vehicles `ids` is confined to with --pin-cpus: vehicle i's is
    cpus[(i - 1) % len(cpus)], so an agent and its sim share one CPU's caches; None (no confinement) when that is
    every CPU anyway."""
    mine = frozenset(cpus[(vid - 1) % len(cpus)] for vid in ids)
    return None if mine == frozenset(cpus) else mine


def sim_process_name(ids: list[int]) -> str:
    return process_name("sim", ids)


def process_name(role: str, ids: list[int]) -> str:
    """"sim-7" for one vehicle; "sims-2-3" for a run of ids; "sims-1+3+5" otherwise (role "agent": "agents-...")."""
    if len(ids) == 1:
        return f"{role}-{ids[0]}"
    if ids == list(range(ids[0], ids[-1] + 1)):
        return f"{role}s-{ids[0]}-{ids[-1]}"
    return f"{role}s-" + "+".join(map(str, ids))


class MultiProcessFleet:
    """FleetIO over real processes: children on the run clock, an Operator session for status and commands."""

    def __init__(self, sc: Scenario, out: Path, opts: LaunchOptions, sup: Supervisor, secure: dict | None = None):
        from agent.clock import RunClock

        self.sc, self.out, self.opts, self.sup = sc, out, opts, sup
        self.secure = secure  # launcher.secure.prepare_secure_run's config paths, or None
        self.epoch = time.time()
        self.clock = RunClock(opts.speed, self.epoch)
        self.operator = None
        self.children_by_role: dict[str, list] = {"router": [], "recorder": [], "sim": [], "agent": []}
        self.vehicles_of: dict[int, list[int]] = {}  # sim or agent process pid -> the vehicles it serves

    def _zenoh_args(self, member: str, vid: int | None = None) -> list[str]:
        if self.secure is None:
            return []
        path = self.secure["agent"][vid] if member == "agent" else self.secure[member]
        return ["--zenoh", str(path)]

    def _start_router(self, py: str, env: dict) -> None:
        """Secure runs go through one fleet router that holds the access-control policy (docs/SECURITY.md);
        `--router` runs a plain one: N client links instead of a mesh of N(N-1)/2 (docs/PERFORMANCE.md)."""
        if self.secure is not None:
            argv = [py, "-m", "launcher.secure", "router", str(self.secure["router"])]
        else:
            argv = [py, "-m", "launcher.cli", "router", "--listen", router_endpoint(self.opts)]
        # Every sample of the fleet passes through it: on one machine with 2N vehicle processes it must not wait
        # behind them (docs/PERFORMANCE-HISTORY.md, fifth pass: 32 vehicles' state age p99 went from seconds to ~50 ms).
        sessions = len(agent_groups(self.sc.vehicles, self.opts.agents_per_process, len(self._pinned_cpus() or [1])))
        child = self.sup.spawn("router", argv, router_environment(env, sessions), nice=ROUTER_NICE)
        self.children_by_role["router"].append(child)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if "router ready" in child.log_path.read_text(errors="replace"):
                return
            if not child.alive():
                break
            time.sleep(0.05)
        raise RunAborted(f"the fleet router did not come up: {tail(child.log_path, 1) or 'no output'}")

    def start_processes(self) -> None:
        from launcher.operator import Operator

        py = sys.executable
        scen = str(self.out / "scenario.toml")
        env = {"FORMATION_EPOCH": repr(self.epoch), "FORMATION_SPEED": repr(self.opts.speed),
               "PYTHONUNBUFFERED": "1"}
        clock_args = ["--epoch", repr(self.epoch), "--speed", repr(self.opts.speed)]
        if _unix_links(self.opts):  # what a run killed with SIGKILL left there (Zenoh would take it over anyway)
            from agent.bus import sweep_stale_sockets

            sweep_stale_sockets()
        if self.secure is not None:
            self._start_router(py, env)
            self.operator = Operator(self.sc.fleet, self.clock, zenoh_file=str(self.secure["operator"]))
        else:
            if self.opts.router:
                self._start_router(py, env)
            self.operator = Operator(self.sc.fleet, self.clock, self.sc.network)
        self.children_by_role["recorder"].append(self.sup.spawn(
            "recorder", [py, "-m", "launcher.recorder", "--fleet", self.sc.fleet, "--out",
                         str(self.out / "log.mcap"), "--scenario", scen] + clock_args
            + self._zenoh_args("recorder"), env))
        self._start_vehicles(py, scen, env, clock_args)

    def _pinned_cpus(self) -> list[int] | None:
        """--pin-cpus: the CPUs this launcher may use (its own affinity), which the processes are grouped by;
        None without it."""
        return sorted(os.sched_getaffinity(0)) if self.opts.pin_cpus else None

    def _start_vehicles(self, py: str, scen: str, env: dict, clock_args: list[str]) -> None:
        """The simulators (sims_per_process vehicles each) and the agents (agents_per_process each; one, as on
        the vehicles themselves, by default), on PX4 SITL's ports."""
        max_vid = max(self.sc.ids)
        ports = {v.id: mavlink_ports(v.id, max_vid, self.opts.port_offset) for v in self.sc.vehicles}
        cpus = self._pinned_cpus()
        for ids in sim_groups(self.sc.vehicles, self.opts.sims_per_process, len(cpus) if cpus else 1):
            child = self.sup.spawn(sim_process_name(ids), sim_argv(py, scen, ids, ports) + clock_args, env,
                                   cpus=cpus and vehicle_cpus(ids, cpus))
            self.children_by_role["sim"].append(child)
            self.vehicles_of[child.pid] = list(ids)
        by_id = {v.id: v for v in self.sc.vehicles}
        for ids in agent_groups(self.sc.vehicles, self.opts.agents_per_process, len(cpus) if cpus else 1):
            argv = [py, "-m", "agent.main", "--scenario", scen] + clock_args
            for vid in ids:
                argv += ["--id", str(vid)]
            for vid in ids:
                argv += self._zenoh_args("agent", vid)
            if any(by_id[vid].role != "virtual" for vid in ids):
                # one per --id (agent/main.py), a virtual leader's unused
                for vid in ids:
                    argv += ["--mavlink", by_id[vid].mavlink or f"udpin:127.0.0.1:{ports[vid][0]}"]
            child = self.sup.spawn(process_name("agent", ids), argv + list(self.opts.extra_agent_args),
                                   agent_environment(env, ids), cpus=cpus and vehicle_cpus(ids, cpus),
                                   death_signal=AGENT_DEATH_SIGNAL)
            self.children_by_role["agent"].append(child)
            self.vehicles_of[child.pid] = list(ids)

    # FleetIO
    def now(self) -> float:
        return self.clock.now()

    def advance(self, dt_s: float) -> None:
        time.sleep(dt_s / self.opts.speed)

    def snapshot(self):
        return self.operator.snapshot() if self.operator is not None else ({}, {})

    def send(self, cmd: str, **fields):
        return self.operator.send(cmd, **fields)

    def resend(self, command) -> None:
        self.operator.resend(command)

    def problems(self) -> list[str]:
        out = []
        for c in self.sup.exited():
            out.append(f"{c.name} exited with status {c.popen.returncode}: {tail(c.log_path, 1) or 'no output'}"
                       f" (log: {c.log_path})")
        return out

    def stop(self) -> None:
        """Agents first (they are landed: they just exit), then the sims, the recorder last so it logs all."""
        self.sup.stop(self.children_by_role["agent"])
        self.sup.stop(self.children_by_role["sim"])
        self.sup.stop(self.children_by_role["recorder"], int_s=5.0)
        if self.operator is not None:
            self.operator.close()
        self.sup.stop(self.children_by_role["router"])
        if _unix_links(self.opts):  # the sockets of a child that was killed (a clean exit removes its own)
            from agent.bus import sweep_stale_sockets

            sweep_stale_sockets()


# ------------------------------------------------------------------------------------------ the command


def run_launch(opts: LaunchOptions) -> int:
    from sim import kernel_aot

    try:  # the simulators' inner loop (FORMATION_SIM_KERNEL): lockstep runs it here, the sim processes each
        sim_kernel = kernel_aot.select() if opts.inproc else kernel_aot.check()
    except kernel_aot.KernelBuildError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return 2
    try:
        sc, out = prepare(opts)
    except LaunchError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return 2
    secure_cfgs = None
    if opts.secure:
        from launcher import keys, secure

        try:
            secure_cfgs = secure.prepare_secure_run(opts.secure, sc, out)
        except keys.KeysError as exc:
            print(f"formation: error: {exc}", file=sys.stderr)
            return 2
    view = make_view(sc, quiet=opts.quiet)
    view.line(f"run {sc.name} -> {out} ({'in-process lockstep' if opts.inproc else 'multi-process'}, "
              f"speed {opts.speed:g}x, sim kernel {sim_kernel})")
    if opts.inproc:
        from launcher.inproc import run_inproc

        try:
            timeline = run_inproc(sc, out, opts, view)
        except RunAborted as exc:
            view.close()
            print(f"formation: error: {exc}", file=sys.stderr)
            return 1
        return finish(sc, out, timeline, view)
    sup = Supervisor(out / "logs")
    fleet = None
    seq = None
    prev_int = signal.getsignal(signal.SIGINT)

    def on_stop_signal(signum, frame):
        # Ctrl-C and SIGTERM (`systemctl stop`, `docker stop`, a batch system's time limit) alike: land first, and
        # a second of either stops at once.
        if seq is not None and not seq.interrupted:
            seq.interrupted = True
            how = "interrupted" if signum == signal.SIGINT else f"{signal.Signals(signum).name} received"
            view.line_later(f"{how}: landing the fleet (Ctrl-C or SIGTERM again to stop at once)")
        else:
            raise KeyboardInterrupt

    try:
        fleet = MultiProcessFleet(sc, out, opts, sup, secure_cfgs)
        fleet.start_processes()
        seq = Sequencer(sc, fleet, on_tick=view.update_fn(fleet))
        signal.signal(signal.SIGINT, on_stop_signal)
        signal.signal(signal.SIGTERM, on_stop_signal)
        timeline = seq.run()
    except RunAborted as exc:
        view.close()
        print(f"formation: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        view.close()
        print("formation: stopped", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGINT, prev_int)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if fleet is not None:
            fleet.stop()
        sup.stop()
    return finish(sc, out, timeline, view)


def finish(sc: Scenario, out: Path, timeline: Timeline, view) -> int:
    view.close()
    from launcher.plots import make_plots
    from launcher.report import write_report
    from launcher.rundata import RunError

    try:
        report = write_report(out)
        make_plots(out)
    except RunError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return 1
    fe = report.get("formation_error_m") or {}
    print(f"formation error final {_m(fe.get('final'))} (rms {_m(fe.get('rms'))}, max {_m(fe.get('max'))}); "
          f"convergence {report.get('convergence_time_s')} s")
    for vid, v in sorted(report.get("vehicles", {}).items(), key=lambda kv: int(kv[0])):
        sat = v.get("saturated_fraction")
        print(f"  vehicle {vid}: tracking {_m(v.get('tracking_error_final_m'))}, altitude "
              f"{_m(v.get('altitude_error_final_m'))}, saturated {'-' if sat is None else f'{100 * sat:.1f} %'}, "
              f"failsafe {v.get('failsafe')}")
    print(f"log {out / 'log.mcap'}  report {out / 'report.json'}  plots {out / 'plots'}")
    return 0


def _m(x) -> str:
    return "-" if x is None else f"{x:.3f} m"


def make_view(sc: Scenario, quiet: bool = False):
    from launcher.liveview import LiveView

    return LiveView(sc, quiet=quiet)
