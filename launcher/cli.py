"""`formation`: the operator's command line (check, launch, cmd, report, plot, ...)."""

from __future__ import annotations

import argparse
import math
import sys

from agent.scenario import ScenarioError, load_scenario
from launcher.argtypes import at_least, positive


def _fail(msg: str, code: int = 2) -> int:
    print(f"formation: error: {msg}", file=sys.stderr)
    return code


def cmd_check(args) -> int:
    from launcher.check import analyse, render, to_json

    sc = load_scenario(args.scenario, args.set)
    result = analyse(sc)
    print(to_json(result) if args.json else render(sc, result))
    return 0 if result["configured"]["converges"] else 1


def cmd_report(args) -> int:
    from launcher.report import cli_report

    return cli_report(args)


def cmd_plot(args) -> int:
    from launcher.plots import cli_plot

    return cli_plot(args)


def cmd_launch(args) -> int:
    from launcher.launch import LaunchOptions, run_launch

    kw = dict(scenario=args.scenario, out=args.out, speed=args.speed, inproc=args.inproc, overrides=tuple(args.set),
              force=args.force, overwrite=args.overwrite, port_offset=args.port_offset, quiet=args.quiet,
              secure=args.secure, router=args.router, workers=args.workers,
              sims_per_process=args.sims_per_process, agents_per_process=args.agents_per_process,
              pin_cpus=args.pin_cpus, zenoh_link=args.zenoh_link)
    return run_launch(LaunchOptions(**kw))


def cmd_cmd(args) -> int:
    import zenoh

    from agent.bus import zenoh_error_text
    from agent.clock import clock_from_args
    from agent.command import send_command
    from agent.wire import P_MAX_M

    network = None
    fleet = args.fleet
    if args.scenario:
        sc = load_scenario(args.scenario)
        network, fleet = sc.network, args.fleet or sc.fleet
    target = None
    if args.command == "goto":
        if args.target is None:
            return _fail("goto needs --target X,Y,Z")
        try:
            target = tuple(float(x) for x in args.target.split(","))
        except ValueError:
            target = ()
        if len(target) != 3 or not all(math.isfinite(x) for x in target):
            return _fail(f"--target: expected X,Y,Z in metres, got {args.target!r}")
        if not all(abs(x) <= P_MAX_M for x in target):  # what every agent would refuse, silently
            return _fail(f"--target: each coordinate must be within +-{P_MAX_M:g} m, got {args.target!r}")
    try:
        clock = clock_from_args(args.speed, args.epoch)
    except ValueError as exc:
        return _fail(str(exc))
    try:
        res = send_command(fleet or "demo", args.command, start_in_s=args.start_in, target=target,
                           duration=args.duration, to=args.to, expect=args.expect, network=network,
                           config_file=args.zenoh, clock=clock, timeout_s=args.timeout)
    except zenoh.ZError as exc:  # a bad --zenoh file, or a session that cannot open with it
        return _fail(f"{f'--zenoh {args.zenoh}: ' if args.zenoh else ''}{zenoh_error_text(exc)}")
    acked = ", ".join(f"{v}: {r}" for v, r in sorted(res.acked.items())) or "nobody"
    print(f"{args.command} ({res.cid}) acked by {acked}")
    refused = {v: r for v, r in sorted(res.acked.items()) if r != "ok"}
    for v, r in refused.items():
        print(f"formation: vehicle {v} refused {args.command}: {r}", file=sys.stderr)
    if res.missing:
        print(f"formation: no ack within {args.timeout:g} s from vehicle(s) {', '.join(map(str, res.missing))}",
              file=sys.stderr)
        return 1
    if not res.expected:
        print("formation: no agent of this fleet is alive", file=sys.stderr)
        return 1
    if refused and args.command == "start":
        return 3  # a refused start (e.g. clocks out of sync): the fleet is not flying the formation
    return 0


