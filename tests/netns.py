"""Test harness for fault and network tests: a fleet of real processes that a test can kill and restart one by
one, a MAVLink tap between each agent and its simulator, and Linux network namespaces for multi-host emulation.

- `MavTap`: a UDP relay between an agent (`udpin`) and its `formation-sim`. It forwards every datagram both ways
  and decodes them: every setpoint the agent sends is checked (finite, thrust in [0, 1], unit quaternion, tilt,
  acceleration limits), and the sim's HEARTBEAT modes and STATUSTEXT lines are kept with their wall times. It
  sees what the wire carries, so it also sees the sim failing safe after its agent died.
- `NetLab`: namespaces `<prefix>-sw` (the switch), `<prefix>-g` (the ground: recorder, operator) and
  `<prefix>-v<id>` (one vehicle: agent + sim), each joined to the switch by a veth pair, on 10.77.0.0/24 that
  exists only inside them. Nothing is created in the root namespace (the veth pairs are born inside the
  namespaces). `close()` kills what runs inside and deletes everything; it runs from the tests' finalizers.
  The switch is `python -m tests.netns switch` inside `<prefix>-sw`: an Ethernet switch on AF_PACKET
  sockets (MAC learning, flooding) that applies netem's model to every frame it forwards - Bernoulli loss
  and a uniform delay `delay +- jitter`, drawn per frame (so frames may reorder, as with netem) - and cuts
  a port for a partition. It stands in for a kernel bridge + `tc qdisc netem`, because the kernels these
  tests run on (Firecracker guests) are built without sch_netem ("Specified qdisc kind is unknown").
- `ProcFleet`: starts sims, agents and the recorder (optionally inside a NetLab), and offers the
  launcher's `FleetIO` (launcher.sequence) so that a test sequences the flight with the launcher's own
  `Sequencer` while it kills, restarts and impairs things in between. On loopback the operator is an in-process
  `launcher.operator.Operator`; inside a NetLab it is `python -m tests.netns ground` running in the ground
  namespace, speaking JSON lines on stdin/stdout.

Every process of a fleet carries the fleet's unique work directory on its command line, so
`tests.procutil.kill_all(fleet.marker)` finds whatever is left.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from sim.ports import free_udp_port
from tests.procutil import kill_all, pids_with

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.77.0"  # /24, only inside the namespaces of a NetLab


# ------------------------------------------------------------------------------------------------- MAVLink tap


class MavTap:
    """UDP relay agent <-> sim that checks every setpoint and remembers the sim's modes and messages.

    The sim is started with `--remote 127.0.0.1:<tap.sim_facing_port>`; the tap forwards its datagrams to the
    agent's udpin port and the agent's replies to the sim's bind port.
    """

    def __init__(self, agent_port: int, sim_port: int, tilt_max_deg: float = 35.0, accel_max: float = 50.0):
        self.agent_addr = ("127.0.0.1", agent_port)
        self.sim_addr = ("127.0.0.1", sim_port)
        self.tilt_max_deg, self.accel_max = tilt_max_deg, accel_max
        self.sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_side.bind(("127.0.0.1", 0))
        self.agent_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.agent_side.bind(("127.0.0.1", 0))
        self.sim_facing_port = self.sim_side.getsockname()[1]
        self._from_agent = mav.MAVLink(None)
        self._from_agent.robust_parsing = True
        self._from_sim = mav.MAVLink(None)
        self._from_sim.robust_parsing = True
        self.lock = threading.Lock()
        self.setpoints = 0
        self.bad_setpoints: list[str] = []  # what was wrong with each non-finite / out-of-limit setpoint
        self.last_setpoint_wall: float | None = None
        self.max_tilt_deg = 0.0
        self.statustexts: list[tuple[float, str]] = []
        self.modes: list[tuple[float, int]] = []  # (wall, custom_mode) at each change
        self.last_heartbeat_wall: float | None = None
        self.position_ned: tuple[float, float, float] | None = None  # latest LOCAL_POSITION_NED of the sim
        self.extra_to_sim: list[bytes] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True, name=f"mavtap-{agent_port}")
        self._th.start()

    def _check(self, m) -> None:
        t = m.get_type()
        if t == "SET_ATTITUDE_TARGET":
            q, thrust = list(m.q), m.thrust
            vals = q + [thrust]
            why = None
            if not all(math.isfinite(x) for x in vals):
                why = f"non-finite attitude setpoint {vals}"
            elif not 0.0 <= thrust <= 1.0:
                why = f"thrust {thrust} outside [0, 1]"
            elif abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-3:
                why = f"quaternion norm {math.sqrt(sum(x * x for x in q))}"
            else:
                w, x, y, z = q  # tilt of body z from vertical: cos = 1 - 2 (x^2 + y^2)
                c = max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))
                tilt = math.degrees(math.acos(c))
                self.max_tilt_deg = max(self.max_tilt_deg, tilt)
                if tilt > self.tilt_max_deg + 0.5:
                    why = f"tilt {tilt:.1f} deg > {self.tilt_max_deg}"
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            vals = [m.afx, m.afy, m.afz]
            why = None
            if not all(math.isfinite(x) for x in vals):
                why = f"non-finite acceleration setpoint {vals}"
            elif max(abs(x) for x in vals) > self.accel_max:
                why = f"acceleration {vals} beyond {self.accel_max}"
        else:
            return
        with self.lock:
            self.setpoints += 1
            self.last_setpoint_wall = time.time()
            if why:
                self.bad_setpoints.append(why)

    def _watch_sim(self, m) -> None:
        t = m.get_type()
        now = time.time()
        with self.lock:
            if t == "LOCAL_POSITION_NED":
                self.position_ned = (m.x, m.y, m.z)
            elif t == "HEARTBEAT":
                self.last_heartbeat_wall = now
                if not self.modes or self.modes[-1][1] != m.custom_mode:
                    self.modes.append((now, m.custom_mode))
            elif t == "STATUSTEXT":
                text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
                self.statustexts.append((now, text.rstrip("\0")))

    def _run(self) -> None:
        socks = [self.sim_side, self.agent_side]
        while not self._stop.is_set():
            r, _, _ = select.select(socks, [], [], 0.1)
            for s in r:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:  # ICMP port unreachable of an earlier send (agent killed): skip
                    continue
                src_agent = s is self.agent_side
                try:
                    msgs = (self._from_agent if src_agent else self._from_sim).parse_buffer(data) or []
                except mav.MAVError:
                    msgs = []
                for m in msgs:
                    if m.get_type() != "BAD_DATA":
                        (self._check if src_agent else self._watch_sim)(m)
                try:
                    if src_agent:
                        self.sim_side.sendto(data, self.sim_addr)
                    else:
                        self.agent_side.sendto(data, self.agent_addr)
                except OSError:
                    pass

    def failsafe_texts(self, after_wall: float = 0.0) -> list[tuple[float, str]]:
        with self.lock:
            return [(t, s) for t, s in self.statustexts if t >= after_wall and "Failsafe" in s]

    def close(self) -> None:
        self._stop.set()
        self._th.join(timeout=2.0)
        self.sim_side.close()
        self.agent_side.close()


# ------------------------------------------------------------------------------------------- network namespaces


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip() or r.returncode}")
    return r


def netns_unavailable() -> str | None:
    """None when this process may create network namespaces, else why not (for pytest.skip)."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    for tool in ("ip", "tc"):
        if subprocess.run(["which", tool], capture_output=True).returncode != 0:
            return f"{tool} (iproute2) is not installed"
    probe = f"zfprobe{uuid.uuid4().hex[:6]}"
    r = _run("ip", "netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add is not permitted here: {r.stderr.strip()}"
    _run("ip", "netns", "del", probe, check=False)
    return None


# veth hands frames on with the checksum still to be filled in (tx checksum offload) and TCP segments of
# up to 64 kB (TSO): a switch that re-sends frames needs finished ones. No ethtool here: ETHTOOL_STXCSUM
# through SIOCETHTOOL turns the checksum offload off (and with it SG and TSO, which depend on it).
_NO_TX_OFFLOAD = """
import ctypes, fcntl, socket, struct
ev = ctypes.create_string_buffer(struct.pack("II", 0x17, 0))
with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
    fcntl.ioctl(s.fileno(), 0x8946, struct.pack("16sP", b"eth0", ctypes.addressof(ev)))
"""


class NetLab:
    """A switch namespace, a ground namespace and one namespace per vehicle, 10.77.0.0/24 inside only."""

    GROUND = "g"

    def __init__(self, vehicle_ids, prefix: str | None = None):
        self.prefix = prefix or f"zfn{uuid.uuid4().hex[:6]}"
        self.sw = f"{self.prefix}-sw"
        self.members = [self.GROUND] + [str(v) for v in vehicle_ids]
        self.created: list[str] = []
        self.switch: subprocess.Popen | None = None
        try:
            self._build()
        except Exception:
            self.close()
            raise

    def ns(self, member) -> str:
        return f"{self.prefix}-{member if member == self.GROUND else 'v' + str(member)}"

    def addr(self, member) -> str:
        return f"{SUBNET}.{2 if member == self.GROUND else 10 + int(member)}"

    def _build(self) -> None:
        _run("ip", "netns", "add", self.sw)
        self.created.append(self.sw)
        _run("ip", "-n", self.sw, "link", "set", "lo", "up")
        _run("ip", "netns", "exec", self.sw, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1", check=False)
        for m in self.members:
            ns = self.ns(m)
            _run("ip", "netns", "add", ns)
            self.created.append(ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            # Both ends are born inside namespaces: the root namespace never sees them.
            _run("ip", "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{m}", "netns", self.sw)
            _run("ip", "-n", ns, "addr", "add", f"{self.addr(m)}/24", "dev", "eth0")
            _run("ip", "-n", ns, "link", "set", "eth0", "up")
            _run("ip", "netns", "exec", ns, sys.executable, "-c", _NO_TX_OFFLOAD)
            _run("ip", "-n", self.sw, "link", "set", f"p{m}", "up")
        ports = [f"p{m}" for m in self.members]
        self.switch = subprocess.Popen(["ip", "netns", "exec", self.sw, sys.executable, "-m", "tests.netns",
                                        "switch", *ports], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       text=True, start_new_session=True)
        line = self.switch.stdout.readline()
        if not line.startswith("switch ready"):
            raise RuntimeError(f"the lab switch did not start: {line!r}")

    def exec_prefix(self, member) -> list[str]:
        return ["ip", "netns", "exec", self.ns(member)]

    def _ctl(self, **m) -> None:
        self.switch.stdin.write(json.dumps(m) + "\n")
        self.switch.stdin.flush()
        assert self.switch.stdout.readline().startswith("ok"), "the lab switch did not confirm"

    def impair_all(self, loss: float, delay_s: float, jitter_s: float) -> None:
        """netem's model on every port: each frame between two members is impaired once, at the switch."""
        for m in self.members:
            self._ctl(port=f"p{m}", loss=loss, delay=delay_s, jitter=jitter_s)

    def partition(self, member) -> None:
        """Cut one member off, both ways."""
        self._ctl(port=f"p{member}", cut=True)

    def heal(self, member) -> None:
        self._ctl(port=f"p{member}", cut=False)

    def stats(self) -> dict:
        self.switch.stdin.write(json.dumps({"stats": True}) + "\n")
        self.switch.stdin.flush()
        return json.loads(self.switch.stdout.readline())

    def close(self) -> None:
        """Kill everything that runs inside, delete the namespaces (the veth pairs go with them)."""
        if self.switch is not None and self.switch.poll() is None:
            self.switch.kill()
            self.switch.wait(timeout=5)
        for ns in reversed(self.created):
            r = _run("ip", "netns", "pids", ns, check=False)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for ns in reversed(self.created):
            for _ in range(50):
                if _run("ip", "netns", "del", ns, check=False).returncode == 0:
                    break
                time.sleep(0.1)
        left = self.leftovers()
        self.created = []
        if left:
            raise RuntimeError(f"namespaces left behind: {left}")

    def leftovers(self) -> list[str]:
        r = _run("ip", "netns", "list", check=False)
        return [line.split()[0] for line in r.stdout.splitlines() if line.startswith(self.prefix)]

    def endpoint(self, member, role: str = "") -> str:
        """Each Zenoh session's listener: vehicles on <addr>:7447; on the ground the recorder 7447, operator 7448."""
        return f"tcp/{self.addr(member)}:{7448 if role == 'operator' else 7447}"

    def all_endpoints(self) -> list[str]:
        return [self.endpoint(m) for m in self.members] + [self.endpoint(self.GROUND, "operator")]

    def zenoh_file(self, member, path: Path, role: str = "") -> Path:
        """Peer config: listen on its own address only, connect to every other session's, no multicast."""
        me = self.endpoint(member, role)
        cfg = {"mode": "peer", "listen": {"endpoints": [me]},
               "connect": {"endpoints": [e for e in self.all_endpoints() if e != me]},
               "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}}}
        path.write_text(json.dumps(cfg, indent=1))
        return path


# ------------------------------------------------------------------------------------------------------ fleet


class ProcFleet:
    """sims + agents + recorder of one scenario as real processes, with MAVLink taps (loopback only)."""

    def __init__(self, scenario_text: str, workdir: Path, speed: float = 2.0, lab: NetLab | None = None,
                 taps: bool = True, recorder: bool = True):
        from agent.clock import RunClock
        from agent.scenario import load_scenario
        from launcher.supervise import Supervisor

        self.dir = Path(workdir) / f"fleet-{uuid.uuid4().hex[:8]}"
        self.dir.mkdir(parents=True)
        self.marker = str(self.dir)
        self.scen = self.dir / "scenario.toml"
        self.scen.write_text(scenario_text)
        self.sc = load_scenario(self.scen)
        self.speed = speed
        self.epoch = time.time()
        self.clock = RunClock(speed, self.epoch)
        self.lab = lab
        self.use_taps = taps and lab is None
        self.sup = Supervisor(self.dir / "logs")
        self.children: dict[str, object] = {}
        self.killed: set[str] = set()
        self.taps: dict[int, MavTap] = {}
        self.ports: dict[int, tuple[int, int]] = {}  # vid -> (agent udpin port, sim bind port)
        self.operator = None
        self.ground = None
        self.log = self.dir / "log.mcap"
        self.want_recorder = recorder

    # ---------------------------------------------------------------------------- processes
    def _env(self) -> dict[str, str]:
        return {"FORMATION_EPOCH": repr(self.epoch), "FORMATION_SPEED": repr(self.speed), "PYTHONUNBUFFERED": "1",
                "PYTHONPATH": str(ROOT)}

    def _clock_args(self) -> list[str]:
        return ["--epoch", repr(self.epoch), "--speed", repr(self.speed)]

    def _prefix(self, member) -> list[str]:
        return self.lab.exec_prefix(member) if self.lab else []

    def _zenoh_args(self, member, role: str = "") -> list[str]:
        if self.lab is None:
            return []
        return ["--zenoh", str(self.lab.zenoh_file(member, self.dir / f"zenoh-{member}{role}.json5", role))]

    def spawn(self, name: str, argv: list[str], member=None):
        child = self.sup.spawn(name, self._prefix(member) + argv, self._env())
        self.children[name] = child
        self.killed.discard(name)
        return child

    def start(self) -> None:
        py = sys.executable
        if self.want_recorder:
            self.spawn("recorder", [py, "-m", "launcher.recorder", "--fleet", self.sc.fleet, "--out", str(self.log),
                                    "--scenario", str(self.scen)] + self._clock_args()
                       + self._zenoh_args(NetLab.GROUND if self.lab else None), NetLab.GROUND if self.lab else None)
        for v in self.sc.vehicles:
            if v.role != "virtual":
                self.start_sim(v.id)
            self.start_agent(v.id)
        if self.lab is None:
            from launcher.operator import Operator

            self.operator = Operator(self.sc.fleet, self.clock, self.sc.network)
        else:
            self.ground = GroundBridge(self, self._prefix(NetLab.GROUND), self._zenoh_args(NetLab.GROUND, "operator"))
        if self.want_recorder:
            self.wait_log_line("recorder", "recorder: recording", 30.0)

    def start_sim(self, vid: int) -> None:
        if vid not in self.ports:
            self.ports[vid] = (free_udp_port(), free_udp_port())
        pa, ps = self.ports[vid]
        remote = pa
        if self.use_taps:
            if vid in self.taps:
                self.taps[vid].close()
            sc = self.sc
            self.taps[vid] = MavTap(pa, ps, tilt_max_deg=sc.limits.tilt_max_deg)
            remote = self.taps[vid].sim_facing_port
        self.spawn(f"sim-{vid}", [sys.executable, "-m", "sim.main", "--scenario", str(self.scen), "--id", str(vid),
                                  "--bind", f"127.0.0.1:{ps}", "--remote", f"127.0.0.1:{remote}"]
                   + self._clock_args(), vid)

    def start_agent(self, vid: int) -> None:
        argv = [sys.executable, "-m", "agent.main", "--scenario", str(self.scen), "--id", str(vid)]
        argv += self._clock_args() + self._zenoh_args(vid)
        if self.sc.vehicle(vid).role != "virtual":
            if vid not in self.ports:
                self.ports[vid] = (free_udp_port(), free_udp_port())
            argv += ["--mavlink", f"udpin:127.0.0.1:{self.ports[vid][0]}"]
        member = vid if (self.lab and str(vid) in self.lab.members) else None
        if self.lab and member is None:  # a virtual leader without its own namespace runs on the ground
            member = NetLab.GROUND
        self.spawn(f"agent-{vid}", argv, member)

    def kill(self, name: str) -> float:
        """SIGKILL one process (not its group: `ip netns exec` execs, so the pid is the process); wall time."""
        child = self.children[name]
        self.killed.add(name)
        os.kill(child.pid, signal.SIGKILL)
        t = time.time()
        child.popen.wait(timeout=5)
        return t

    def wait_log_line(self, name: str, needle: str, timeout_s: float) -> None:
        child = self.children[name]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if needle in child.log_path.read_text(errors="replace"):
                return
            if not child.alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{name} never logged {needle!r}: {child.log_path.read_text(errors='replace')[-500:]}")

    def stop_recorder(self) -> None:
        rec = self.children.get("recorder")
        if rec is not None and rec.alive():
            self.sup.stop([rec], int_s=10.0)

    def close(self) -> None:
        try:
            if self.ground is not None:
                self.ground.close()
            if self.operator is not None:
                self.operator.close()
            agents = [c for n, c in self.children.items() if n.startswith("agent")]
            self.sup.stop(agents, int_s=2.0)
            self.sup.stop()
        finally:
            for tap in self.taps.values():
                tap.close()
            kill_all(self.marker)

    def __enter__(self) -> ProcFleet:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def alive_pids(self) -> list[int]:
        return pids_with(self.marker)

    # ---------------------------------------------------------------------------- FleetIO (launcher.sequence)
    def now(self) -> float:
        return self.clock.now()

    def advance(self, dt_s: float) -> None:
        time.sleep(dt_s / self.speed)

    def snapshot(self):
        return (self.ground or self.operator).snapshot()

    def send(self, cmd: str, **fields):
        return (self.ground or self.operator).send(cmd, **fields)

    def resend(self, command) -> None:
        (self.ground or self.operator).resend(command)

    def problems(self) -> list[str]:
        return [f"{n} exited with status {c.popen.returncode}: {c.log_path.read_text(errors='replace')[-300:]}"
                for n, c in self.children.items() if n not in self.killed and not c.alive()]

    # ---------------------------------------------------------------------------- observations
    def formation_error(self, states: dict[int, dict] | None = None, ids=None) -> float | None:
        """Max over edges (among `ids`, default all) of ||(p_i - p_j) - d_ij||, from the latest states; the
        formation time from the states' t and the start time. None while an edge has no state."""
        from agent.formation import FormationPlan
        from launcher.metrics import edge_errors_now

        if states is None:
            _, states = self.snapshot()
        if not hasattr(self, "_plan"):
            self._plan = FormationPlan(self.sc)
        ids = set(ids) if ids is not None else {v.id for v in self.sc.vehicles}
        pos, ts = {}, []
        for vid, m in states.items():
            if vid in ids and isinstance(m.get("p"), list) and len(m["p"]) == 3:
                pos[vid] = tuple(m["p"])
                ts.append(m.get("t", 0.0))
        statuses, _ = self.snapshot()
        start = next((s.get("start_t") for s in statuses.values() if s.get("start_t")), None)
        ft = (max(ts) - start) if (ts and start) else 0.0
        edges = [e for e in self.sc.edges if e.parent in ids and e.child in ids]
        errs = edge_errors_now(self.sc, self._plan, pos, ft)
        errs = [x for x in errs if (x[0], x[1]) in {(e.parent, e.child) for e in edges}]
        if len(errs) < len(edges):
            return None
        return max(e for _, _, e in errs) if errs else None

    def truth_error(self, ids=None) -> float | None:
        """The formation error from what the autopilots themselves report over MAVLink (the taps' latest
        LOCAL_POSITION_NED, shifted by each vehicle's origin), the virtual leader on its plan: independent of
        anything on Zenoh, so forged states cannot fake it. Loopback fleets only."""
        from agent.formation import FormationPlan
        from launcher.metrics import edge_errors_now

        if not hasattr(self, "_plan"):
            self._plan = FormationPlan(self.sc)
        statuses, _ = self.snapshot()
        start = next((s.get("start_t") for s in statuses.values() if s.get("start_t")), None)
        ft = self.now() - start if start else 0.0
        ids = set(ids) if ids is not None else {v.id for v in self.sc.vehicles}
        pos = {}
        for v in self.sc.vehicles:
            if v.id not in ids:
                continue
            if v.role == "virtual":
                pos[v.id] = self._plan.desired(v.id, max(0.0, ft))[0]
                continue
            tap = self.taps.get(v.id)
            with tap.lock:
                n = tap.position_ned
            if n is not None:
                o = v.origin
                pos[v.id] = (n[1] + o[0], n[0] + o[1], -n[2] + o[2])
        edges = [e for e in self.sc.edges if e.parent in ids and e.child in ids]
        errs = [x for x in edge_errors_now(self.sc, self._plan, pos, ft)
                if (x[0], x[1]) in {(e.parent, e.child) for e in edges}]
        return max(e for _, _, e in errs) if errs and len(errs) == len(edges) else None

    def logged_error(self, t_from: float, t_to: float, step_s: float = 0.02):
        """The formation error as report.json computes it (tracks interpolated on the senders' t), from the
        recorder's log as written so far, on a grid over [t_from, t_to] run seconds; numpy array (NaN = a
        vehicle of some edge has no state there)."""
        import numpy as np

        from launcher.metrics import formation_error_series
        from launcher.rundata import load_run

        self.wait_log_flush(t_to)
        run = load_run(self.dir)
        grid = np.arange(t_from, t_to, step_s)
        return formation_error_series(run.scenario, run.plan, run.tracks, run.start_t, grid).error_m

    def _poll_states(self, done, timeout_wall_s: float) -> bool:
        """Read the recorder's log every 0.2 s until done(state messages) is true (True) or the time is up (False)."""
        from launcher.logfile import read_log

        end = time.monotonic() + timeout_wall_s
        while time.monotonic() < end:
            try:
                if done([m.data for m in read_log(self.log).messages if m.topic.endswith("/state")]):
                    return True
            except Exception:  # a log being written: read it again
                pass
            time.sleep(0.2)
        return False

    def wait_log_flush(self, t_run: float) -> None:
        """Until the log holds states up to run time t_run (the recorder flushes every 0.5 s wall; 10 s at most)."""
        self._poll_states(lambda states: any(m.get("t", 0) >= t_run for m in states[-200:]), 10.0)

    def wait_logged_states(self, vids, after_t: float, timeout_run_s: float) -> None:
        """Until the recorder's log holds a state of every vehicle in `vids` sent after run time after_t: the recorder's
        own Zenoh links are back after a partition (they recover on their own schedule, not the agents'). Raises with
        the vehicles still missing."""
        missing = set(vids)

        def done(states) -> bool:
            missing.clear()
            missing.update(set(vids) - {m.get("id") for m in states if m.get("t", 0) > after_t})
            return not missing

        if not self._poll_states(done, timeout_run_s / self.speed):
            raise AssertionError(f"the recorder logged no state of vehicles {sorted(missing)} after t = {after_t:.2f}")

    def wait(self, what: str, pred, timeout_run_s: float, poll_s: float = 0.05):
        """Poll pred(statuses, states) until true; timeout in run seconds; returns the snapshot."""
        end = time.monotonic() + timeout_run_s / self.speed
        while True:
            snap = self.snapshot()
            if pred(*snap):
                return snap
            if time.monotonic() > end:
                brief = {k: (v.get("phase"), v.get("mode"), v.get("failsafe"), v.get("degraded"))
                         for k, v in snap[0].items()}
                raise AssertionError(f"timed out waiting for {what}; statuses {brief}; problems {self.problems()}")
            time.sleep(poll_s)


# ------------------------------------------------------------------------------------------ ground bridge


class GroundBridge:
    """The operator inside the ground namespace: `python -m tests.netns ground` (JSON lines both ways)."""

    def __init__(self, fleet: ProcFleet, prefix: list[str], zenoh_args: list[str]):
        from agent import wire

        self._wire = wire
        self.clock = fleet.clock
        argv = prefix + [sys.executable, "-m", "tests.netns", "ground", "--fleet", fleet.sc.fleet, *zenoh_args,
                         "--marker", fleet.marker]
        self.p = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=open(fleet.dir / "logs" / "ground.log", "ab"), text=True,
                                  env={**os.environ, **fleet._env()}, start_new_session=True)
        self.lock = threading.Lock()
        self.statuses: dict[int, dict] = {}
        self.states: dict[int, dict] = {}
        self._th = threading.Thread(target=self._read, daemon=True)
        self._th.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            try:
                m = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.statuses = {int(k): v for k, v in m["statuses"].items()}
                self.states = {int(k): v for k, v in m["states"].items()}

    def snapshot(self):
        with self.lock:
            return dict(self.statuses), dict(self.states)

    def send(self, cmd: str, **fields):
        c = self._wire.Command(cmd, uuid.uuid4().hex[:12], self.clock.now(), **fields)
        self.resend(c)
        return c

    def resend(self, c) -> None:
        self.p.stdin.write(json.dumps(c.to_map()) + "\n")
        self.p.stdin.flush()

    def close(self) -> None:
        try:
            self.p.stdin.close()
        except OSError:
            pass
        try:
            self.p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(timeout=5)


def _ground_main(argv: list[str]) -> int:
    """Operator relay: commands (JSON maps) from stdin to `cmd`; statuses and states to stdout, 20 Hz."""
    import argparse

    from agent import wire
    from agent.clock import clock_from_args
    from launcher.operator import Operator

    p = argparse.ArgumentParser()
    p.add_argument("--fleet", required=True)
    p.add_argument("--zenoh")
    p.add_argument("--marker")
    a = p.parse_args(argv)
    clock = clock_from_args()
    op = Operator(a.fleet, clock, zenoh_file=a.zenoh)
    done = threading.Event()

    def commands() -> None:
        for line in sys.stdin:
            c = wire.command_from_map(json.loads(line))
            if c is not None:
                op.resend(c)
        done.set()

    threading.Thread(target=commands, daemon=True).start()
    try:
        while not done.wait(0.05):
            st, sa = op.snapshot()
            sys.stdout.write(json.dumps({"statuses": st, "states": sa}, default=str) + "\n")
            sys.stdout.flush()
    except BrokenPipeError:
        pass
    finally:
        op.close()
    return 0


def _switch_main(ports: list[str]) -> int:
    """The lab's Ethernet switch (runs inside the switch namespace). stdin: JSON control lines
    {"port", "loss", "delay", "jitter"} | {"port", "cut": bool} | {"stats": true}; each answered on stdout."""
    import heapq
    import random

    ETH_P_ALL, PACKET_OUTGOING = 0x0003, 4
    socks = {}
    for p in ports:
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.bind((p, 0))
        s.setblocking(False)
        socks[p] = s
    by_fd = {s.fileno(): p for p, s in socks.items()}
    cfg = {p: {"loss": 0.0, "delay": 0.0, "jitter": 0.0, "cut": False} for p in ports}
    stats = {"forwarded": 0, "dropped_loss": 0, "dropped_cut": 0}
    macs: dict[bytes, str] = {}
    rng = random.Random(7)
    queue: list[tuple[float, int, str, bytes]] = []
    n = 0
    print("switch ready", flush=True)
    stdin = sys.stdin.fileno()
    while True:
        timeout = max(0.0, queue[0][0] - time.monotonic()) if queue else 0.2
        r, _, _ = select.select([stdin, *socks.values()], [], [], timeout)
        for s in r:
            if s == stdin:
                line = sys.stdin.readline()
                if not line:
                    return 0
                m = json.loads(line)
                if m.get("stats"):
                    print(json.dumps(stats), flush=True)
                    continue
                cfg[m["port"]].update({k: v for k, v in m.items() if k != "port"})
                print("ok", flush=True)
                continue
            src = by_fd[s.fileno()]
            while True:
                try:
                    frame, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                if addr[2] == PACKET_OUTGOING or len(frame) < 14:
                    continue  # our own transmissions on this port
                dst_mac, src_mac = frame[0:6], frame[6:12]
                macs[src_mac] = src
                out = [macs[dst_mac]] if dst_mac in macs else [p for p in ports if p != src]
                c = cfg[src]
                for dst in out:
                    if dst == src:
                        continue
                    if c["cut"] or cfg[dst]["cut"]:
                        stats["dropped_cut"] += 1
                        continue
                    if c["loss"] and rng.random() < c["loss"]:
                        stats["dropped_loss"] += 1
                        continue
                    d = c["delay"] + (rng.uniform(-c["jitter"], c["jitter"]) if c["jitter"] else 0.0)
                    n += 1
                    heapq.heappush(queue, (time.monotonic() + max(0.0, d), n, dst, frame))
        now = time.monotonic()
        while queue and queue[0][0] <= now:
            _, _, dst, frame = heapq.heappop(queue)
            try:
                socks[dst].send(frame)
                stats["forwarded"] += 1
            except OSError:
                pass


if __name__ == "__main__":
    if sys.argv[1:2] == ["ground"]:
        sys.exit(_ground_main(sys.argv[2:]))
    if sys.argv[1:2] == ["switch"]:
        sys.exit(_switch_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} ground --fleet F [--zenoh CFG] | switch PORT...")
