"""Simulator benchmark: CPU of one real-time formation-sim, and free-running speed of one vehicle.

    python -m bench.sim [--json] [--seconds S] [--setpoint-hz HZ] [--setpoint position|attitude]

1. Free-running (no sockets, lockstep clock): one vehicle hovering in OFFBOARD on a 50 Hz attitude
   setpoint stream, physics 1 kHz; reports physics steps per second, us per step (controller included)
   and the realtime factor.
2. Real time: a `formation-sim` process at speed 1, 1 kHz physics, armed and hovering in OFFBOARD on a
   setpoint stream from this process (the agent's load on it; default 50 Hz SET_POSITION_TARGET_LOCAL_NED
   position setpoints, `--setpoint attitude` sends SET_ATTITUDE_TARGET as the agent does); CPU % of one
   core from /proc/<pid>/stat over the window, plus the same process idle on the ground.
   `--wrap "CMD ..."` prefixes the sim's command line (e.g. a py-spy record) to profile exactly this load;
   the CPU figures are then the wrapper's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from bench.host_steal import StealWindow
from bench.scale import cpu_s, thread_cpu_ns
from launcher.argtypes import positive
from launcher.supervise import dies_with_this_process
from sim.config import Model, SimConfig
from sim.ports import free_udp_port
from sim.testing import Client, Harness, level_q

HOVER = Model().hover_thrust
SCENARIO = """
name = "bench"
duration = 10.0
[[vehicles]]
id = 1
role = "leader"
"""


def free_running(seconds: float) -> dict:
    h = Harness(SimConfig(vehicle_id=1))
    h.arm_and_takeoff(3.0)
    h.client.attitude(level_q(), HOVER)
    h.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    h.run(0.1)
    steps0 = h.ap.step_index
    t0 = time.perf_counter()
    h.run(seconds, 0.02, lambda hh: hh.client.attitude(level_q(), HOVER))
    wall = time.perf_counter() - t0
    steps = h.ap.step_index - steps0
    assert h.ap.mode_name == "Offboard" and abs(h.ap.truth.velocity_m_s[2]) < 0.05
    return {"sim_s": seconds, "wall_s": round(wall, 3), "steps_per_s": round(steps / wall),
            "us_per_step": round(wall / steps * 1e6, 1), "realtime_factor": round(seconds / wall, 1)}


def _cpu_s(pid: int) -> float:
    """CPU seconds of the process: the scheduler's ns counters of all its threads (/proc/<pid>/stat's
    10 ms ticks alone are +-0.17 points over a 6 s window), falling back to utime + stime."""
    threads = thread_cpu_ns(pid)
    return sum(ns for _, ns in threads.values()) * 1e-9 if threads else cpu_s(pid)


class _UdpClient:
    def __init__(self, port: int, remote: tuple[str, int]):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.remote = remote

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.remote)

    def recv(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(65535))
            except BlockingIOError:
                return out


def real_time(seconds: float, setpoint_hz: float = 50.0, setpoint: str = "position", wrap: str = "") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "bench.toml"
        scen.write_text(SCENARIO)
        client_port, sim_port = free_udp_port(), free_udp_port()
        cmd = [sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "1",
               "--bind", f"127.0.0.1:{sim_port}", "--remote", f"127.0.0.1:{client_port}"]
        # A wrapper gets its own process group: SIGINT to the group stops the sim and lets a profiler write.
        proc = subprocess.Popen(shlex.split(wrap) + cmd, stderr=subprocess.DEVNULL, start_new_session=bool(wrap),
                                preexec_fn=dies_with_this_process())
        transport = _UdpClient(client_port, ("127.0.0.1", sim_port))
        client = Client(transport, 1)
        try:
            deadline = time.monotonic() + 10.0
            while not client.of_type("HEARTBEAT") and time.monotonic() < deadline:
                client.poll()
                time.sleep(0.01)
            time.sleep(1.0)
            c0, w0 = _cpu_s(proc.pid), time.monotonic()
            time.sleep(seconds / 2)
            idle = (_cpu_s(proc.pid) - c0) / (time.monotonic() - w0) * 100.0
            client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
            send = _sender(client, setpoint)
            _stream(client, 3.0, setpoint_hz, send)  # climb in AUTO.TAKEOFF; the stream is ignored until OFFBOARD
            client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            _stream(client, 1.0, setpoint_hz, send)
            c0, w0, n0 = _cpu_s(proc.pid), time.monotonic(), len(client.received)
            stolen = StealWindow()
            _stream(client, seconds, setpoint_hz, send)
            flying = (_cpu_s(proc.pid) - c0) / (time.monotonic() - w0) * 100.0
            steal_percent = stolen.percent()
            msgs_per_s = (len(client.received) - n0) / (time.monotonic() - w0)
            lp = client.of_type("LOCAL_POSITION_NED")[-1]
            hb = client.of_type("HEARTBEAT")[-1]
            assert hb.custom_mode == 0x00060000 and lp.z < -0.5, "vehicle is not hovering in offboard"
        finally:
            if wrap:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(timeout=60.0)  # a py-spy wrapper writes its profile first
            else:
                proc.terminate()
                proc.wait(timeout=5.0)
            transport.sock.close()
    return {"window_s": seconds, "cpu_percent_flying": round(flying, 2), "cpu_percent_idle": round(idle, 2),
            "physics_rate_hz": 1000, "setpoint_rate_hz": setpoint_hz, "setpoint": setpoint,
            "telemetry_msgs_per_s": round(msgs_per_s), "host_steal_percent_flying": steal_percent}


def _sender(client: Client, setpoint: str):
    if setpoint == "position":
        return lambda: client.position(0.0, 0.0, -1.0)  # hold 1 m up

    def attitude():
        # The agent's SET_ATTITUDE_TARGET (level, rates ignored), with a PD on the last LOCAL_POSITION_NED
        # about 1.5 m up: open-loop hover thrust drifts off over a long window.
        lp = next((m for m in reversed(client.received[-20:]) if m.get_type() == "LOCAL_POSITION_NED"), None)
        dz, vz = (0.0, 0.0) if lp is None else (lp.z + 1.5, lp.vz)
        client.attitude(level_q(), min(1.0, max(0.0, HOVER * (1.0 + 0.15 * dz + 0.3 * vz))))

    return attitude


def _stream(client: Client, seconds: float, hz: float, send) -> None:
    """Send setpoints at `hz` on absolute deadlines, draining telemetry as it comes."""
    t = time.monotonic()
    end = t + seconds
    while t < end:
        send()
        client.poll()
        t += 1.0 / hz
        time.sleep(max(0.0, t - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sim", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seconds", type=positive(), default=10.0, help="measurement window, s")
    ap.add_argument("--setpoint-hz", type=positive(1000.0), default=50.0, help="real-time setpoint stream rate, Hz")
    ap.add_argument("--setpoint", choices=("position", "attitude"), default="position",
                    help="SET_POSITION_TARGET_LOCAL_NED position hold (default) or SET_ATTITUDE_TARGET")
    ap.add_argument("--wrap", default="", help="command prefix for the sim process (profiling)")
    args = ap.parse_args(argv)
    result = {"free_running": free_running(args.seconds * 3),
              "real_time": real_time(args.seconds, args.setpoint_hz, args.setpoint, args.wrap),
              "cpus": os.cpu_count()}
    if args.json:
        print(json.dumps(result))
    else:
        fr, rt = result["free_running"], result["real_time"]
        print(f"free-running: {fr['steps_per_s']} steps/s, {fr['us_per_step']} us/step, "
              f"{fr['realtime_factor']}x real time (1 kHz physics, hovering in offboard)")
        print(f"real time:    {rt['cpu_percent_flying']} % of a core flying, {rt['cpu_percent_idle']} % idle "
              f"on the ground (1 kHz physics, {rt['setpoint_rate_hz']:g} Hz {rt['setpoint']} setpoints)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
