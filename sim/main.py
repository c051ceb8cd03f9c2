"""formation-sim: one simulated vehicle behind PX4-SITL-style MAVLink UDP ports.

    formation-sim --scenario S --id I [--speed X] [--epoch E] [--bind H:P] [--remote H:P] [--gcs]

SimAutopilot + UdpTransport + a loop on absolute deadlines of the run clock: it sleeps until the next
outer-loop tick, reads what arrived meanwhile and catches the physics up to the clock (`run`). Bad
input: one line on stderr, exit 2. SIGINT / SIGTERM: exit 0 at once.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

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


class _Stop(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="formation-sim", description="Simulated PX4 multirotor speaking MAVLink over UDP.")
    p.add_argument("--scenario", required=True, help="scenario TOML file")
    p.add_argument("--id", required=True, type=int, help="vehicle id (MAVLink system id)")
    p.add_argument("--speed", type=float, default=None, help="clock speed factor (env FORMATION_SPEED)")
    p.add_argument("--epoch", type=float, default=None, help="clock epoch, unix s (env FORMATION_EPOCH)")
    p.add_argument("--bind", default=None, help="HOST:PORT to bind (default 127.0.0.1:14580+id-1)")
    p.add_argument("--remote", default=None, help="HOST:PORT to send to (default 127.0.0.1:14540+id-1)")
    p.add_argument("--gcs", action="store_true", help="also serve a GCS link 18570+id-1 -> 14550")
    return p


def _fail(message: str) -> int:
    print(f"formation-sim: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        if not 1 <= args.id <= 250:
            raise _UsageError(f"--id must be 1..250, got {args.id}")
        cfg = load_sim_config(args.scenario, args.id)
        clock = clock_from_env(args.speed, args.epoch)
        n = args.id - 1
        bind = parse_host_port(args.bind) if args.bind else ("127.0.0.1", OFFBOARD_BIND_BASE + n)
        remote = parse_host_port(args.remote) if args.remote else ("127.0.0.1", OFFBOARD_REMOTE_BASE + n)
    except (_UsageError, SimConfigError) as exc:
        return _fail(str(exc))
    except ValueError as exc:  # bad --speed / --epoch / HOST:PORT / environment
        return _fail(str(exc))
    try:
        transport = UdpTransport(bind, remote)
        gcs = UdpTransport(("127.0.0.1", GCS_BIND_BASE + n), ("127.0.0.1", GCS_REMOTE_PORT)) if args.gcs else None
    except OSError as exc:
        return _fail(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}")
    sockets = [transport] + ([gcs] if gcs else [])

    def stop(signum, frame):
        raise _Stop()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    print(f"formation-sim: vehicle {args.id} udp {bind[0]}:{bind[1]} -> {remote[0]}:{remote[1]}"
          f" speed {clock.speed:g}", file=sys.stderr, flush=True)
    try:
        run(SimAutopilot(cfg, transport, clock, gcs_transport=gcs), clock, sockets)
    except _Stop:
        pass
    finally:
        for s in sockets:
            s.close()
    return 0


def run(ap: SimAutopilot, clock, sockets, until_s: float | None = None) -> None:
    """Real-time loop: wake at each outer-loop tick of the run clock, read what arrived since, catch physics up.

    One wake-up per outer tick (100 per second at the default 100 Hz), whatever the input rate: a wake-up
    costs 40-55 us of CPU on the development VM, and waking for every datagram as well doubled them under a
    100 Hz setpoint stream. Nothing is lost by waiting: a setpoint is first used by the outer loop at its next
    tick either way (PX4's controllers too run on their own schedule); what does move is a reply (COMMAND_ACK,
    PARAM_VALUE, TIMESYNC), which leaves up to one outer period (10 ms) later than on arrival. `sockets` are
    only closed by the caller."""
    n_pos, dt, t0 = ap.n_pos, ap.dt, ap.t0_s
    while until_s is None or ap.t_s < until_s:
        ap.advance(clock.now())
        # The outer tick at step k runs when physics steps out of k: a step index on a tick boundary is a tick
        # still to run, so wake one physics step after the next boundary (not a period after it: late telemetry).
        k = ap.step_index
        wait = clock.wall_until(t0 + (-(-k // n_pos) * n_pos + 1) * dt)
        if wait > 0:
            time.sleep(wait)


if __name__ == "__main__":
    sys.exit(main())
