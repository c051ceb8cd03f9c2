"""A bare Zenoh publisher / subscriber pair in two processes: the one-way latency floor of this machine.

    python -m bench.zenoh_pair sub --key K --out FILE      # until SIGINT/SIGTERM, then writes FILE
    python -m bench.zenoh_pair pub --key K --rate HZ       # until SIGINT/SIGTERM

The publisher sends a state-sized msgpack map (~110 bytes, its `time.time()` inside) with the agents' state
QoS (DROP, express, REAL_TIME) at HZ on absolute deadlines; the subscriber (a default-callback subscriber,
as the agents have) stamps each sample with `time.time()` on arrival and, when stopped, writes
[[recv_t, one_way_s], ...] as JSON. Both use the agents' default network config (peer, loopback, multicast
scouting on lo), or with `--scenario FILE` that scenario's [network] (a run's: its router or its Unix sockets), as
the agents then do.
bench/scale.py runs the pair alongside the fleet, so both see the same load.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import msgpack

from agent.signals import stop_on_signals
from launcher.argtypes import positive


def _session(scenario: str | None = None):
    """The agents' default config (peer mesh), or the [network] of a run's scenario (bench.scale: the same links and
    path the agents' samples take)."""
    import zenoh

    from agent.bus import zenoh_config
    from agent.scenario import load_scenario

    return zenoh, zenoh.open(zenoh_config(load_scenario(scenario).network if scenario else None))


def sub(key: str, out: str, scenario: str | None = None) -> int:
    stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)
    rows: list[tuple[float, float]] = []
    zenoh, s = _session(scenario)
    with s:
        def cb(sample) -> None:
            now = time.time()
            m = msgpack.unpackb(sample.payload.to_bytes())
            rows.append((now, now - m["t"]))

        sb = s.declare_subscriber(key, cb)
        print("sub ready", flush=True)
        while not stopped():
            time.sleep(0.1)
        sb.undeclare()
    with open(out, "w") as f:
        json.dump(rows, f)
    return 0


def pub(key: str, rate_hz: float, scenario: str | None = None) -> int:
    stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)
    zenoh, s = _session(scenario)
    with s:
        p = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, express=True,
                                priority=zenoh.Priority.REAL_TIME)
        deadline = time.monotonic() + 10.0
        while not p.matching_status.matching and time.monotonic() < deadline and not stopped():
            time.sleep(0.01)
        print("pub ready", flush=True)
        packer = msgpack.Packer()
        period = 1.0 / rate_hz
        seq = 0
        t_next = time.monotonic()
        while not stopped():
            p.put(packer.pack({"ver": 1, "id": 1, "seq": seq, "t": time.time(), "p": (1.0, 2.0, 3.0),
                               "vel": (0.1, 0.2, 0.3), "phase": "FORMATION", "run": 12345}))
            seq += 1
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        p.undeclare()
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.zenoh_pair")
    ap.add_argument("role", choices=("pub", "sub"))
    ap.add_argument("--key", required=True)
    ap.add_argument("--rate", type=positive(), default=100.0)
    ap.add_argument("--out")
    ap.add_argument("--scenario", metavar="FILE", help="take the session's [network] from this scenario (a run's)")
    a = ap.parse_args(argv)
    return sub(a.key, a.out, a.scenario) if a.role == "sub" else pub(a.key, a.rate, a.scenario)


if __name__ == "__main__":
    sys.exit(main())
