"""The floor that this host puts under a 50 Hz control loop: the same wake-up and I/O in C and in Python.

    python -m bench.host_floor [--rounds R] [--cycles N] [--json]

Each cycle sleeps 20 ms (a 50 Hz tick's gap), then does what the agent's main thread asks the kernel for at a
tick: poll(0) and recvfrom until the MAVLink socket is empty (a 100-byte datagram arrives every 20 ms from a
feeder thread of this process, as the sim's telemetry does), then one sendto of a 60-byte setpoint. Five arms, each
its own process, alternated R times: C and Python, each "sleep" (the wake-up only) and "sleep_io" (the wake-up
and that I/O), and Python "sleep_io_zenoh": that I/O and the agent's Zenoh traffic at a tick, through the agent's
own `ZenohBus` as it runs onboard (`state_intake = "tick"`, the systemd unit's ZENOH_RUNTIME): the states of vehicle
8's three parents arrive at 50 Hz from this process (as `bench.agent`'s `flight` sends them), the tick drains them
and publishes one state. Each process reports the median of its N cycles' thread CPU (`CLOCK_THREAD_CPUTIME_ID`,
the sleep included), and how many datagrams (and states) it read and sent, so that an I/O arm is seen to have done
its I/O. The Zenoh arm also reports its whole process's CPU per cycle (Zenoh's threads do most of its work), and
its `percent_at_50hz` is that one.

What it is for: a Python agent's tick costs several times its lockstep time in real time on this VM, and the
thirteenth pass could not find a way of waiting that kept it warm. The C arms are what no agent on this host can
go under: the price of waking and of the kernel's part of the I/O. The difference between the two languages' I/O
arms is the interpreter's share of that I/O. The Zenoh arm is the floor of a Python agent with a Zenoh session:
what the agent's code adds to it is the tick's own work. The rest of a real agent's CPU is its tick's own work
(docs/PERFORMANCE-HISTORY.md, "What the fourteenth pass measured and changed"). It needs a C compiler (`cc`); without
one it exits 2.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from agent.bus import zenoh_config
from agent.clock import RunClock
from agent.scenario import Network, load_scenario
from bench.agent_flight import VID, StateListener, _Parents, onboard_environment
from bench.scenario_gen import write
from launcher.argtypes import at_least
from sim.ports import free_port, free_udp_port

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.02
TELEMETRY_BYTES = 100
SETPOINT_BYTES = 60

# argv: cycles in_port out_port io. Prints "median_us reads sends".
C_SOURCE = r"""
#include <arpa/inet.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
static double cpu_us(void) { struct timespec t; clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
                             return t.tv_sec * 1e6 + t.tv_nsec / 1e3; }
static int by_value(const void *a, const void *b) { double x = *(const double *)a, y = *(const double *)b;
                                                    return (x > y) - (x < y); }
