"""`formation-agent`: one vehicle's agent process (DESIGN.md "Command line").

    formation-agent --scenario S --id I [--zenoh CONFIG.json5] [--mavlink URL] [--speed X] [--epoch E]
                    [--on-exit hold|land] [--set key=value ...]

Several vehicles' agents in one process (a simulation of many vehicles on one machine; onboard, one agent is one
process): repeat --id, and give --mavlink and --zenoh once per --id, in the same order, or not at all. Each agent
keeps its own MAVLink link, keys, liveliness token and queryables, as in a process of its own; agents given the same
Zenoh config (no --zenoh: the scenario's [network]) share one Zenoh session, those given different files (a
certificate per vehicle) have one each. They share the process's wake-ups (they tick back to back at each deadline,
agent.loop.run_agents) and Zenoh's runtime threads. With [comms] tick_stagger_ms > 0 the deadlines are on the run
clock's grid at the phase of the process's first vehicle in parents-first order, and its vehicles tick in that order.

Bad input: one line on stderr, exit status 2 (no traceback). A resource that cannot be opened (MAVLink
port in use, Zenoh endpoint) -> one line, exit 1. SIGINT / SIGTERM: the airborne vehicle is handed to
PX4 Hold or lands (--on-exit, default comms.lost_action), the Zenoh session is closed, exit 0 within 2 s;
a shutdown that hangs (a library stuck in its close) is ended after SHUTDOWN_WATCHDOG_S: every thread's stack on
stderr, exit 1.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import signal
import sys

from agent.signals import stop_on_signals

SHUTDOWN_WATCHDOG_S = 5.0  # hand-over + ack wait (<= 0.6 s) + undeclare + session close, with a margin


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, as for every other bad input
        print(f"formation-agent: {message}", file=sys.stderr)
        raise SystemExit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="formation-agent", description="One vehicle's formation agent (Zenoh + MAVLink).")
    p.add_argument("--scenario", required=True, help="scenario TOML file")
    p.add_argument("--id", type=int, action="append", required=True,
                   help="vehicle id in the scenario (repeat it for several agents in this process)")
    p.add_argument("--zenoh", metavar="CONFIG", action="append", default=[],
                   help="Zenoh JSON5 config file (replaces [network]); one per --id")
    p.add_argument("--mavlink", metavar="URL", action="append", default=[],
                   help="udpin:H:P | udpout:H:P | tcp:H:P | /dev/tty..:BAUD; one per --id")
    p.add_argument("--speed", type=float, help="run clock speed (FORMATION_SPEED)")
    p.add_argument("--epoch", type=float, help="run clock epoch, Unix s (FORMATION_EPOCH)")
    p.add_argument("--on-exit", choices=("hold", "land"), help="on SIGINT/SIGTERM (default comms.lost_action)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scenario override")
    return p


def _fail(msg: str, code: int = 2) -> int:
    print(f"formation-agent: {msg}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    ids = args.id
    if len(set(ids)) != len(ids):
        return _fail(f"--id {_repeated(ids)} given twice")
    for opt in ("zenoh", "mavlink"):
        given = getattr(args, opt)
        if given and len(given) != len(ids):
            return _fail(f"--{opt} given {len(given)} time(s) for {len(ids)} --id: give one per --id, or none")
    from agent.clock import clock_from_args
    from agent.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario, args.set)
        vehicles = [sc.vehicle(vid) for vid in ids]
    except ScenarioError as exc:
        return _fail(str(exc))
    try:
        clock = clock_from_args(args.speed, args.epoch)
    except ValueError as exc:
        return _fail(str(exc))

    import zenoh

    from agent.bus import ZenohBus, zenoh_config, zenoh_error_text
    from agent.loop import Agent, run_agents, shutdown_agents, tick_phase_s
    from agent.mavlink_link import MavlinkLink, link_frame_options
    from agent.mavlink_transport import default_url, open_transport
    from agent.scenario import parents_first

    # One Zenoh config per distinct --zenoh file (None: the scenario's [network]), and one session per config:
    # agents given one config share a session, as Zenoh intends one per process (a sample for several of them
    # crosses the network once, a sibling's state is delivered inside its put); a file each (a certificate per
    # vehicle) keeps a session each.
    zfiles = args.zenoh or [None] * len(ids)
    cfgs = {}
    for zfile in zfiles:
        if zfile in cfgs:
            continue
        try:
            cfgs[zfile] = zenoh_config(sc.network, zfile)
        except Exception as exc:  # zenoh raises ZError for a bad or missing file
            return _fail(f"--zenoh {zfile}: {zenoh_error_text(exc)}")

    links: list[MavlinkLink | None] = []
    with contextlib.ExitStack() as stack:
        for i, vehicle in enumerate(vehicles):
            if vehicle.role == "virtual":
                links.append(None)
                continue
            url = args.mavlink[i] if args.mavlink else vehicle.mavlink or default_url(vehicle.id)
            try:
                transport = open_transport(url)
            except ValueError as exc:
                return _fail(str(exc))
            except OSError as exc:
                return _fail(f"cannot open MAVLink {url}: {exc.strerror or exc}", 1)
            link = MavlinkLink(transport, clock, sysid=vehicle.id, telemetry_hz=sc.control.rate_hz,
                               **link_frame_options(sc, vehicle.id))
            stack.callback(link.close)  # closed last, after every session
            links.append(link)

        stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)
        agents = []
        sessions = {}
        for vehicle, zfile, link in zip(vehicles, zfiles, links, strict=True):
            session = sessions.get(zfile)
            if session is None:
                try:
                    session = zenoh.open(cfgs[zfile])
                except Exception as exc:
                    return _fail(f"cannot open the Zenoh session: {zenoh_error_text(exc)}", 1)
                stack.enter_context(session)
                sessions[zfile] = session
            bus = ZenohBus(session, sc.fleet, vehicle.id, [e.parent for e in sc.parents(vehicle.id)], clock,
                           state_intake=sc.comms.state_intake)
            agents.append(Agent(sc, vehicle.id, bus, clock, link, on_exit=args.on_exit))
        # [comms] tick_stagger_ms: the process ticks at the phase of its first vehicle in parents-first order, and its
        # vehicles in that order (a child of a sibling then uses the sibling's state of the same round).
        if sc.comms.tick_stagger_ms > 0:
            rank = {vid: i for i, vid in enumerate(parents_first(sc))}
            agents.sort(key=lambda a: rank[a.vid])
        try:
            run_agents(agents, stopped, phase_s=tick_phase_s(sc, agents[0].vid))
        finally:
            # From here the process must end, whatever a library does in its close. (An agent once stayed
            # in a futex wait after SIGTERM; that was its signal handler, deadlocked before this point, and
            # agent/signals.py fixed it.) faulthandler's watchdog is a C thread: it needs no GIL to print
            # every thread's stack to stderr (the run folder's agent log) and _exit(1).
            faulthandler.dump_traceback_later(SHUTDOWN_WATCHDOG_S, exit=True)
            shutdown_agents(agents)
            for a in agents:
                a.bus.close()
    faulthandler.cancel_dump_traceback_later()
    return 0


def _repeated(ids: list[int]) -> int:
    return next(v for i, v in enumerate(ids) if v in ids[:i])


if __name__ == "__main__":
    sys.exit(main())
