"""Bad input that is not on Zenoh: a garbage UDP flood at a hovering sim's MAVLink port (it keeps flying, as PX4
would, and still answers), and bad scenario files given to `formation launch` (one line, exit 2, nothing
started, nothing in an existing output folder overwritten)."""

from __future__ import annotations

import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.ports import free_udp_port
from tests.procutil import pids_with

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "tests" / "scenarios" / "short-triangle.toml"


def test_garbage_udp_flood_at_a_hovering_sim(tmp_path):
    from sim.testing import Client
    from sim.transport import UdpTransport

    scen = tmp_path / "s.toml"
    scen.write_text(SHORT.read_text())
    client_port, sim_port = free_udp_port(), free_udp_port()
    link = UdpTransport(("127.0.0.1", client_port), ("127.0.0.1", sim_port))  # the sim's own UDP transport
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    proc = subprocess.Popen([sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "2",
                             "--bind", f"127.0.0.1:{sim_port}", "--remote", f"127.0.0.1:{client_port}"],
                            stderr=subprocess.DEVNULL)

    c = Client(link, 2)
    try:
        deadline = time.monotonic() + 10.0
        while not c.of_type("HEARTBEAT") and time.monotonic() < deadline:
            c.poll()
            time.sleep(0.01)
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 7))
        deadline = time.monotonic() + 15.0
        alt = 0.0
        while time.monotonic() < deadline and alt < 0.9:
            for m in c.poll():
                if m.get_type() == "LOCAL_POSITION_NED":
                    alt = -m.z
            time.sleep(0.02)
        assert alt >= 0.9, alt
        rng = random.Random(3)
        sent = 0
        t_end = time.monotonic() + 2.0
        zs = []
        while time.monotonic() < t_end:  # ~5k datagrams/s: random bytes, truncated and bit-flipped MAVLink frames
            for _ in range(50):
                kind = sent % 3
                if kind == 0:
                    data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))
                else:
                    frame = bytearray(c.mav.set_attitude_target_encode(0, 2, 1, 0, [1, 0, 0, 0], 0, 0, 0, 1.0)
                                      .pack(c.mav))
                    if kind == 1:
                        frame = frame[: rng.randrange(1, len(frame))]
                    else:
                        frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
                    data = bytes(frame)
                flood.sendto(data, ("127.0.0.1", sim_port))
                sent += 1
            for m in c.poll():
                if m.get_type() == "LOCAL_POSITION_NED":
                    zs.append(-m.z)
            time.sleep(0.01)
        for _ in range(20):
            for m in c.poll():
                if m.get_type() == "LOCAL_POSITION_NED":
                    zs.append(-m.z)
            time.sleep(0.05)
        # Still answers. The socket still holds a backlog of garbage, and like PX4 the sim parses each link as one
        # byte stream (a truncated frame's tail can swallow the next datagram's start): a client retries an
        # unanswered command, MAVSDK every 0.5 s.
        n_acks = len(c.of_type("COMMAND_ACK"))
        tries = 0
        while len(c.of_type("COMMAND_ACK")) <= n_acks and tries < 10:
            tries += 1
            c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            deadline = time.monotonic() + 0.5
            while len(c.of_type("COMMAND_ACK")) <= n_acks and time.monotonic() < deadline:
                c.poll()
                time.sleep(0.02)
        hb = c.of_type("HEARTBEAT")[-1]
        print(f"\n{sent} garbage datagrams in 2 s; altitude during/after {min(zs):.3f}..{max(zs):.3f} m; "
              f"mode 0x{hb.custom_mode:08x}; command after the flood acked at try {tries}")
        assert sent > 5000 and proc.poll() is None
        assert len(c.of_type("COMMAND_ACK")) > n_acks
        assert hb.custom_mode == 0x03040000 and hb.base_mode & 128  # still armed in Hold
        assert min(zs) > 0.85 and max(zs) < 1.15  # the hover never moved
    finally:
        proc.terminate()
        proc.wait(timeout=5.0)
        link.close()
        flood.close()


BAD = {
    "malformed": ('name = "x"\nduration = [unclosed', "x.toml"),
    "unknown_key": (SHORT.read_text().replace("[control]", "[control]\nkp_typo = 1.0"), "kp_typo"),
    "no_parent": (SHORT.read_text().replace("[[edges]]\nfrom = 1\nto = 2\n", "", 1)
                  .replace("[[edges]]\nfrom = 1\nto = 3\n", ""), "parent"),
    "unknown_vehicle": (SHORT.read_text() + "[[edges]]\nfrom = 9\nto = 2\n", "9"),
    "self_loop": (SHORT.read_text() + "[[edges]]\nfrom = 2\nto = 2\n", "self"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_one_line_exit_2_nothing_started_nothing_overwritten(tmp_path, case):
    text, needle = BAD[case]
    scen = tmp_path / "x.toml"
    scen.write_text(text)
    out = tmp_path / "existing"
    out.mkdir()
    (out / "log.mcap").write_bytes(b"precious")
    (out / "report.json").write_text('{"keep": true}')
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "launch", str(scen), "--out", str(out), "--overwrite",
                        "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "Traceback" not in r.stderr and needle in lines[0], lines
    assert str(scen) in lines[0] or "x.toml" in lines[0]
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # nothing written, nothing replaced
    assert (out / "log.mcap").read_bytes() == b"precious"
    assert pids_with(str(out)) == []  # nothing was started