int main(int argc, char **argv) {
    if (argc != 5) return 2;
    int n = atoi(argv[1]), io = atoi(argv[4]);
    int s = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in in = {0};
    in.sin_family = AF_INET; in.sin_port = htons(atoi(argv[2])); in.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(s, (struct sockaddr *)&in, sizeof in)) { perror("bind"); return 1; }
    struct sockaddr_in out = in; out.sin_port = htons(atoi(argv[3]));
    double *us = malloc(n * sizeof(double));
    char buf[65536], setpoint[SETPOINT_BYTES]; memset(setpoint, 1, sizeof setpoint);
    struct pollfd p = {s, POLLIN, 0};
    struct timespec gap = {0, (long)(PERIOD_S * 1e9)};
    long reads = 0, sends = 0;
    for (int i = 0; i < n; i++) {
        double t0 = cpu_us();
        clock_nanosleep(CLOCK_MONOTONIC, 0, &gap, NULL);
        if (io) {
            while (poll(&p, 1, 0) == 1 && (p.revents & POLLIN))
                if (recvfrom(s, buf, sizeof buf, 0, NULL, NULL) >= 0) reads++;
            if (sendto(s, setpoint, sizeof setpoint, 0, (struct sockaddr *)&out, sizeof out) > 0) sends++;
        }
        us[i] = cpu_us() - t0;
    }
    qsort(us, n, sizeof(double), by_value);
    printf("%.1f %ld %ld\n", us[n / 2], reads, sends);
    return 0;
}
"""

# The same loop in Python, reading through the agent's own UdpIn.recv (poll(0) before each recvfrom) and sleeping
# with time.sleep, the cheapest wait the thirteenth pass measured. It imports only agent.mavlink_transport (stdlib
# sockets), so the interpreter stays bare but for that one module. The setpoint goes out on the link's socket as
# UdpIn.send does, to the sink rather than to the last sender.
PY_SOURCE = r"""
import statistics, sys, time
from agent.mavlink_transport import UdpIn
n, in_port, out_port, io = map(int, sys.argv[1:5])
link = UdpIn("127.0.0.1", in_port)
out, setpoint, cpu_ns = ("127.0.0.1", out_port), bytes(SETPOINT_BYTES), time.thread_time_ns
us, reads, sends = [], 0, 0
for _ in range(n):
    t0 = cpu_ns()
    time.sleep(PERIOD_S)
    if io:
        reads += len(link.recv())
        sends += link.sock.sendto(setpoint, out) > 0
    us.append((cpu_ns() - t0) / 1e3)
link.close()
print(round(statistics.median(us), 1), reads, sends)
"""


# The Python I/O arm with the agent's Zenoh traffic, through the agent's own ZenohBus (argv: cycles in_port
# out_port io endpoint fleet vid parents...). Main-thread CPU per cycle as above, and the whole process's CPU over
# the same cycles; the state it publishes is one of the parents' (a real state message, of the real size).
PY_ZENOH_SOURCE = r"""
import statistics, sys, time
from agent.bus import ZenohBus, zenoh_config
from agent.clock import RunClock
from agent.mavlink_transport import UdpIn
from agent.scenario import Network
import zenoh
n, in_port, out_port = map(int, sys.argv[1:4])  # argv[4], io, is always 1 here
endpoint, fleet, vid, parents = sys.argv[5], sys.argv[6], int(sys.argv[7]), [int(p) for p in sys.argv[8:]]
link = UdpIn("127.0.0.1", in_port)
out, setpoint, cpu_ns = ("127.0.0.1", out_port), bytes(SETPOINT_BYTES), time.thread_time_ns
cfg = zenoh_config(Network(listen=(), connect=(endpoint,), multicast=False))
with zenoh.open(cfg) as session:
    bus = ZenohBus(session, fleet, vid, parents, RunClock(), state_intake="tick")
    try:
        seen, deadline = {}, time.monotonic() + 20.0
        while (len(seen) < len(parents) or not bus.pub_state.matching_status.matching) and time.monotonic() < deadline:
            time.sleep(PERIOD_S)
            seen.update((p, data) for p, _, data in bus.drain_states())
        if len(seen) < len(parents):
            sys.exit(f"states from {sorted(seen)} of parents {parents} within 20 s")
        state = seen[parents[0]]
        for _ in range(50):  # settle: the links are up, the first samples are through
            time.sleep(PERIOD_S)
            bus.drain_states()
        link.recv()
        us, reads, sends, states = [], 0, 0, 0
        p0 = time.process_time_ns()
        for _ in range(n):
            t0 = cpu_ns()
            time.sleep(PERIOD_S)
            reads += len(link.recv())
            sends += link.sock.sendto(setpoint, out) > 0
            states += len(bus.drain_states())
            bus.publish_state(state)
            us.append((cpu_ns() - t0) / 1e3)
        process_us = (time.process_time_ns() - p0) / 1e3 / n
    finally:
        bus.close()
