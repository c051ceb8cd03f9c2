"""The shipped Wi-Fi Zenoh configs (deploy/): a vehicle that goes silent (frozen with SIGSTOP: the socket stays
open, nothing is sent - what a vehicle out of Wi-Fi range looks like) is detected by the rest of the fleet in
under 1 s through the transport lease (its liveliness token is deleted), and the configs as shipped parse.

Real processes on loopback: `formation router --zenoh <deploy/zenoh-router.json5 on 127.0.0.1>`, a "vehicle"
process on deploy/zenoh-wifi-client.json5 holding a liveliness token, the observer (this test) on the same
client config. The endpoints are the only thing changed (192.168.50.x -> 127.0.0.1:<free port>)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from sim.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"

VEHICLE = """
import sys, time, zenoh
with zenoh.open(zenoh.Config.from_file(sys.argv[1])) as s:
    tok = s.liveliness().declare_token(sys.argv[2])
    print("up", flush=True)
    while True:
        time.sleep(1)
"""


def _localised(name: str, port: int, tmp_path: Path) -> Path:
    text = (DEPLOY / name).read_text()
    text = re.sub(r"tcp/192\.168\.50\.\d+:7447", f"tcp/127.0.0.1:{port}", text)
    out = tmp_path / name
    out.write_text(text)
    return out


def test_shipped_configs_parse_with_sub_second_leases():
    for name, mode in [("zenoh-router.json5", "router"), ("zenoh-wifi-client.json5", "client"),
                       ("zenoh-wifi-peer.json5", "peer")]:
        c = zenoh.Config.from_file(str(DEPLOY / name))
        assert c.get_json("mode") == f'"{mode}"'
        lease, ka = int(c.get_json("transport/link/tx/lease")), int(c.get_json("transport/link/tx/keep_alive"))
        assert lease < 1000 and ka >= 3, (name, lease, ka)
        for ep in zenoh.Config.from_file(str(DEPLOY / name)).get_json("listen/endpoints").strip("[]").split(","):
            assert "0.0.0.0" not in ep and "[::]" not in ep, (name, ep)  # never every interface
    unit = (DEPLOY / "formation-agent@.service").read_text()
    assert "--id %i" in unit and "EnvironmentFile=" in unit and "Restart=on-failure" in unit


@pytest.mark.slow
def test_a_frozen_vehicle_is_detected_in_under_a_second(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    router_cfg = _localised("zenoh-router.json5", port, tmp_path)
    client_cfg = _localised("zenoh-wifi-client.json5", port, tmp_path)
    key = f"formation/l{uuid.uuid4().hex[:8]}/vehicle/7/alive"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs: list[subprocess.Popen] = []
    events: list[tuple[float, str]] = []
    cv = threading.Condition()

    def on_alive(sample):
        with cv:
            events.append((time.monotonic(), str(sample.kind).rsplit(".", 1)[-1]))
            cv.notify_all()

    def wait_kind(kind: str, after: float, timeout_s: float):
        end = time.monotonic() + timeout_s
        with cv:
            while time.monotonic() < end:
                hit = [t for t, k in events if k == kind and t >= after]
                if hit:
                    return hit[0]
                cv.wait(0.01)
        return None

    try:
        router = subprocess.Popen([sys.executable, "-m", "launcher.cli", "router", "--zenoh", str(router_cfg)],
                                  cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(router)
        assert router.stdout.readline().startswith("router ready"), "router did not start"
        vehicle = subprocess.Popen([sys.executable, "-c", VEHICLE, str(client_cfg), key], cwd=ROOT, env=env,
                                   stdout=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(vehicle)
        assert vehicle.stdout.readline().strip() == "up"
        with zenoh.open(zenoh.Config.from_file(str(client_cfg))) as s:
            sub = s.liveliness().declare_subscriber(key, on_alive, history=True)
            assert wait_kind("PUT", 0.0, 10.0) is not None, events
            t_freeze = time.monotonic()
            os.kill(vehicle.pid, signal.SIGSTOP)
            t_gone = wait_kind("DELETE", t_freeze, 10.0)
            os.kill(vehicle.pid, signal.SIGCONT)
            # ... and a vehicle back in range is seen again (its session was dropped: it reconnects)
            t_back = wait_kind("PUT", t_freeze if t_gone is None else t_gone, 15.0)
            sub.undeclare()
        assert t_gone is not None, f"no DELETE within 10 s of the freeze: {events}"
        detection = t_gone - t_freeze
        print(f"frozen vehicle detected after {1e3 * detection:.0f} ms (lease 600 ms); "
              f"back {'after %.2f s' % (t_back - t_gone) if t_back else 'never'} once resumed")
        assert detection < 1.0, detection
        assert t_back is not None, events
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
