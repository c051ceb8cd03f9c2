"""The lockstep fleet over K worker processes (launcher/inproc_workers.py): deterministic, the same flight as
one process within centimetres, a dead worker is a one-line RunAborted, and no process is ever left behind."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from agent.formation import FormationPlan
from agent.scenario import load_scenario
from bench.scenario_gen import write
from launcher import cli
from launcher.inproc import InProcFleet, make_fleet
from launcher.inproc_workers import WorkerFleet, partition
from launcher.liveview import formation_error
from launcher.sequence import RunAborted, Sequencer
from sim.transport import MemoryTransport

ROOT = Path(__file__).resolve().parents[1]
TRIANGLE = ROOT / "tests" / "scenarios" / "short-triangle.toml"


def child_pids(pid: int | None = None) -> list[int]:
    """Live (not zombie) processes whose parent is `pid` (default: this one), from /proc."""
    pid = os.getpid() if pid is None else pid
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture(autouse=True)
def no_leftovers():
    before = set(child_pids())
    yield
    assert multiprocessing.active_children() == []
    assert set(child_pids()) - before == set()


class Rec:
    """The recorder's interface, keeping every row (the random per-sender `run` nonce left out)."""

    def __init__(self):
        self.rows = []

    def write(self, key, data, t):
        m = msgpack.unpackb(data)
        if isinstance(m, dict):
            m.pop("run", None)
        self.rows.append((key, m, t))


def fly(path: Path, workers: int, local: bool = True, frameless: bool = True):
    """Fly the scenario; return (recorder rows, positions at the end of the formation phase, formation error)."""
    sc = load_scenario(path)
    rec = Rec()
    fleet = (make_fleet(sc, path, rec, workers, frameless) if local
             else WorkerFleet(sc, path, rec, workers, local=False, frameless=frameless))
    assert isinstance(fleet, InProcFleet if workers == 1 else WorkerFleet)
    end = {}

    def on_tick(what, tl):
        if what == "the end of the formation phase":
            end["t_form"] = fleet.now() - tl.start_t
            end["p"] = {i: tuple(s["p"]) for i, s in fleet.snapshot()[1].items()}

    try:
        Sequencer(sc, fleet, on_tick=on_tick, poll_s=0.1).run()
    finally:
        fleet.close()
    fe = formation_error(sc, FormationPlan(sc), end["p"], end["t_form"])
    return rec.rows, end["p"], fe


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    path = tmp_path_factory.mktemp("six") / "scenario.toml"
    write(path, 6, duration_s=6.0)
    return path


def test_partition_is_contiguous_and_balanced(six):
    sc = load_scenario(six)
    assert partition(sc, 1) == [[1, 2, 3, 4, 5, 6]]
    assert partition(sc, 2) == [[1, 2, 3], [4, 5, 6]]
    assert partition(sc, 4) == [[1, 2], [3], [4, 5], [6]]
    assert partition(sc, 99) == [[i] for i in range(1, 7)]  # at most one worker per vehicle
    tri = load_scenario(TRIANGLE)  # a virtual leader is cheap: it goes with a simulated vehicle
    assert partition(tri, 2) == [[1, 2], [3]]


def test_two_workers_are_deterministic_and_agree_with_one_process(six):
    rows1, p1, fe1 = fly(six, 1)
    rows2, p2, fe2 = fly(six, 2)
    rows2b, p2b, _ = fly(six, 2, local=False)
    assert rows2 == rows2b and p2 == p2b  # run to run, worker 0 here or in a child: identical, every sample
    assert fe1 < 0.1 and fe2 < 0.1, (fe1, fe2)
    assert [r[0] for r in rows1] == [r[0] for r in rows2]  # the same samples in the same order
    for vid in p1:
        assert math.dist(p1[vid], p2[vid]) < 0.03, (vid, p1[vid], p2[vid])


