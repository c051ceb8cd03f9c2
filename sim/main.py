"""formation-sim: simulated vehicles behind PX4-SITL-style MAVLink UDP ports, one per vehicle.

    formation-sim --scenario S --id I [--speed X] [--epoch E] [--bind H:P] [--remote H:P] [--gcs]
    formation-sim --scenario S --id I --id J ... [--bind H:P --bind H:P ...] [--remote H:P ...]

SimAutopilot + UdpTransport per vehicle + a loop on absolute deadlines of the run clock: it sleeps until the
next outer-loop tick, reads what arrived meanwhile and catches the physics up to the clock (`run_many`). With several
`--id`s one process simulates them all, each with its own ports and MAVLink system id, as one Gazebo serves many
PX4 SITL instances; they share the wake-ups (one per outer tick for all, not one per vehicle), which is what a
vehicle's simulation costs most on a loaded machine (docs/PERFORMANCE.md). `--bind` / `--remote`, when given,
are given once per `--id`, in the same order. Bad input: one line on stderr, exit 2. SIGINT / SIGTERM: exit 0 at
once.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time

from sim import kernel, kernel_aot
from sim.autopilot import SimAutopilot
from sim.clock import clock_from_env
from sim.config import SimConfigError, load_sim_config
from sim.transport import UdpTransport, parse_host_port

OFFBOARD_BIND_BASE = 14580
OFFBOARD_REMOTE_BASE = 14540
GCS_BIND_BASE = 18570
GCS_REMOTE_PORT = 14550


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise _UsageError(message)


class _Stop(BaseException):
    """SIGINT / SIGTERM. Not an Exception: no `except Exception` on the way (a message handler's) may swallow it."""


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="formation-sim", description="Simulated PX4 multirotor speaking MAVLink over UDP.")
    p.add_argument("--scenario", help="scenario TOML file (required)")
    p.add_argument("--id", type=int, action="append", help="vehicle id (MAVLink system id, required); "
                   "repeat it to simulate several vehicles in this process")
    p.add_argument("--build-kernel", action="store_true",
                   help="compile the inner loop ahead of time for FORMATION_SIM_KERNEL=aot (needs numba and a C "
                   "compiler; into $FORMATION_KERNEL_DIR or ~/.cache/zenoh-formation/kernel), then exit")
    p.add_argument("--speed", type=float, default=None, help="clock speed factor (env FORMATION_SPEED)")
    p.add_argument("--epoch", type=float, default=None, help="clock epoch, unix s (env FORMATION_EPOCH)")
    p.add_argument("--bind", action="append", default=None,
                   help="HOST:PORT to bind (default 127.0.0.1:14580+id-1); once per --id")
    p.add_argument("--remote", action="append", default=None,
                   help="HOST:PORT to send to (default 127.0.0.1:14540+id-1); once per --id")
    p.add_argument("--gcs", action="store_true", help="also serve a GCS link 18570+id-1 -> 14550")
    return p


def _fail(message: str) -> int:
    print(f"formation-sim: {message}", file=sys.stderr)
    return 2


def _ports(given: list[str] | None, ids: list[int], base: int, flag: str) -> list[tuple[str, int]]:
    if given is None:
        return [("127.0.0.1", base + vid - 1) for vid in ids]
    if len(given) != len(ids):
        raise _UsageError(f"{flag} given {len(given)} time(s) for {len(ids)} --id(s): give it once per --id")
    return [parse_host_port(hp) for hp in given]


