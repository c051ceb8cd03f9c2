"""The simulator's inner loop compiled ahead of time (sim/kernel_aot.py): built as a user builds it
(`formation-sim --build-kernel`), it flies exactly as the plain-Python kernel does, in lockstep and in a real
`formation-sim` process, without numba loaded; a missing or stale module is a one-line error, exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim import kernel, kernel_aot
from sim.ports import free_udp_port

SCENARIO = """
name = "aot"
duration = 30.0
takeoff_altitude = 1.5
[[vehicles]]
id = 1
role = "leader"
"""

# A lockstep flight through every kernel path: take-off (the motors spinning up from rest), hover, then attitude
# setpoints with full thrust and a hard roll, which saturate the motors (the allocator's desaturation).
FLIGHT = """
import json, math, sys
from pymavlink.dialects.v20 import common as mavlink
from sim import kernel
if sys.argv[1] == "aot":
    from sim import kernel_aot
    kernel_aot.enable()
from sim.config import SimConfig
from sim.testing import Harness
h = Harness(SimConfig(vehicle_id=1, takeoff_altitude_m=1.5))
h.arm_and_takeoff(4.0)
q = [math.cos(0.3), math.sin(0.3), 0.0, 0.0]
sent = []
def each(h):
    h.client.attitude(q, 1.0)
    sent.append(h.t)
    if len(sent) == 10:  # Offboard once setpoints stream, as PX4 wants
        h.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
h.run(1.5, each=each)
x = h.ap.plant.snapshot()
print(json.dumps({"backend": kernel.BACKEND, "numba_loaded": "numba" in sys.modules, "x": [float(v) for v in x],
                  "saturated": float(h.ap.rate.x[kernel.R_SATURATED]), "mode": h.ap.mode_name}))
"""


def _env(directory: Path, **more) -> dict[str, str]:
    env = dict(os.environ, FORMATION_KERNEL_DIR=str(directory), FORMATION_SIM_NUMBA="0")
    env.pop("FORMATION_SIM_KERNEL", None)
    env.update(more)
    return env


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """The module, built by the user's command into a directory of this test module's own."""
    directory = tmp_path_factory.mktemp("kernel")
    r = subprocess.run([sys.executable, "-m", "sim.main", "--build-kernel"], env=_env(directory),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    path = Path(r.stdout.strip().splitlines()[-1])
    assert path.parent == directory and path.name.startswith(kernel_aot.module_name()) and path.exists()
    return directory


def _flight(backend: str, directory: Path) -> dict:
    r = subprocess.run([sys.executable, "-c", FLIGHT, backend], env=_env(directory), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_the_compiled_kernel_flies_exactly_as_the_python_one(built: Path):
    py, aot = _flight("python", built), _flight("aot", built)
    assert py["backend"] == "python" and aot["backend"] == "aot"
    assert not aot["numba_loaded"]  # the module needs numpy, not numba
    # The flight went where it should: airborne, rolled hard, motors saturated at the end.
    assert py["mode"] == aot["mode"] == "Offboard"
    assert py["saturated"] == aot["saturated"] == 1.0
    assert -py["x"][kernel.PD] > 1.0 and abs(py["x"][kernel.PE]) > 0.3
    # The same arithmetic in the same order (IEEE doubles, no fast-math): 5.5 s of closed-loop flight, 5500
    # physics steps, and the states are bit for bit the same (a build with fastmath=True is not).
    assert len(py["x"]) == len(aot["x"]) == kernel.NXP
    assert py["x"] == aot["x"]


def test_a_formation_sim_on_the_compiled_kernel_takes_off_without_numba_in_its_memory(built: Path, tmp_path: Path):
    from sim.testing import Client
    from sim.transport import UdpTransport

    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    client_port, sim_port = free_udp_port(), free_udp_port()
    link = UdpTransport(("127.0.0.1", client_port), ("127.0.0.1", sim_port))
    proc = subprocess.Popen([sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "1",
                             "--bind", f"127.0.0.1:{sim_port}", "--remote", f"127.0.0.1:{client_port}"],
                            env=_env(built), stderr=subprocess.PIPE, text=True)  # the default: "auto"
    c = Client(link, 1)
    try:
        deadline = time.monotonic() + 10.0
        while not c.of_type("HEARTBEAT") and time.monotonic() < deadline:
            c.poll()
            time.sleep(0.01)
        assert c.of_type("HEARTBEAT"), "no HEARTBEAT from the sim"
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 7))
        up_m = 0.0
        deadline = time.monotonic() + 15.0
        while up_m < 1.3 and time.monotonic() < deadline:
            for m in c.poll():
                if m.get_type() == "LOCAL_POSITION_NED":
                    up_m = -m.z
            time.sleep(0.02)
        assert up_m >= 1.3, f"the vehicle reached {up_m:.2f} m of the 1.5 m take-off in 15 s"
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
        assert kernel_aot.module_name() in maps and "llvmlite" not in maps and "numba" not in maps.replace(
            kernel_aot.module_name(), "")
        rss_mb = next(int(line.split()[1]) for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                      if line.startswith("VmRSS:")) / 1024.0
        assert rss_mb < 80.0, rss_mb  # numba's JIT: ~164 MB; the plain kernel: ~27 MB (and numpy here)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=5.0)
        link.close()
    assert proc.returncode == 0, err
    assert "kernel aot" in err, err


def _first_line(argv: list[str], env: dict[str, str]) -> tuple[str, bool]:
    """A sim's first stderr line (the kernel is chosen before it) and whether numpy is mapped into it then."""
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        return line.rstrip(), "numpy" in Path(f"/proc/{proc.pid}/maps").read_text()
    finally:
        proc.terminate()
        proc.communicate(timeout=5.0)


