"""`formation router`: a Zenoh router as a Python process (no zenohd binary is needed).

    formation router [--listen ENDPOINT ...] [--connect ENDPOINT ...] [--lease-ms N] [--zenoh CFG]

Infrastructure mode: agents, the operator's `formation cmd` and the recorder are Zenoh *clients* of one or
more routers (scenario `[network] mode = "client"`, `connect = ["tcp/<router>:7447"]`); routers of one fleet
connect to each other with `--connect`. Where Wi-Fi multicast is unreliable this is the recommended set-up
(docs/DEPLOY.md). Defaults are safe: listen on tcp/127.0.0.1:7447 only, multicast scouting off; give the
router's real address explicitly (e.g. `--listen tcp/10.0.0.1:7447`). `--zenoh FILE` takes a complete
Zenoh JSON5 config instead (e.g. deploy/zenoh-router.json5, or launcher.secure's mTLS router config); its
`mode` must be "router".

Prints one line, `router ready <endpoints>`, once it listens; SIGINT / SIGTERM close the session and exit 0.
A router restarted on the same endpoints is found again by its clients (they redial, `connect/retry`).
"""

from __future__ import annotations

import json
import signal
import sys
import time

from agent.bus import listen_endpoints, zenoh_error_text
from agent.scenario import KEEP_ALIVE_RANGE, LEASE_MS_RANGE
from agent.signals import stop_on_signals

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


def router_config(listen=DEFAULT_LISTEN, connect=(), lease_ms: int | None = None, keep_alive: int = 4,
                  multicast_interface: str | None = None):
    """A zenoh.Config in router mode. Multicast scouting only on an interface you name."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(listen_endpoints(listen)))  # a Unix socket's folder made
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("transport/shared_memory/enabled", "false")  # off, as in agent.bus.zenoh_config (which says why)
    if multicast_interface:
        c.insert_json5("scouting/multicast/enabled", "true")
        c.insert_json5("scouting/multicast/interface", json.dumps(multicast_interface))
    else:
        c.insert_json5("scouting/multicast/enabled", "false")
    if connect:  # another router that is down now: dial it again soon
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 2000,
                                                    "period_increase_factor": 2.0}))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        c.insert_json5("transport/link/tx/keep_alive", json.dumps(int(keep_alive)))
    return c


def serve(cfg, stop, on_ready=None) -> int:
    """Open the router session and keep it open until stop() is true (polled every 0.1 s)."""
    import zenoh

    with zenoh.open(cfg) as session:
        if on_ready is not None:
            on_ready(session)
        while not stop():
            time.sleep(0.1)
    return 0


def add_parser(sub) -> None:
    r = sub.add_parser("router", help="run a Zenoh router (infrastructure mode: agents as its clients)")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447)")
    r.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router of the fleet, repeatable")
    r.add_argument("--lease-ms", type=int, help="transport lease: a silent client is dropped after this (ms)")
    r.add_argument("--keep-alive", type=int, default=4, help="keep-alives per lease (default 4)")
    r.add_argument("--multicast-interface", metavar="IFACE", help="also answer multicast scouting on IFACE")
    r.add_argument("--zenoh", metavar="CFG", help="a complete Zenoh JSON5 router config (replaces the flags)")
    r.set_defaults(func=main_args)


def main_args(args) -> int:
    import zenoh

    zenoh.init_log_from_env_or("warn")
    try:
        if args.zenoh:
            cfg = zenoh.Config.from_file(args.zenoh)
            mode = json.loads(cfg.get_json("mode") or '"peer"')
            if mode != "router":
                print(f"formation router: {args.zenoh}: mode is {mode!r}, expected \"router\"", file=sys.stderr)
                return 2
            endpoints = json.loads(cfg.get_json("listen/endpoints") or "[]")
        else:
            (lease_lo, lease_hi), (ka_lo, ka_hi) = LEASE_MS_RANGE, KEEP_ALIVE_RANGE  # the scenario's [network] ranges
            if args.lease_ms is not None and not lease_lo <= args.lease_ms <= lease_hi:
                print(f"formation router: --lease-ms must be {lease_lo}..{lease_hi}", file=sys.stderr)
                return 2
            if not ka_lo <= args.keep_alive <= ka_hi:
                print(f"formation router: --keep-alive must be {ka_lo}..{ka_hi}, got {args.keep_alive}",
                      file=sys.stderr)
                return 2
            endpoints = args.listen or list(DEFAULT_LISTEN)
            cfg = router_config(endpoints, args.connect, args.lease_ms, args.keep_alive, args.multicast_interface)
    except zenoh.ZError as exc:
        print(f"formation router: bad config: {zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    if isinstance(endpoints, dict):  # per-mode form {router: [...], peer: [...]}
        endpoints = endpoints.get("router", [])
    stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)

    def ready(_session) -> None:
        print(f"router ready {' '.join(endpoints)}", flush=True)

    try:
        return serve(cfg, stopped, ready)
    except zenoh.ZError as exc:
        print(f"formation router: cannot open the router on {' '.join(endpoints) or 'no endpoint'}: "
              f"{zenoh_error_text(exc)}", file=sys.stderr)
        return 1