def _ids(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 2,3,4, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description="Distributed multirotor formation control.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="graph and gain analysis of a scenario (Theorem 1, Corollary 1.1)")
    c.add_argument("scenario")
    c.add_argument("--json", action="store_true", help="print the analysis as one JSON object")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key")
    c.set_defaults(func=cmd_check)
    la = sub.add_parser("launch", help="fly a scenario on this machine: take-off, formation, landing; log, "
                        "report and plots in DIR")
    la.add_argument("scenario")
    la.add_argument("--out", metavar="DIR", help="run folder (default runs/<name>-<date>-<time>)")
    la.add_argument("--speed", type=float, default=1.0, help="run-clock speed factor for every process (1 = real "
                    "time)")
    la.add_argument("--inproc", action="store_true", help="every agent and simulator in this process, lockstep, "
                    "deterministic, faster than real time")
    la.add_argument("--workers", type=int, default=1, metavar="K", help="--inproc: split the vehicles over K "
                    "processes (default 1: everything in this process)")
    la.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key, "
                    "e.g. control.zeta=0")
    la.add_argument("--force", action="store_true", help="fly even when formation check says it cannot converge")
    la.add_argument("--overwrite", action="store_true", help="reuse a non-empty --out folder")
    la.add_argument("--port-offset", type=int, default=0, help="shift every MAVLink UDP port (runs side by side)")
    la.add_argument("--quiet", action="store_true", help="no live view")
    la.add_argument("--secure", metavar="KEYS_DIR", help="mTLS + access control through a fleet router, with the "
                    "keys of `formation keys` (docs/SECURITY.md)")
    la.add_argument("--router", action="store_true", help="run one local Zenoh router and make every process its "
                    "client (N links instead of a peer mesh: use it beyond ~16 vehicles, docs/PERFORMANCE.md)")
    la.add_argument("--sims-per-process", type=int, default=1, metavar="K", help="simulate K vehicles in each "
                    "formation-sim process (default 1, as PX4 SITL runs one instance per vehicle; more share "
                    "wake-ups and save CPU, docs/PERFORMANCE.md)")
    la.add_argument("--agents-per-process", type=int, default=1, metavar="K", help="run K vehicles' agents in each "
                    "formation-agent process, sharing one Zenoh session, a MAVLink link each (default 1, as "
                    "onboard; more share wake-ups and save CPU in a simulation on one machine, docs/PERFORMANCE.md)")
    la.add_argument("--pin-cpus", action="store_true", help="confine vehicle i's agent and simulator to CPU "
                    "(i - 1) mod the CPUs this launcher may use, so each pair shares one CPU's caches")
    la.add_argument("--zenoh-link", metavar="tcp|unix", help="how the run's processes meet over Zenoh on this "
                    "machine: TCP on loopback (the default) or Unix domain sockets, a socket per session")
    la.set_defaults(func=cmd_launch)
    cm = sub.add_parser("cmd", help="broadcast an operator command to a fleet and report who acknowledged")
    cm.add_argument("command", choices=("takeoff", "start", "land", "hold", "goto"))
    cm.add_argument("--fleet", help="fleet name (default: the scenario's, else demo)")
    cm.add_argument("--scenario", help="take the fleet name and [network] from this scenario")
    cm.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config file")
    cm.add_argument("--target", metavar="X,Y,Z", help="goto: world ENU position of the virtual leader, m")
    cm.add_argument("--duration", type=positive(9999.0), help="goto: seconds for the move")
    cm.add_argument("--start-in", type=at_least(0.0, float), default=3.0,
                    help="start: seconds ahead of now (default 3)")
    cm.add_argument("--to", type=_ids, help="only these vehicles act, e.g. 2,3")
    cm.add_argument("--expect", type=_ids, help="vehicles that must ack (default: every live agent)")
    cm.add_argument("--timeout", type=at_least(0.0, float), default=1.0, help="seconds to wait for acks (default 1)")
    cm.add_argument("--speed", type=float, help="run clock speed (FORMATION_SPEED)")
    cm.add_argument("--epoch", type=float, help="run clock epoch (FORMATION_EPOCH)")
    cm.set_defaults(func=cmd_cmd)
    r = sub.add_parser("report", help="recompute DIR/report.json from DIR/log.mcap + DIR/scenario.toml and print it")
    r.add_argument("dir", help="run directory")
    r.add_argument("--no-write", action="store_true", help="print only, leave DIR/report.json as it is")
    r.set_defaults(func=cmd_report)
    pl = sub.add_parser("plot", help="regenerate DIR/plots/*.png; with DIR_B, overlay the two runs")
    pl.add_argument("dir", help="run directory")
    pl.add_argument("other", nargs="?", default=None, metavar="DIR_B", help="a second run to overlay")
    pl.add_argument("--out", default=None, help="output folder (default DIR/plots, or DIR/plots/vs-<DIR_B> "
                    "when overlaying)")
    pl.set_defaults(func=cmd_plot)
    from launcher.router import add_parser as add_router_parser

    add_router_parser(sub)
    from launcher.keys import add_parser as add_keys_parser  # cryptography itself is imported only when used

    add_keys_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