def test_frameless_pipes_fly_the_framed_flight_to_the_bit(six, monkeypatch):
    """The lockstep's MAVLink pipes hand the control-rate messages across unframed (launcher/inproc.py): every
    recorded sample (each vehicle's states and statuses, every command) and every end position equal those of
    pipes that frame everything, as UDP does, in one process and over two workers."""
    carried = {"unframed": 0, "datagrams": 0}
    send, send_message = MemoryTransport.send, MemoryTransport.send_message

    def count_send(self, data):
        carried["datagrams"] += 1
        send(self, data)

    def count_message(self, *message):
        carried["unframed"] += 1
        send_message(self, *message)

    monkeypatch.setattr(MemoryTransport, "send", count_send)
    monkeypatch.setattr(MemoryTransport, "send_message", count_message)
    rows, p, fe = fly(six, 1)
    unframed, datagrams = carried["unframed"], carried["datagrams"]
    rows_framed, p_framed, _ = fly(six, 1, frameless=False)
    assert fe < 0.1, fe
    assert len(rows) > 1000 and rows == rows_framed and p == p_framed
    # 6 vehicles x ~15 s: every telemetry stream (~128 messages a second) and the setpoints (50) went unframed
    # (11748 here); the rest framed: the agents' heartbeats, commands and their acks (168). Framed, the same
    # traffic took ~6000 datagrams (a sim batches its frames per advance) and nothing went unframed.
    assert unframed > 6 * 12 * 140 and datagrams < unframed / 20, carried
    assert carried["unframed"] == unframed and carried["datagrams"] > 10 * datagrams, carried
    rows2, p2, _ = fly(six, 2)
    rows2_framed, p2_framed, _ = fly(six, 2, frameless=False)
    assert rows2 == rows2_framed and p2 == p2_framed


def test_three_workers_route_a_state_to_two_others(six):
    sc = load_scenario(six)
    fleet = WorkerFleet(sc, six, None, 3)
    try:
        assert fleet.blocks == [[1, 2], [3, 4], [5, 6]] and fleet._dest[2] == [1, 2]  # 2 is a parent of 3, 4, 5
    finally:
        fleet.close()
    _, p1, fe1 = fly(six, 1)
    _, p3, fe3 = fly(six, 3)
    assert fe3 < 0.1, fe3
    assert all(math.dist(p1[v], p3[v]) < 0.03 for v in p1), (p1, p3)


def test_a_killed_worker_is_a_one_line_run_aborted(six):
    sc = load_scenario(six)
    fleet = make_fleet(sc, six, None, 2)
    victim = fleet.procs[1].pid

    def on_tick(what, tl):
        if fleet.now() > fleet.epoch + 1.0 and alive(victim):
            os.kill(victim, signal.SIGKILL)

    try:
        with pytest.raises(RunAborted) as exc:
            Sequencer(sc, fleet, on_tick=on_tick, poll_s=0.1).run()
        assert fleet.problems() == [str(exc.value)]
    finally:
        fleet.close()
    msg = str(exc.value)
    assert "\n" not in msg and msg == "lockstep worker 1 (vehicles 4-6) killed by signal 9", msg


def test_workers_exit_when_the_coordinator_is_killed(six):
    code = ("import sys, os, time; from pathlib import Path; from agent.scenario import load_scenario; "
            "from launcher.inproc import make_fleet; p = Path(sys.argv[1]); "
            "f = make_fleet(load_scenario(p), p, None, 3); "
            "print(' '.join(str(x.pid) for x in f.procs.values()), flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(six)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(x) for x in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(alive(p) for p in pids)  # workers 1 and 2 (0 runs in the coordinator)
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(p) for p in pids)
    finally:
        proc.kill()
        proc.wait(10)
        proc.stdout.close()


def test_launch_with_two_workers_flies_and_reports(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "launch", str(TRIANGLE), "--inproc", "--workers", "2",
                        "--quiet", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["formation_error_m"]["final"] < 0.10
    assert [p for p in Path("/proc").iterdir() if p.name.isdigit() and alive(int(p.name))
            and str(out).encode() in _cmdline(p)] == []  # forked workers carry the launcher's command line


def _cmdline(p: Path) -> bytes:
    try:
        return (p / "cmdline").read_bytes()
    except OSError:
        return b""


@pytest.mark.parametrize("argv,msg", [
    (["--inproc", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["--workers", "2"], "--workers splits the lockstep run (--inproc) over processes; add --inproc"),
])
def test_bad_workers_is_a_one_line_error(argv, msg, capsys):
    assert cli.main(["launch", str(TRIANGLE), *argv]) == 2
    assert capsys.readouterr().err == f"formation: error: {msg}\n"
