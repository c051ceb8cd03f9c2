"""`formation`: the operator's command line (check, launch, cmd, report, plot, ...)."""

from __future__ import annotations

import argparse
import sys

from agent.scenario import ScenarioError, load_scenario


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

    return run_launch(LaunchOptions(
        scenario=args.scenario, out=args.out, speed=args.speed, inproc=args.inproc, overrides=tuple(args.set),
        force=args.force, overwrite=args.overwrite, port_offset=args.port_offset, quiet=args.quiet))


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
    la.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key, "
                    "e.g. control.zeta=0")
    la.add_argument("--force", action="store_true", help="fly even when formation check says it cannot converge")
    la.add_argument("--overwrite", action="store_true", help="reuse a non-empty --out folder")
    la.add_argument("--port-offset", type=int, default=0, help="shift every MAVLink UDP port (runs side by side)")
    la.add_argument("--quiet", action="store_true", help="no live view")
    la.set_defaults(func=cmd_launch)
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