link.close()
print(round(statistics.median(us), 1), reads, sends, states, round(process_us, 1))
"""


def build_c(workdir: Path) -> Path:
    """Compile the C arm into workdir; OSError when there is no C compiler or it fails."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise OSError("no C compiler (cc or gcc) on PATH")
    src, exe = workdir / "host_floor.c", workdir / "host_floor"
    src.write_text(C_SOURCE.replace("SETPOINT_BYTES", str(SETPOINT_BYTES)).replace("PERIOD_S", repr(PERIOD_S)))
    r = subprocess.run([cc, "-O2", "-o", str(exe), str(src)], capture_output=True, text=True)
    if r.returncode != 0:
        raise OSError(f"{cc} failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    return exe


def _feed(port: int, stop: threading.Event) -> None:
    """The sim's telemetry: one datagram every PERIOD_S, on absolute deadlines."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        data, t = bytes(TELEMETRY_BYTES), time.monotonic()
        while not stop.is_set():
            s.sendto(data, ("127.0.0.1", port))
            t += PERIOD_S
            time.sleep(max(0.0, t - time.monotonic()))


def _sink(port: int, stop: threading.Event, ready: threading.Event) -> None:
    """The autopilot's end: reads the setpoints, so that the arm's socket never meets a full buffer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(0.1)
        ready.set()
        while not stop.is_set():
            try:
                s.recv(65535)
            except OSError:
                pass


class _ZenohParents:
    """The parents' state streams for the Zenoh arm: vehicle VID of bench.agent's generated 8-vehicle scenario, its
    parents published from here as `bench.agent`'s flight does (`_Parents`, one ZenohBus each, 50 Hz), on a
    session that listens on one loopback port for the arm to connect to."""

    def __init__(self, workdir: Path):
        path = workdir / "floor.toml"
        write(path, 8, rate_hz=1.0 / PERIOD_S, duration_s=600.0, fleet=f"floor{os.getpid()}",
              comms={"state_intake": "tick"})
        self.sc = load_scenario(path)
        self.parents = [e.parent for e in self.sc.parents(VID)]
        self.endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self._taken = 0

    def __enter__(self):
        import zenoh

        self._session = zenoh.open(zenoh_config(Network(listen=(self.endpoint,), multicast=False)))
        try:
            # The agent's children and operator: its state has somewhere to go, as in a flight, and is counted
            # here, so that an arm whose puts reach nobody (~0.3 points cheaper, and wrong) is seen.
            self._listener = StateListener(self._session, self.sc.fleet, VID)
            self._feed = _Parents(self._session, self.sc, self.parents, RunClock(), 1.0 / PERIOD_S).__enter__()
        except BaseException:
            self._session.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._feed.__exit__(*exc)  # stops the parents' thread and undeclares their buses
        finally:
            self._session.close()  # and with it the subscriber

    def take_delivered(self) -> int:
        """The arm's states received here since the last call."""
        count = self._listener.count
        n, self._taken = count - self._taken, count
        return n

    def argv_tail(self) -> list[str]:
        return [self.endpoint, self.sc.fleet, str(VID), *map(str, self.parents)]


def run_arm(argv: list[str], cycles: int, io: bool, env: dict | None = None, tail: list[str] = ()) -> dict:
    """One process of one arm, with a feeder and a sink around it: {"us", "reads", "sends"} (and "states",
    "process_us" for the Zenoh arm)."""
    in_port, out_port = free_udp_port(), free_udp_port()
    stop, ready = threading.Event(), threading.Event()
    threads = [threading.Thread(target=_feed, args=(in_port, stop), daemon=True),
               threading.Thread(target=_sink, args=(out_port, stop, ready), daemon=True)]
    for t in threads:
        t.start()
    ready.wait(5.0)
    try:
        r = subprocess.run([*argv, str(cycles), str(in_port), str(out_port), str(int(io)), *tail],
                           capture_output=True, text=True, timeout=60.0 + 2 * cycles * PERIOD_S, cwd=ROOT, env=env)
    finally:
        stop.set()
        for t in threads:
            t.join()
    if r.returncode != 0:
        raise OSError(f"{argv[0]} exited {r.returncode}: {r.stderr.strip()[-200:]}")
    us, reads, sends, *zenoh = r.stdout.split()
    out = {"us": float(us), "reads": int(reads), "sends": int(sends)}
    if zenoh:
        out["states"], out["process_us"] = int(zenoh[0]), float(zenoh[1])
    return out


def _source(text: str) -> str:
    return text.replace("SETPOINT_BYTES", str(SETPOINT_BYTES)).replace("PERIOD_S", repr(PERIOD_S))


def measure(rounds: int, cycles: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="host-floor-") as tmp:
        exe = build_c(Path(tmp))
        langs = {"c": [str(exe)], "python": [sys.executable, "-c", _source(PY_SOURCE)]}  # from ROOT: this agent
        runs: dict[str, dict[str, list[dict]]] = {lang: {"sleep": [], "sleep_io": []} for lang in langs}
        runs["python"]["sleep_io_zenoh"] = []
        zenoh_argv, env = [sys.executable, "-c", _source(PY_ZENOH_SOURCE)], {**os.environ, **onboard_environment()}
        with _ZenohParents(Path(tmp)) as parents:
            for _ in range(rounds):
                for lang, argv in langs.items():
                    for arm in ("sleep", "sleep_io"):
                        runs[lang][arm].append(run_arm(argv, cycles, arm == "sleep_io"))
                parents.take_delivered()
                r = run_arm(zenoh_argv, cycles, True, env=env, tail=parents.argv_tail())
                r["delivered"] = parents.take_delivered()  # one put per measured cycle, none before
                runs["python"]["sleep_io_zenoh"].append(r)
    out: dict = {"rounds": rounds, "cycles": cycles, "period_ms": 1e3 * PERIOD_S}
    for lang, arms in runs.items():
        out[lang] = {}
        for arm, rs in arms.items():
            us = round(statistics.median(r["us"] for r in rs), 1)
            a = out[lang][arm] = {"us_per_cycle": us, "percent_at_50hz": round(100 * us * 1e-6 / PERIOD_S, 2),
                                  "runs_us": [r["us"] for r in rs],
                                  "reads_per_cycle": round(sum(r["reads"] for r in rs) / (cycles * rounds), 2),
                                  "sends_per_cycle": round(sum(r["sends"] for r in rs) / (cycles * rounds), 2)}
            if "process_us" in rs[0]:
                proc = round(statistics.median(r["process_us"] for r in rs), 1)
                a.update(process_us_per_cycle=proc, percent_at_50hz=round(100 * proc * 1e-6 / PERIOD_S, 2),
                         process_runs_us=[r["process_us"] for r in rs],
                         states_per_cycle=round(sum(r["states"] for r in rs) / (cycles * rounds), 2),
                         delivered_per_cycle=round(min(r["delivered"] for r in rs) / cycles, 2))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.host_floor", description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=at_least(1), default=3, help="alternated rounds of the four arms")
    ap.add_argument("--cycles", type=at_least(1), default=500, help="20 ms cycles per arm and round")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    try:
        r = measure(args.rounds, args.cycles)
    except (OSError, subprocess.TimeoutExpired) as e:
        print(f"bench.host_floor: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r))
    else:
        for lang in ("c", "python"):
            s, io = r[lang]["sleep"], r[lang]["sleep_io"]
            print(f"{lang:6s}: woken every 20 ms {s['us_per_cycle']:6.1f} us ({s['percent_at_50hz']} % at 50 Hz), "
                  f"and the tick's I/O {io['us_per_cycle']:6.1f} us ({io['percent_at_50hz']} %)")
        z = r["python"]["sleep_io_zenoh"]
        print(f"python: and the agent's Zenoh traffic {z['process_us_per_cycle']:6.1f} us ({z['percent_at_50hz']} %, "
              f"the whole process; main thread {z['us_per_cycle']:.1f} us)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
