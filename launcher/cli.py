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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description="Distributed multirotor formation control.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="graph and gain analysis of a scenario (Theorem 1, Corollary 1.1)")
    c.add_argument("scenario")
    c.add_argument("--json", action="store_true", help="print the analysis as one JSON object")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key")
    c.set_defaults(func=cmd_check)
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