def _build_kernel() -> int:
    directory = kernel_aot.kernel_dir()
    try:
        path = kernel_aot.build(directory)
    except kernel_aot.KernelBuildError as exc:
        return _fail(str(exc))
    print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        if args.build_kernel:
            return _build_kernel()
        if args.scenario is None or not args.id:
            raise _UsageError("--scenario and --id are required")
        kernel_aot.select()
        ids = args.id
        for vid in ids:
            if not 1 <= vid <= 250:
                raise _UsageError(f"--id must be 1..250, got {vid}")
        if len(set(ids)) != len(ids):
            raise _UsageError(f"--id {max(ids, key=ids.count)} given twice")
        binds = _ports(args.bind, ids, OFFBOARD_BIND_BASE, "--bind")
        remotes = _ports(args.remote, ids, OFFBOARD_REMOTE_BASE, "--remote")
        cfgs = [load_sim_config(args.scenario, vid) for vid in ids]
        clock = clock_from_env(args.speed, args.epoch)
    except (_UsageError, SimConfigError, kernel_aot.KernelBuildError) as exc:
        return _fail(str(exc))
    except ValueError as exc:  # bad --speed / --epoch / HOST:PORT / environment
        return _fail(str(exc))
    sockets = []
    pairs = []
    try:
        for vid, bind, remote in zip(ids, binds, remotes, strict=True):
            try:
                transport = UdpTransport(bind, remote)
            except OSError as exc:
                return _fail(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}")
            sockets.append(transport)
            gcs = None
            if args.gcs:
                port = GCS_BIND_BASE + vid - 1
                try:
                    gcs = UdpTransport(("127.0.0.1", port), ("127.0.0.1", GCS_REMOTE_PORT))
                except OSError as exc:
                    return _fail(f"cannot bind UDP 127.0.0.1:{port}: {exc.strerror or exc}")
                sockets.append(gcs)
            pairs.append((transport, gcs))

        def stop(signum, frame):
            # Once, then the copies are ignored: signals come in bursts (PR_SET_PDEATHSIG fires once per thread of
            # a dying launcher that this process is passed on to). A second _Stop in the clean-up below would end
            # the process with a traceback, a SIGTERM after Python restored the default handler at exit with -15.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            raise _Stop()

        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
        for vid, bind, remote in zip(ids, binds, remotes, strict=True):
            print(f"formation-sim: vehicle {vid} udp {bind[0]}:{bind[1]} -> {remote[0]}:{remote[1]}"
                  f" speed {clock.speed:g} kernel {kernel.BACKEND}", file=sys.stderr, flush=True)
        t0_s = clock.now()
        aps = [SimAutopilot(cfg, transport, clock, gcs_transport=gcs, t0_s=t0_s)
               for cfg, (transport, gcs) in zip(cfgs, pairs, strict=True)]
        run_many(aps, clock)
    except _Stop:
        pass
    finally:
        for s in sockets:
            s.close()
    return 0


# A stall of the process longer than this (run seconds) pauses the simulated world instead of being caught up.
MAX_CATCH_UP_S = 0.1
PAUSE_NOTE_S = 10.0


def run_many(aps: list[SimAutopilot], clock, until_s: float | None = None) -> None:
    """Real-time loop: wake when a vehicle has telemetry to send (`SimAutopilot.next_wake_s`: one physics step
    after the outer tick it is due at, and at least every MAX_WAKE_GAP_S), read what arrived since, catch physics
    up, for every vehicle of the process in turn.

    A wake-up costs 40-55 us of CPU on the development VM and leaves the next outer tick cold, so the loop wakes
    for what must leave on time, not for every tick or every datagram: at the agents' 50 Hz telemetry, 50 times a
    second instead of 100. Nothing is lost by waiting: the kernel stamps each datagram's arrival
    (sim/transport.py), and each outer tick of the catch-up first handles the datagrams that had arrived by one
    physics step after it, which is what it would have read had the loop woken for it (PX4's controllers too run
    on their own schedule, and use a setpoint at their next tick). What does move is a reply (COMMAND_ACK,
    PARAM_VALUE, TIMESYNC), which leaves up to MAX_WAKE_GAP_S (20 ms) later than on arrival. Without arrival
    stamps the loop wakes at every outer tick, as it used to. Vehicles built with one t0_s share their tick
    boundaries, so the loop wakes once for all of them.

    A process starved of CPU for longer than MAX_CATCH_UP_S does not simulate the whole stall at once: the
    simulated world pauses for the excess (whole outer periods), as PX4 SITL's lockstep does when its simulator
    falls behind. Caught up, the stall's physics would run on the setpoint read at its end, open loop, with the
    telemetry the clients steer by arriving only afterwards; with the pause, the clients' setpoints queued in the
    stall are read at the instant where physics stopped, and the vehicle flies on from there."""
    said_s = -math.inf  # run time of the last line about a pause: at most one every PAUSE_NOTE_S
    while until_s is None or min(ap.run_clock_s for ap in aps) < until_s:
        now = clock.now()
        wake = None
        for ap in aps:
            period = ap.dt_pos
            lag = now - ap.run_clock_s
            if lag > MAX_CATCH_UP_S + period:
                pause_s = math.floor((lag - MAX_CATCH_UP_S) / period) * period
                ap.paused_s += pause_s
                if now - said_s >= PAUSE_NOTE_S:
                    said_s = now
                    print(f"formation-sim: vehicle {ap.cfg.vehicle_id}: starved of CPU {lag:.2f} s, its world paused "
                          f"{pause_s:.2f} s ({ap.paused_s:.2f} s in all): this machine runs the simulation slower "
                          "than real time", file=sys.stderr, flush=True)
            ap.advance(now - ap.paused_s)
            due = ap.next_wake_s()
            if wake is None or due < wake:
                wake = due
        wait = clock.wall_until(wake)
        if wait > 0:
            time.sleep(wait)


if __name__ == "__main__":
    sys.exit(main())