def test_by_default_a_sim_runs_the_compiled_kernel_when_it_is_built_and_python_otherwise(built: Path,
                                                                                        tmp_path: Path):
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    argv = [sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "1",
            "--bind", f"127.0.0.1:{free_udp_port()}", "--remote", f"127.0.0.1:{free_udp_port()}"]
    line, numpy_mapped = _first_line(argv, _env(built))
    assert line.endswith("kernel aot") and numpy_mapped
    # Nothing built there, or plain Python asked for: the plain kernel, and numpy is never loaded (~12 MB).
    for env in (_env(tmp_path), _env(built, FORMATION_SIM_KERNEL="python")):
        line, numpy_mapped = _first_line(argv, env)
        assert line.endswith("kernel python") and not numpy_mapped, line


def test_asked_for_and_missing_or_stale_the_compiled_kernel_is_one_line_and_exit_2(built: Path, tmp_path: Path):
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    argv = [sys.executable, "-m", "sim.main", "--scenario", str(scen), "--id", "1",
            "--bind", f"127.0.0.1:{free_udp_port()}", "--remote", f"127.0.0.1:{free_udp_port()}"]
    empty = tmp_path / "empty"
    empty.mkdir()
    # A module built from another version of sim/kernel.py is not this one's: its name differs.
    stale = tmp_path / "stale"
    stale.mkdir()
    for f in built.iterdir():
        (stale / f.name.replace(kernel_aot.module_name(), "_formation_kernel_0123456789abcdef")).write_bytes(
            f.read_bytes())
    # A file of this module's name that is not a module (a damaged copy): it does not load, whichever asks.
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / kernel_aot.module_path(built).name).write_bytes(b"not an ELF file")
    cases = [(empty, "aot", "--build-kernel"), (stale, "aot", "--build-kernel"),
             (damaged, "aot", "does not load"), (damaged, "auto", "does not load"),
             (built, "fortran", "FORMATION_SIM_KERNEL must be one of auto, python, numba, aot")]
    for directory, want, needle in cases:
        r = subprocess.run(argv, env=_env(directory, FORMATION_SIM_KERNEL=want), capture_output=True, text=True,
                           timeout=30)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], (want, r.stderr)
        assert "Traceback" not in r.stderr


