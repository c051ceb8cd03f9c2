"""The launcher as a user runs it: refusals before anything starts, and no orphans when it is killed."""

import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests.procutil import kill_all, pids_with, wait_for

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "tests" / "scenarios" / "short-triangle.toml"


def launch(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "launcher.cli", "launch", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_refuses_gains_that_cannot_converge_and_starts_nothing(tmp_path):
    out = tmp_path / "run"
    p = launch(SHORT, "--out", out, "--set", "control.gamma=0.01", "--set", "control.zeta=0.5")
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 2 and stderr.count("\n") == 1 and "refusing to fly" in stderr and "Theorem 1" in stderr
    assert not out.exists()


def test_refuses_a_non_empty_output_folder(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "log.mcap").write_bytes(b"precious")
    p = launch(SHORT, "--out", out)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 2 and "not empty" in stderr and (out / "log.mcap").read_bytes() == b"precious"


def test_killing_the_launcher_leaves_no_child(tmp_path):
    out = tmp_path / "killed"
    marker = str(out / "scenario.toml")
    p = launch(SHORT, "--out", out, "--speed", "2", "--quiet", "--port-offset", "300")
    try:
        # agents x3, sims x2 and the recorder all run with the run's scenario file on their command line
        assert wait_for(lambda: len(pids_with(marker)) >= 6, 30.0), pids_with(marker)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        assert wait_for(lambda: not pids_with(marker), 10.0), f"orphans left: {pids_with(marker)}"
    finally:
        p.kill()
        kill_all(marker)


def test_a_line_said_from_a_signal_handler_waits_for_the_next_update_or_the_close():
    """The Ctrl-C handler must not write to stdout itself (it may interrupt the main thread's own write there,
    where a second write raises): LiveView.line_later holds the line for the next update, or for close()."""
    import io

    from agent.scenario import load_scenario
    from launcher.liveview import LiveView

    sc = load_scenario(SHORT)
    fleet = SimpleNamespace(now=lambda: 1.0, snapshot=lambda: ({}, {}), epoch=0.0)
    out = io.StringIO()
    view = LiveView(sc, stream=out)
    update = view.update_fn(fleet)
    view.line_later("interrupted: landing")
    assert out.getvalue() == ""
    update("landing", SimpleNamespace(start_t=None))
    lines = out.getvalue().splitlines()
    assert lines[0] == "interrupted: landing" and "landing" in lines[1]
    view.line_later("said last")
    view.close()
    assert out.getvalue().splitlines()[-1] == "said last"


@pytest.mark.parametrize(("signum", "expected"), [(signal.SIGINT, "interrupted: landing the fleet"),
                                              (signal.SIGTERM, "SIGTERM received: landing the fleet")],
                         ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_lands_the_fleet_first_then_stops(tmp_path, signum, expected):
    """`systemctl stop` sends SIGTERM: the fleet lands as on Ctrl-C."""
    out = tmp_path / "interrupted"
    marker = str(out / "scenario.toml")
    p = launch(SHORT, "--out", out, "--speed", "2", "--port-offset", "320")
    seen = []
    try:
        for line in p.stdout:  # plain progress lines (stdout is not a terminal)
            seen.append(line)
            if "2:FORMATION 3:FORMATION" in line:
                break
        assert any("FORMATION" in s for s in seen), "".join(seen)
        p.send_signal(signum)
        rest, stderr = p.communicate(timeout=60)
        assert p.returncode == 0, stderr
        assert expected in rest and "every vehicle LANDED" in rest
        from launcher.rundata import load_run

        run = load_run(out)
        assert [c.cmd for c in run.commands if c.cmd in ("start", "land")][-2:] == ["start", "land"]
        for vid in (2, 3):  # the vehicles are on the ground when the processes stop
            assert run.statuses[vid][-1][1]["phase"] == "LANDED"
            assert run.tracks[vid].p_m[-1][2] < 0.05
        assert (out / "report.json").exists()
        assert wait_for(lambda: not pids_with(marker), 10.0)
    finally:
        p.kill()
        kill_all(marker)


def test_mavlink_ports_follow_px4_and_never_collide():
    from launcher.launch import mavlink_ports

    assert mavlink_ports(1, 5) == (14540, 14580) and mavlink_ports(5, 5) == (14544, 14584)  # PX4 SITL
    for max_vid in (5, 40, 41, 64, 250):
        agents = {mavlink_ports(v, max_vid)[0] for v in range(1, max_vid + 1)}
        sims = {mavlink_ports(v, max_vid)[1] for v in range(1, max_vid + 1)}
        assert len(agents) == len(sims) == max_vid and not agents & sims


def test_pinned_vehicles_share_a_cpu_with_their_sim_and_spread_over_the_cpus():
    from launcher.launch import agent_groups, process_name, sim_groups, sim_process_name, vehicle_cpus

    cpus = [0, 1, 2, 3]
    assert [vehicle_cpus([v], cpus) for v in (1, 2, 4, 5)] == [{0}, {1}, {3}, {0}]
    assert vehicle_cpus([1, 2], cpus) == {0, 1}  # a sim of vehicles 1 and 2 runs where their agents do
    assert vehicle_cpus([1, 2, 3, 4], cpus) is None  # all of them: nothing to confine
    assert vehicle_cpus([3], [5]) is None  # one CPU
    vehicles = [SimpleNamespace(id=1, role="virtual")] + [SimpleNamespace(id=i, role="follower") for i in (2, 3, 4)]
    assert sim_groups(vehicles, 2) == [[2, 3], [4]]  # a virtual leader has no simulator
    assert sim_groups(vehicles, 2, n_cpus=2) == [[2, 4], [3]]  # pinned: a process's vehicles share their CPU
    assert sim_process_name([2, 3]) == "sims-2-3" and sim_process_name([2, 4]) == "sims-2+4"
    assert sim_process_name([1, 3, 5]) == "sims-1+3+5" and sim_process_name([7]) == "sim-7"
    assert agent_groups(vehicles, 3) == [[1, 2, 3], [4]]  # a virtual leader has an agent
    assert agent_groups(vehicles, 2, n_cpus=2) == [[1, 3], [2, 4]]
    assert process_name("agent", [1, 2, 3]) == "agents-1-3" and process_name("agent", [4]) == "agent-4"


def test_an_agent_process_of_one_vehicle_runs_zenoh_on_one_thread_unless_told_otherwise():
    """`formation launch` gives an agent process of one vehicle the onboard unit's ZENOH_RUNTIME; a process of
    several agents keeps Zenoh's defaults, and a ZENOH_RUNTIME of the user's (in the launcher's environment or in
    the variables handed down) is left as it is."""
    from agent.bus import ONE_AGENT_ZENOH_RUNTIME
    from launcher.launch import agent_environment

    env = {"FORMATION_EPOCH": "1.0"}
    assert agent_environment(env, [3], inherited={}) == {**env, "ZENOH_RUNTIME": ONE_AGENT_ZENOH_RUNTIME}
    assert agent_environment(env, [3, 4], inherited={}) == env
    assert agent_environment(env, [3], inherited={"ZENOH_RUNTIME": "()"}) == env  # the child inherits "()"
    mine = {**env, "ZENOH_RUNTIME": "(rx: (worker_threads: 3))"}
    assert agent_environment(mine, [3], inherited={}) == mine
    assert env == {"FORMATION_EPOCH": "1.0"}  # the caller's dict is not changed


def test_the_launchers_router_runs_zenoh_on_one_runtime_unless_told_otherwise():
    """The router `formation launch --router` starts on this machine gets Zenoh's runtimes handed over to one, of one
    worker for up to ROUTER_ONE_WORKER_SESSIONS agent processes and of two beyond (one worker stalled at 64); a
    ZENOH_RUNTIME of the user's (inherited or handed down) is left as it is. bench.scale's shape test checks the
    router process's threads, and the test below a router of two workers."""
    from agent.bus import ONE_AGENT_ZENOH_RUNTIME
    from launcher.launch import ROUTER_ONE_WORKER_SESSIONS, router_environment

    env = {"FORMATION_EPOCH": "1.0"}
    assert ROUTER_ONE_WORKER_SESSIONS == 32
    for sessions in (1, 16, 32):
        assert router_environment(env, sessions, inherited={}) == {**env, "ZENOH_RUNTIME": ONE_AGENT_ZENOH_RUNTIME}
    for sessions in (33, 64):
        two = router_environment(env, sessions, inherited={})["ZENOH_RUNTIME"]
        assert two == ONE_AGENT_ZENOH_RUNTIME[:-1] + ", net: (worker_threads: 2))"
    for sessions in (16, 64):
        assert router_environment(env, sessions, inherited={"ZENOH_RUNTIME": "()"}) == env
        mine = {**env, "ZENOH_RUNTIME": "(rx: (worker_threads: 3))"}
        assert router_environment(mine, sessions, inherited={}) == mine
    assert env == {"FORMATION_EPOCH": "1.0"}


@pytest.mark.parametrize(("sessions", "workers"), [(16, ["net-0"]), (64, ["net-0", "net-1"])])
def test_a_router_for_many_agent_sessions_runs_two_zenoh_workers_of_one_runtime(tmp_path, sessions, workers):
    """The values router_environment gives are ones Zenoh 1.10.2 takes: an idle router's threads are one runtime's
    one worker for 16 agent processes, its two for 64, and no default pool's (Zenoh's own would run five)."""
    from bench.scale import worker_threads
    from launcher.launch import router_environment

    env = {**os.environ, **router_environment({}, sessions, inherited={})}  # nobody connects: any free port
    log = tmp_path / "router.log"
    with open(log, "w") as out:
        router = subprocess.Popen([sys.executable, "-m", "launcher.cli", "router", "--listen",
                                   "tcp/127.0.0.1:0"], cwd=ROOT, env=env, stdout=out,
                                  stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: "router ready" in log.read_text() or router.poll() is not None, 20.0), log.read_text()
        assert router.poll() is None, log.read_text()
        assert worker_threads(router.pid) == workers
    finally:
        router.send_signal(signal.SIGINT)
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()


def test_spawn_confines_a_child_and_all_its_threads_to_the_given_cpus(tmp_path):
    from launcher.supervise import Supervisor

    cpu = min(os.sched_getaffinity(0))
    code = ("import os, threading, time; t = threading.Thread(target=time.sleep, args=(0.2,)); t.start(); "
            "print(sorted(os.sched_getaffinity(0)), sorted(os.sched_getaffinity(t.native_id)), flush=True); t.join()")
    sup = Supervisor(tmp_path / "logs")
    try:
        child = sup.spawn("probe", [sys.executable, "-c", code], cpus=frozenset({cpu}))
        assert child.popen.wait(timeout=10) == 0
        assert child.log_path.read_text().strip() == f"[{cpu}] [{cpu}]"
    finally:
        sup.stop()


def test_spawn_gives_a_child_its_threads_and_its_session_group_the_priority_asked(tmp_path):
    """The router's priority (launcher ROUTER_NICE): a thread's nice only weighs inside its scheduling group, and
    with autogroups each child of the launcher is a group of its own, so the session's group gets it too."""
    from launcher.supervise import Supervisor

    code = ("import os, threading, time; t = threading.Thread(target=time.sleep, args=(0.2,)); t.start(); "
            "g = (open('/proc/self/autogroup').read().split() or ['-'])[-1] if os.path.exists('/proc/self/autogroup') "
            "else '-'; "
            "print(os.getpriority(os.PRIO_PROCESS, 0), os.getpriority(os.PRIO_PROCESS, t.native_id), g, flush=True); "
            "t.join()")
    sup = Supervisor(tmp_path / "logs")
    try:
        low = sup.spawn("low", [sys.executable, "-c", code], nice=7)  # lowering needs no privilege
        plain = sup.spawn("plain", [sys.executable, "-c", code])
        assert low.popen.wait(timeout=10) == 0 and plain.popen.wait(timeout=10) == 0
        thread_nice = os.getpriority(os.PRIO_PROCESS, 0)
        # Without nice= a child keeps the launcher's thread priority, and its new session a fresh group at 0 where
        # the kernel puts sessions in autogroups ("-" where it does not: the file is missing or reads empty). The test
        # process's own group says nothing: CI's runs in the kernel's default group, whose file reads empty.
        plain_thread, plain_worker, plain_group = plain.log_path.read_text().split()
        assert [plain_thread, plain_worker] == [str(thread_nice)] * 2 and plain_group in ("0", "-")

        def group(nice: int) -> str:
            return "-" if plain_group == "-" else str(nice)

        assert low.log_path.read_text().split() == ["7", "7", group(7)]
        if os.geteuid() == 0:  # raising it (the router's -10) needs root
            high = sup.spawn("high", [sys.executable, "-c", code], nice=-10)
            assert high.popen.wait(timeout=10) == 0
            assert high.log_path.read_text().split() == ["-10", "-10", group(-10)]
    finally:
        sup.stop()
