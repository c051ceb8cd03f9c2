"""formation-sim as the user sees it: config errors are one line + exit 2; signals exit 0 promptly."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.config import SimConfigError, parse_sim_config
from sim.ports import free_udp_port

GOOD = """
name = "t"
duration = 10.0
takeoff_altitude = 1.5
[sim]
physics_rate_hz = 500
offboard_loss_action = "land"
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
role = "follower"
start = [1.0, 2.0, 0.0]
start_yaw_deg = 45.0
origin = [0.5, 0.5, 0.0]
disturbance = { thrust_scale = 1.03, wind = [1, 0, 0], ground_effect = true }
model = { mass_kg = 1.5, inertia_kg_m2 = [0.02, 0.02, 0.03] }
"""


def test_parse_reads_what_the_sim_needs():
    cfg = parse_sim_config(GOOD, 2, "s.toml")
    assert cfg.takeoff_altitude_m == 1.5
    assert cfg.start_enu_m == (1.0, 2.0, 0.0) and cfg.origin_enu_m == (0.5, 0.5, 0.0)
    assert cfg.settings.physics_rate_hz == 500 and cfg.settings.offboard_loss_action == "land"
    assert cfg.disturbance.thrust_scale == 1.03 and cfg.disturbance.wind_enu_m_s == (1.0, 0.0, 0.0)
    assert cfg.model.mass_kg == 1.5 and cfg.model.inertia_kg_m2 == (0.02, 0.02, 0.03)
    assert cfg.model.k_thrust == 5.84e-6  # untouched defaults


@pytest.mark.parametrize(("edit", "vid", "message"), [
    (("physics_rate_hz = 500", "physics_rate = 500"), 2, "s.toml: sim.physics_rate: unknown key"),
    (("physics_rate_hz = 500", 'physics_rate_hz = "fast"'), 2, "s.toml: sim.physics_rate_hz: expected a finite"),
    (('offboard_loss_action = "land"', 'offboard_loss_action = "rtl"'), 2, "sim.offboard_loss_action: must be"),
    (("mass_kg = 1.5", "mass_kg = -1"), 2, "s.toml: vehicles[1].model.mass_kg: must be > 0"),
    (("mass_kg = 1.5", "masskg = 1.5"), 2, "vehicles[1].model.masskg: unknown key"),
    (("thrust_scale = 1.03", "thrust_scale = true"), 2, "vehicles[1].disturbance.thrust_scale: expected"),
    (("", ""), 1, "s.toml: vehicles[0].role: vehicle 1 is a virtual leader"),
    (("", ""), 7, "s.toml: vehicles: no vehicle with id 7"),
])
def test_config_errors_name_file_and_key(edit, vid, message):
    text = GOOD.replace(*edit) if edit[0] else GOOD
    with pytest.raises(SimConfigError) as exc:
        parse_sim_config(text, vid, "s.toml")
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def _run_sim(*args, timeout=10.0):
    return subprocess.run([sys.executable, "-m", "sim.main", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("physics_rate_hz = 500", "physics_rate = 500"))
    cases = [
        (["--scenario", str(bad), "--id", "2"], f"{bad}: sim.physics_rate: unknown key"),
        (["--scenario", str(tmp_path / "missing.toml"), "--id", "2"], "no such file"),
        (["--scenario", str(bad), "--id", "x"], "--id"),
        (["--scenario", str(bad)], "--id"),
        (["--scenario", str(bad), "--id", "2", "--speed", "0"], "speed"),
        (["--scenario", str(bad), "--id", "2", "--id", "2"], "--id 2 given twice"),
        (["--scenario", str(bad), "--id", "2", "--id", "3", "--bind", "127.0.0.1:9"],
         "--bind given 1 time(s) for 2 --id(s)"),
    ]
    for args, needle in cases:
        r = _run_sim(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, (args, r.stderr)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_exits_0_within_1_s(tmp_path: Path, sig):
    _signal_exits_0_within_1_s(tmp_path, sig, copies=1)


def test_a_burst_of_signals_exits_0_without_a_traceback(tmp_path: Path):
    """One kill of the launcher sends a child several SIGTERMs (PR_SET_PDEATHSIG, once per thread of the dying
    parent the child is passed on to). Before, a copy landing in the clean-up ended the sim with a `_Stop`
    traceback (exit 1), or after Python restored the default handler with -15: 11 times in 15 bursts."""
    for _ in range(3):
        _signal_exits_0_within_1_s(tmp_path, signal.SIGTERM, copies=2000)


def _signal_exits_0_within_1_s(tmp_path: Path, sig, copies: int):
    scen = tmp_path / "s.toml"
    scen.write_text(GOOD)
    client_port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", client_port))
    sock.settimeout(5.0)
    proc = subprocess.Popen([sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "2",
                             "--bind", f"127.0.0.1:{free_udp_port()}", "--remote", f"127.0.0.1:{client_port}"],
                            stderr=subprocess.PIPE, text=True)
    try:
        data, _ = sock.recvfrom(2048)  # it is up and talking: the first HEARTBEAT
        mav = mavlink.MAVLink(None)
        first = mav.parse_buffer(data)[0]
        assert first.get_type() == "HEARTBEAT" and first.get_srcSystem() == 2
        t0 = time.monotonic()
        for _ in range(copies):
            try:
                os.kill(proc.pid, sig)
            except ProcessLookupError:  # gone already: the burst outlived it
                break
        rc = proc.wait(timeout=5.0)
        assert rc == 0
        assert time.monotonic() - t0 < 1.0
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
        sock.close()


def test_mpc_thr_hover_follows_the_scenario_hover_thrust():
    assert parse_sim_config(GOOD, 2).settings.mpc_thr_hover == 0.5  # PX4 default
    with_control = GOOD.replace("[sim]", "[control]\nhover_thrust = 0.47\n[sim]")
    assert parse_sim_config(with_control, 2).settings.mpc_thr_hover == 0.47
    per_vehicle = with_control.replace("start_yaw_deg = 45.0", "start_yaw_deg = 45.0\nhover_thrust = 0.45")
    assert parse_sim_config(per_vehicle, 2).settings.mpc_thr_hover == 0.45
    explicit = per_vehicle.replace("physics_rate_hz = 500", "physics_rate_hz = 500\nmpc_thr_hover = 0.4")
    assert parse_sim_config(explicit, 2).settings.mpc_thr_hover == 0.4


def test_process_failsafe_fires_1_0_to_1_5_s_after_the_last_setpoint(tmp_path: Path):
    """The same rule as the lockstep test, through UDP on the wall clock."""
    from sim.testing import Client, level_q
    from sim.transport import UdpTransport

    scen = tmp_path / "s.toml"
    scen.write_text(GOOD)
    client_port, sim_port = free_udp_port(), free_udp_port()
    link = UdpTransport(("127.0.0.1", client_port), ("127.0.0.1", sim_port))  # the sim's own UDP transport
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
        for i in range(30):  # 1.5 s of a 20 Hz stream (zero thrust: it stays on the ground, armed)
            c.attitude(level_q(), 0.0)
            if i == 5:
                c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            c.poll()
            time.sleep(0.05)
        t_last = time.monotonic()
        c.attitude(level_q(), 0.0)
        fired = None
        while fired is None and time.monotonic() < t_last + 3.0:
            if any("Failsafe" in m.text for m in c.poll() if m.get_type() == "STATUSTEXT"):
                fired = time.monotonic()
            time.sleep(0.005)
        acks = [(m.command, m.result) for m in c.of_type("COMMAND_ACK")]
        assert acks == [(400, 0), (176, 0)]
        assert fired is not None and 1.0 <= fired - t_last <= 1.5
    finally:
        proc.terminate()
        proc.wait(timeout=5.0)
        link.close()


TWO = GOOD + """
[[vehicles]]
id = 3
role = "follower"
start = [-1.0, 0.0, 0.0]
"""


def _voluntary_switches(pid: int) -> int:
    """Voluntary context switches of the main thread: one per wake-up from a sleep."""
    for line in Path(f"/proc/{pid}/task/{pid}/status").read_text().splitlines():
        if line.startswith("voluntary_ctxt_switches:"):
            return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches")


def test_one_process_simulates_two_vehicles_on_their_own_ports_with_one_wake_up_per_telemetry_tick(tmp_path: Path):
    """`--id 2 --id 3`: each vehicle talks on its own port pair with its own system id, is armed alone, and the
    process wakes once for both whenever their telemetry is due (50 Hz here, the outer loop at 100 Hz: ~50
    wake-ups a second, not ~100 for every outer tick nor ~200 for every tick of each vehicle)."""
    from sim.testing import Client
    from sim.transport import UdpTransport

    scen = tmp_path / "s.toml"
    scen.write_text(TWO)
    ports = {vid: (free_udp_port(), free_udp_port()) for vid in (2, 3)}  # (client, sim)
    links = {vid: UdpTransport(("127.0.0.1", c), ("127.0.0.1", s)) for vid, (c, s) in ports.items()}
    proc = subprocess.Popen([sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "2", "--id", "3",
                             "--bind", f"127.0.0.1:{ports[2][1]}", "--bind", f"127.0.0.1:{ports[3][1]}",
                             "--remote", f"127.0.0.1:{ports[2][0]}", "--remote", f"127.0.0.1:{ports[3][0]}"],
                            stderr=subprocess.PIPE, text=True)
    clients = {vid: Client(links[vid], vid) for vid in (2, 3)}
    try:
        deadline = time.monotonic() + 10.0
        while not all(c.of_type("HEARTBEAT") for c in clients.values()) and time.monotonic() < deadline:
            for c in clients.values():
                c.poll()
            time.sleep(0.01)
        for vid, c in clients.items():
            assert {m.get_srcSystem() for m in c.received} == {vid}  # nothing of the other vehicle's
        clients[3].command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        armed = None
        while armed is None and time.monotonic() < deadline:
            for c in clients.values():
                c.poll()
            beats = [m for m in clients[3].of_type("HEARTBEAT")
                     if m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED]
            armed = beats[-1] if beats else None
            time.sleep(0.01)
        assert armed is not None
        clients[2].received.clear()
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            clients[2].poll()
            time.sleep(0.02)
        assert clients[2].of_type("HEARTBEAT")
        assert not any(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in clients[2].of_type("HEARTBEAT"))
        w0, t0 = _voluntary_switches(proc.pid), time.monotonic()
        time.sleep(2.0)
        rate = (_voluntary_switches(proc.pid) - w0) / (time.monotonic() - t0)
        assert 35.0 < rate < 70.0, rate  # one sleep per 20 ms telemetry tick for both vehicles
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5.0) == 0
        err = proc.stderr.read()
        assert "vehicle 2 udp" in err and "vehicle 3 udp" in err and "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
        for link in links.values():
            link.close()