def test_the_older_numba_switch_chooses_the_kernel_where_it_is_chosen_not_on_import(tmp_path: Path, monkeypatch):
    """FORMATION_SIM_NUMBA=1 means FORMATION_SIM_KERNEL=numba for the sims (check), and importing sim.kernel with
    it set compiles nothing: a launcher that checks the kernel does not load numba's JIT for its sims."""
    env = _env(tmp_path, FORMATION_SIM_NUMBA="1")
    assert kernel_aot.check(env) == "numba"
    assert kernel_aot.check({**env, "FORMATION_SIM_KERNEL": "numba"}) == "numba"
    with pytest.raises(kernel_aot.KernelBuildError, match="set one of them"):
        kernel_aot.check({**env, "FORMATION_SIM_KERNEL": "python"})
    assert kernel_aot.check({**env, "FORMATION_SIM_NUMBA": "0"}) == "python"  # nothing built in tmp_path
    with monkeypatch.context() as m:  # without numba, the error names the variable that asked for it
        m.setattr(kernel_aot.importlib.util, "find_spec", lambda name: None)
        with pytest.raises(kernel_aot.KernelBuildError, match=r"^FORMATION_SIM_NUMBA=1 needs numba"):
            kernel_aot.check(env)
        with pytest.raises(kernel_aot.KernelBuildError, match=r"^FORMATION_SIM_KERNEL=numba needs numba"):
            kernel_aot.check({**env, "FORMATION_SIM_NUMBA": "0", "FORMATION_SIM_KERNEL": "numba"})
    code = ("import sys; from sim import kernel, kernel_aot; print(kernel_aot.check(), kernel.BACKEND, "
            "'numba' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.split() == ["numba", "python", "False"], (r.stdout, r.stderr)


def test_the_module_name_follows_the_kernel_source(tmp_path: Path, monkeypatch):
    name = kernel_aot.module_name()
    copy = tmp_path / "kernel.py"
    copy.write_bytes(Path(kernel.__file__).read_bytes() + b"\n# changed\n")
    monkeypatch.setattr(kernel, "__file__", str(copy))
    assert kernel_aot.module_name() != name


def test_a_kernel_directory_that_cannot_be_made_is_one_line_and_exit_2(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    r = subprocess.run([sys.executable, "-m", "sim.main", "--build-kernel"], env=_env(blocker / "kernel"),
                       capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and f"cannot create {blocker / 'kernel'}" in lines[0], r.stderr


def test_without_a_c_compiler_the_build_is_one_line_and_exit_2(tmp_path: Path):
    r = subprocess.run([sys.executable, "-m", "sim.main", "--build-kernel"],
                       env=_env(tmp_path / "kernel", CC="/nonexistent/cc"), capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "compiling the kernel failed" in lines[0], r.stderr
    assert "without the compiler" in lines[0]
    assert not (tmp_path / "kernel").exists()  # the directory the build made is gone with its failure


def test_without_numba_the_build_is_one_line_and_exit_2(tmp_path: Path):
    """`--build-kernel` where numba cannot be imported (a None entry in sys.modules blocks the import)."""
    code = ("import sys; sys.modules['numba'] = None; from sim.main import main; "
            "sys.exit(main(['--build-kernel']))")
    r = subprocess.run([sys.executable, "-c", code], env=_env(tmp_path), capture_output=True, text=True, timeout=30)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "needs numba" in lines[0], r.stderr
    assert not list(tmp_path.iterdir())


def test_formation_launch_refuses_a_compiled_kernel_that_is_not_built(tmp_path: Path):
    """Before anything starts, in both modes: one line, exit 2, and no process or run directory left behind."""
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "exp1-static-square.toml"
    for mode in ([], ["--inproc"]):
        out = tmp_path / f"run{len(mode)}"
        r = subprocess.run([sys.executable, "-m", "launcher.cli", "launch", str(scen), "--out", str(out), *mode],
                           env=_env(tmp_path, FORMATION_SIM_KERNEL="aot"), capture_output=True, text=True,
                           timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "--build-kernel" in lines[0], (mode, r.stderr)
        assert not out.exists()
