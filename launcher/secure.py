"""Zenoh configurations for a secure fleet: mutual TLS + access control by certificate common name.

Topology (chosen by experiment on Zenoh 1.10.2, loopback; docs/SECURITY.md has the measurements): every
member is a *client* of one *router* (a Python process in router mode started by `formation launch
--secure`, `python -m launcher.secure_router CONFIG` or any `zenoh.open` of the router config). Only the
router listens, on tls/127.0.0.1:<port>, with `enable_mtls`: a session without a certificate signed by
the fleet CA fails the TLS handshake and cannot open. The router carries the access-control policy and
applies it to every message that crosses a link, by the CN of the certificate on that link: a forged put
is dropped at the router's ingress, before it is routed to any agent. The clients carry no policy (a
member's own config cannot be trusted to restrict itself).

Who may do what (ingress = from that member into the fleet, egress = from the fleet to it); anything not
listed is denied (`default_permission: "deny"`), including every member whose CN is not in the fleet:

  vehicle-i   put            formation/<f>/vehicle/i/**            (state, status)
              liveliness_token, declare_queryable, reply   formation/<f>/vehicle/i/**  (alive, lastcmd)
              declare_subscriber  .../vehicle/<parent>/state, formation/<f>/cmd
              declare_liveliness_subscriber, liveliness_query  .../vehicle/<parent>/alive
              query          formation/<f>/vehicle/*/lastcmd       (late join)
              receives: its parents' state and alive tokens, cmd, the lastcmd replies and queries.
  operator    put            formation/<f>/cmd
              declare_subscriber  .../vehicle/*/status, .../vehicle/*/state; query .../vehicle/*/lastcmd;
              liveliness subscriber/query on .../vehicle/*/alive
  recorder    declare_subscriber  formation/<f>/** (and nothing else: it may only listen)
  everyone    receives the fleet's subscriber / queryable declarations (see access_control)

Private keys stay in their files (the configs hold paths, mode 0600 files); nothing here reads or prints
them.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterable, Mapping
from pathlib import Path

from agent.bus import zenoh_error_text
from agent.signals import stop_on_signals
from launcher import keys
from sim import ports

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
ROUTER_CN = "router"
OPERATOR_CN = "operator"
RECORDER_CN = "recorder"
CONFIG_MODE = 0o600  # the configs name key files: no reason for others to read them


# ------------------------------------------------------------------------------------------------ rules


def _rule(rid: str, flow: str, messages: Iterable[str], key_exprs: Iterable[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(key_exprs)}


def vehicle_rules(fleet: str, vid: int, parents: Iterable[int]) -> list[dict]:
    """What vehicle `vid` may send and receive (the keys agent/bus.py uses, nothing more)."""
    own = f"formation/{fleet}/vehicle/{vid}/**"
    parents = sorted(set(parents))
    parent_state = [f"formation/{fleet}/vehicle/{p}/state" for p in parents]
    parent_alive = [f"formation/{fleet}/vehicle/{p}/alive" for p in parents]
    cmd = f"formation/{fleet}/cmd"
    lastcmd_all = f"formation/{fleet}/vehicle/*/lastcmd"
    parent_clock = [f"formation/{fleet}/vehicle/{q}/clock" for q in parents]
    own_clock = f"formation/{fleet}/vehicle/{vid}/clock"
    p = f"v{vid}"
    rules = [
        _rule(f"{p}-put", "ingress", ["put"], [own]),
        _rule(f"{p}-own-decl", "ingress", ["liveliness_token", "declare_queryable", "reply"], [own]),
        _rule(f"{p}-sub", "ingress", ["declare_subscriber"], parent_state + [cmd]),
        _rule(f"{p}-query", "ingress", ["query"], [lastcmd_all]),
        _rule(f"{p}-recv", "egress", ["put"], parent_state + [cmd]),
        _rule(f"{p}-replies", "egress", ["reply"], [lastcmd_all]),
        # a late joiner's query arrives with its own key expression (vehicle/*/lastcmd), not this vehicle's
        _rule(f"{p}-queries", "egress", ["query"], [lastcmd_all]),
        # clock-offset pings (agent/timesync): its children ping its clock queryable, it pings its parents'
        _rule(f"{p}-clock-pinged", "egress", ["query"], [own_clock]),
    ]
    if parent_clock:
        rules += [_rule(f"{p}-clock-ping", "ingress", ["query"], parent_clock),
                  _rule(f"{p}-clock-pong", "egress", ["reply"], parent_clock)]
    if parent_alive:
        rules += [_rule(f"{p}-live-sub", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                        parent_alive),
                  _rule(f"{p}-live-recv", "egress", ["liveliness_token"], parent_alive)]
    return rules


def operator_rules(fleet: str) -> list[dict]:
    f = f"formation/{fleet}"
    watch = [f"{f}/vehicle/*/status", f"{f}/vehicle/*/state"]
    return [
        _rule("op-put", "ingress", ["put"], [f"{f}/cmd"]),
        _rule("op-sub", "ingress", ["declare_subscriber"], watch),
        _rule("op-query", "ingress", ["query"], [f"{f}/vehicle/*/lastcmd"]),
        _rule("op-live", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [f"{f}/vehicle/*/alive"]),
        _rule("op-recv", "egress", ["put"], watch),
        _rule("op-replies", "egress", ["reply"], [f"{f}/vehicle/*/lastcmd"]),
        _rule("op-live-recv", "egress", ["liveliness_token"], [f"{f}/vehicle/*/alive"]),
    ]


def recorder_rules(fleet: str) -> list[dict]:
    f = f"formation/{fleet}/**"
    return [_rule("rec-sub", "ingress", ["declare_subscriber"], [f]),
            _rule("rec-recv", "egress", ["put"], [f])]


def access_control(fleet: str, parents: Mapping[int, Iterable[int]]) -> dict:
    """The router's policy for a fleet whose vehicle ids map to their parents' ids."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def member(cn: str, its_rules: list[dict]) -> None:
        sid = f"s-{cn}"
        rules.extend(its_rules)
        subjects.append({"id": sid, "cert_common_names": [cn]})
        policies.append({"id": f"p-{cn}", "rules": [r["id"] for r in its_rules], "subjects": [sid]})

    for vid in sorted(parents):
        member(keys.vehicle_cn(vid), vehicle_rules(fleet, vid, parents[vid]))
    member(OPERATOR_CN, operator_rules(fleet))
    member(RECORDER_CN, recorder_rules(fleet))
    # Every member learns the fleet's subscriber and queryable declarations (metadata, never data): a
    # client only sends a put for which it knows a matching subscriber, so without this a forged put would
    # simply stay in the forger's process. With it the forgery really reaches the router and is dropped
    # there (the router logs "unauthorized to Put (ingress)"), and publishers' matching status works.
    rules.append(_rule("fleet-declarations", "egress", ["declare_subscriber", "declare_queryable"],
                       [f"formation/{fleet}/**"]))
    policies.append({"id": "p-fleet-declarations", "rules": ["fleet-declarations"],
                     "subjects": [s["id"] for s in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ----------------------------------------------------------------------------------------------- configs


def tls_section(keys_dir: str | Path, cn: str) -> dict:
    """transport/link/tls for member `cn`: its own key + certificate both ways, the fleet CA as the only
    root, mutual authentication on."""
    m = keys.member_paths(keys_dir, cn)
    ca = keys.ca_paths(keys_dir)[1]
    for path in (ca, m.cert, m.key):
        if not path.exists():
            raise keys.KeysError(f"{path}: missing (formation keys issue {keys_dir} ... creates it)")
    k, c = str(m.key.resolve()), str(m.cert.resolve())
    return {"root_ca_certificate": str(ca.resolve()), "enable_mtls": True, "verify_name_on_connect": True,
            "listen_certificate": c, "listen_private_key": k, "connect_certificate": c, "connect_private_key": k}


def _base(mode: str, tls: dict) -> dict:
    return {"mode": mode, "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": tls}, "shared_memory": {"enabled": False}}}  # SHM off: agent.bus.zenoh_config


def router_config(keys_dir: str | Path, fleet: str, parents: Mapping[int, Iterable[int]], port: int) -> dict:
    c = _base("router", tls_section(keys_dir, ROUTER_CN))
    c["listen"] = {"endpoints": [f"tls/127.0.0.1:{port}"]}
    c["connect"] = {"endpoints": []}
    c["access_control"] = access_control(fleet, parents)
    return c


def client_config(keys_dir: str | Path, cn: str, port: int) -> dict:
    """A member's session: a client of the router on tls/127.0.0.1:port, listening nowhere."""
    keys.check_cn(cn)
    c = _base("client", tls_section(keys_dir, cn))
    c["listen"] = {"endpoints": []}
    c["connect"] = {"endpoints": [f"tls/127.0.0.1:{port}"], "timeout_ms": 10000,
                    "exit_on_failure": True}
    return c


def write_config(path: str | Path, cfg: dict) -> Path:
    """JSON is JSON5: zenoh.Config.from_file reads it. Mode 0600 from creation."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, CONFIG_MODE)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    return path


def fleet_parents(scenario) -> dict[int, list[int]]:
    """Vehicle id -> its parents' ids, from an agent.scenario.Scenario."""
    return {v.id: [e.parent for e in scenario.parents(v.id)] for v in scenario.vehicles}


def prepare_secure_run(keys_dir: str | Path, scenario, out_dir: str | Path, port: int | None = None) -> dict:
    """Write every config a secure run needs into out_dir/zenoh/ and return their paths:
    {"router": path, "port": int, "agent": {vid: path}, "operator": path, "recorder": path}.

    Every member needs its key + certificate in keys_dir (refused with KeysError, before anything is
    started, when one is missing). The caller starts the router first (`run_router(path, ready)` in a
    process) and then the clients with `--zenoh <path>`."""
    keys_dir = Path(keys_dir)
    parents = fleet_parents(scenario)
    missing = [cn for cn in [ROUTER_CN, OPERATOR_CN, RECORDER_CN] + [keys.vehicle_cn(v) for v in parents]
               if not keys.member_paths(keys_dir, cn).key.exists()]
    if missing or not keys.ca_paths(keys_dir)[1].exists():
        hint = " ".join(f"--vehicle {c[8:]}" if c.startswith("vehicle-") else f"--{c}" for c in missing)
        raise keys.KeysError(f"{keys_dir}: keys missing for {', '.join(missing) or 'the CA'} "
                             f"(formation keys init / issue {hint})")
    # Below the ephemeral range, so that nothing takes the port before the router binds it (sim.ports).
    port = port or ports.free_port(socket.SOCK_STREAM)
    d = Path(out_dir) / "zenoh"
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    out = {"port": port,
           "router": write_config(d / "router.json5", router_config(keys_dir, scenario.fleet, parents, port)),
           "operator": write_config(d / "operator.json5", client_config(keys_dir, OPERATOR_CN, port)),
           "recorder": write_config(d / "recorder.json5", client_config(keys_dir, RECORDER_CN, port)),
           "agent": {}}
    for vid in parents:
        out["agent"][vid] = write_config(d / f"agent-{vid}.json5", client_config(keys_dir, keys.vehicle_cn(vid),
                                                                                 port))
    return out


# ------------------------------------------------------------------------------------------------ router


def run_router(config_path: str | Path, stop=None, on_ready=None) -> int:
    """Open the fleet's router session from its config and keep it open until stop() is true (polled every
    0.1 s). The router holds the access-control policy: without it the clients reach nothing."""
    import time

    import zenoh

    cfg = zenoh.Config.from_file(str(config_path))
    with zenoh.open(cfg) as session:
        if on_ready is not None:
            on_ready(session)
        while not (stop and stop()):
            time.sleep(0.1)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m launcher.secure router CONFIG`: the secure fleet's router process. Prints one line,
    "router ready <endpoint>", once it listens (the launcher and the tests wait for it); SIGINT / SIGTERM
    close the session and exit 0. Logs only what Zenoh logs at RUST_LOG (default warn): paths, never keys."""
    import argparse
    import signal
    import sys

    import zenoh

    p = argparse.ArgumentParser(prog="python -m launcher.secure")
    p.add_argument("role", choices=["router"])
    p.add_argument("config", help="router JSON5 config written by prepare_secure_run")
    args = p.parse_args(argv)
    zenoh.init_log_from_env_or("warn")
    stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)
    try:
        endpoints = json.loads(Path(args.config).read_text(encoding="utf-8"))["listen"]["endpoints"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"launcher.secure: {args.config}: not a router config ({exc.__class__.__name__})", file=sys.stderr)
        return 2

    def ready(_session) -> None:
        print(f"router ready {' '.join(endpoints)}", flush=True)

    try:
        return run_router(args.config, stopped, ready)
    except zenoh.ZError as exc:
        print(f"launcher.secure: cannot open the router: {zenoh_error_text(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
