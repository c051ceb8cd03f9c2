"""The benchmarks run and print their JSON shape: tiny sizes, no timed assertions (figures: docs/PERFORMANCE.md)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 60.0, env: dict[str, str] | None = None) -> dict:
    out = subprocess.run([sys.executable, "-m", *args, "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=timeout, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _assert_speed(probe: dict) -> None:
    """One bench.host_speed probe: both figures, in ns, positive and finite (no timing asserted)."""
    assert set(probe) == {"python_loop_ns", "python_memory_ns", "sha256_ns_per_kib"}, probe
    assert all(isinstance(v, float) and 0.0 < v < 1e9 for v in probe.values()), probe


def _assert_interpreter(py: dict) -> None:
    """The interpreter that ran a benchmark: this test's own (the benchmarks run under sys.executable)."""
    assert py == {"executable": sys.executable, "version": platform.python_version(),
                  "libpython": py["libpython"]}, py
    assert py["libpython"] in ("shared", "static")


def _assert_speed_window(r: dict) -> None:
    """A benchmark's `host_speed`: the probe taken before its measured window and after it, and the interpreter."""
    assert set(r["host_speed"]) == {"before", "after", "interpreter"}
    _assert_speed(r["host_speed"]["before"])
    _assert_speed(r["host_speed"]["after"])
    _assert_interpreter(r["host_speed"]["interpreter"])


def test_host_speed_shape():
    r = _run("bench.host_speed")
    _assert_interpreter(r.pop("interpreter"))
    _assert_speed(r)
    out = subprocess.run([sys.executable, "-m", "bench.host_speed"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("interpreted Python: ") and " ns a KiB" in out.stdout
    assert " ns a random read of 32 MB" in out.stdout
    assert f"; Python {platform.python_version()} ({sys.executable}, libpython " in out.stdout


def test_libpython_linking_is_read_off_the_process_mappings(tmp_path):
    from bench.host_speed import libpython_linking

    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 00000000 08:01 42 /root/.pyenv/versions/3.11.7/lib/libpython3.11.so.1.0\n"
                    "7f02-7f03 r-xp 00000000 08:01 43 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert libpython_linking(maps) == "shared"
    maps.write_text("5500-5501 r-xp 00000000 08:01 44 /usr/bin/python3.11\n"
                    "7f02-7f03 r-xp 00000000 08:01 43 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert libpython_linking(maps) == "static"
    assert libpython_linking(tmp_path / "none") in ("shared", "static")  # unreadable: the build's own say


@pytest.mark.parametrize("workers", [1, 2])
def test_inproc_shape(workers):
    r = _run("bench.inproc", "--vehicles", "2", "--duration", "1", "--no-numba", "--workers", str(workers))
    assert set(r) >= {"vehicles", "sim_seconds", "wall_seconds", "realtime_factor", "kernel", "workers", "host_speed"}
    _assert_speed_window(r)
    assert r["vehicles"] == 2 and r["kernel"] == "python" and r["sim_seconds"] > 1.0 and r["workers"] == workers
    if workers == 1:
        assert "worker_round_ms" not in r and "coordinator_wait_ms" not in r
    else:  # the balance of the split: every worker's mean round, and the coordinator's mean wait, in a round's time
        rounds = r["worker_round_ms"]
        assert len(rounds) == workers and all(0 < x < 1e3 * r["wall_seconds"] for x in rounds)
        assert 0 <= r["coordinator_wait_ms"] < 1e3 * r["wall_seconds"]


def test_sim_shape():
    r = _run("bench.sim", "--seconds", "2", "--setpoint", "attitude")  # (with 1 its free run is still settling)
    rt = r["real_time"]
    assert set(rt) == {"window_s", "cpu_percent_flying", "cpu_percent_idle", "physics_rate_hz", "setpoint_rate_hz",
                       "setpoint", "telemetry_msgs_per_s", "host_steal_percent_flying"}
    assert rt["cpu_percent_flying"] > 0 and rt["telemetry_msgs_per_s"] > 50  # it flew on its 50 Hz streams
    assert 0.0 <= rt["host_steal_percent_flying"] <= 100.0 * os.cpu_count()
    assert r["free_running"]["steps_per_s"] > 0


def test_agent_shape():
    r = _run("bench.agent", "--startup-runs", "1", "--quick", "--sections", timeout=180.0)
    for k in ("control_law_us", "state_encode_us", "state_decode_us", "setpoint_encode_us",
              "startup_to_first_setpoint_s"):
        assert isinstance(r[k], float) and r[k] > 0, k
    assert set(r["tick_cpu_us"]) == {"back_to_back", "after_1ms", "after_10ms", "after_10ms_spinning"}
    assert all(isinstance(v, float) and v > 0 for v in r["tick_cpu_us"].values())
    assert set(r["host_us"]) == {"syscall", "udp_send_recv", "thread_wake", "udp_read_after_sleep_polled",
                                 "udp_read_after_sleep_eagain", "udp_read_nothing_after_sleep_polled",
                                 "udp_read_nothing_after_sleep_eagain"}
    assert all(isinstance(v, float) and v > 0 for v in r["host_us"].values())
    _assert_speed_window(r)
    # one agent flew in formation on its three parents' states, and its threads' CPU adds up; three times: its
    # states taken by a pump thread per parent (the default), by the control loop at its tick, and that with the
    # onboard unit's environment, and that with its Zenoh peer over a Unix socket
    for key in ("flight", "flight_tick", "flight_onboard", "flight_onboard_unix"):
        f = r[key]
        assert set(f) == {"seconds", "parents", "rate_hz", "cpu_percent", "cpu_percent_by_thread", "rss_mb",
                          "sim_cpu_percent", "state_out_hz", "host_steal_percent", "zenoh_links"}, key
        # its Zenoh peer (this benchmark's session) over loopback TCP, or over Unix sockets alone
        links = f["zenoh_links"]
        assert (links["tcp"], links["unix"] >= 1) == (0, True) if key.endswith("_unix") else (
            links["tcp"] >= 1 and links["unix"] == 0), (key, links)
        assert 0.0 <= f["host_steal_percent"] <= 100.0 * os.cpu_count()
        assert f["sim_cpu_percent"] > 0  # the sim ran 1 kHz physics meanwhile
        assert 40.0 < f["state_out_hz"] < 60.0, key  # its state went out to a listener, one a tick, as in a flight
        assert f["parents"] == 3 and f["seconds"] >= 1.0 and 45.0 < f["rate_hz"] < 55.0 and 0 < f["rss_mb"] < 200
        assert f["cpu_percent_by_thread"]["main"] > 0
        assert abs(sum(f["cpu_percent_by_thread"].values()) - f["cpu_percent"]) < 0.1
    # Python's threads other than the main one (the OS names them all "python"): the pumps work for every sample
    # (150 a second), and with the states taken at the tick no Python thread but the main one has work.
    assert r["flight"]["cpu_percent_by_thread"]["python"] > 0.05
    assert r["flight_tick"]["cpu_percent_by_thread"].get("python", 0.0) < 0.05
    # and as the onboard unit runs it: Zenoh's runtimes on one thread (net-0), no rx workers
    for key in ("flight_onboard", "flight_onboard_unix"):
        onboard = r[key]["cpu_percent_by_thread"]
        assert onboard["net-0"] > 0 and not any(k.startswith("rx-") for k in onboard), (key, onboard)
    # the tick's sections, in the lockstep fleet (memory transports) and in the real process (UDP, Zenoh)
    for where, transport, other in (("lockstep", "memory", "UDP"), ("real_time", "UDP", "memory")):
        sec = r["tick_sections"][where]
        us = sec["us_per_tick"]
        assert sec["ticks"] > 10 and us["tick"] > 0 and us["controller (the control law)"] > 0, where
        assert f"link.poll: transport recv ({transport})" in us and f"link.poll: transport recv ({other})" not in us
        assert us["link.poll: frames split"] > 0, where  # framed in lockstep too: the real-time agent's work
        top = ("link.poll", "states: decoded and checked", "controller (the control law)", "setpoint sent",
               "own state published")
        assert sum(us[k] for k in top) <= us["tick"] * 1.01, where  # sections inside the tick, not beside it


def test_host_floor_shape():
    r = _run("bench.host_floor", "--rounds", "1", "--cycles", "25")
    assert (r["rounds"], r["cycles"], r["period_ms"]) == (1, 25, 20.0)
    for lang in ("c", "python"):
        sleep, io = r[lang]["sleep"], r[lang]["sleep_io"]
        for arm in (sleep, io):
            assert arm["us_per_cycle"] > 0 and arm["runs_us"] == [arm["us_per_cycle"]], lang
            assert arm["percent_at_50hz"] == pytest.approx(arm["us_per_cycle"] / 200, abs=0.006), lang
        # the sleep arms did no I/O; the I/O arms read the feeder's one datagram per 20 ms and sent one setpoint
        # per cycle, so they measured what they claim to
        assert (sleep["reads_per_cycle"], sleep["sends_per_cycle"]) == (0.0, 0.0), lang
        assert io["sends_per_cycle"] == 1.0 and 0.7 <= io["reads_per_cycle"] <= 1.3, (lang, io)
    # the Zenoh arm: the same I/O, the three parents' states drained at the tick (50 Hz each) and its own state
    # published to a subscriber that received one a cycle; its percentage is its whole process's, Zenoh's threads
    # included, so it is above its main thread's
    z = r["python"]["sleep_io_zenoh"]
    assert z["sends_per_cycle"] == 1.0 and 0.7 <= z["reads_per_cycle"] <= 1.3, z
    assert 2.4 <= z["states_per_cycle"] <= 3.6 and z["delivered_per_cycle"] >= 0.9, z
    assert z["process_us_per_cycle"] > z["us_per_cycle"] > 0 and z["process_runs_us"] == [z["process_us_per_cycle"]]
    assert z["percent_at_50hz"] == pytest.approx(z["process_us_per_cycle"] / 200, abs=0.006)


def test_host_floor_without_a_compiler_says_so_in_one_line():
    out = subprocess.run([sys.executable, "-m", "bench.host_floor", "--rounds", "1", "--cycles", "2"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60, env={"PATH": "/nonexistent"})
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip() == "bench.host_floor: no C compiler (cc or gcc) on PATH"


@pytest.mark.parametrize("n,topology,sims_per_process,agents_per_process,pin,onboard,sim_kernel,link",
                         [(2, "mesh", 1, 1, False, False, "python", "tcp"),
                          (2, "router", 2, 2, True, False, "python", "unix"),
                          (2, "mesh", 1, 1, False, True, "python", "tcp"),
                          (2, "mesh", 2, 1, False, False, "aot", "unix")])
def test_scale_shape(n, topology, sims_per_process, agents_per_process, pin, onboard, sim_kernel, link, tmp_path):
    # /proc's CPU comes in whole 10 ms ticks, so a process that ran under 10 ms in the window can read 0: a leader
    # agent (no parent) at 50 Hz took 0.7-1 % of a core on the twenty-fifth pass's quick host, and read 0.0 in a
    # 1 s window of a CI run; in 3 s it runs >= 20 ms, as an onboard agent (~2.5 %) does in any window
    duration = "3"
    # --sim-kernel aot builds the compiled kernel first when it is not there: here, into this test's directory
    r = _run("bench.scale", "--vehicles", str(n), "--rate", "50", "--duration", duration, "--error-s", "0.5",
             "--topology", topology, "--sims-per-process", str(sims_per_process),
             "--agents-per-process", str(agents_per_process), *(["--pin-cpus"] if pin else []),
             *(["--onboard-agents"] if onboard else []), "--sim-kernel", sim_kernel,
             *(["--zenoh-link", link] if link != "tcp" else []), timeout=150.0,
             env={**os.environ, "FORMATION_KERNEL_DIR": str(tmp_path)})
    assert r["sim_kernel"] == sim_kernel and r["sim_vehicles_on_kernel"] == n  # what the sims said they ran
    assert set(r) == {"vehicles", "rate_hz", "duration_s", "achieved_rate_hz", "deadline_miss_fraction",
                      "state_age_ms", "e2e_latency_ms", "cpu_percent", "rss_mb", "zenoh_baseline_us",
                      "formation_error_final_m", "topology", "router_cpu_percent", "router_threads", "sim_kernel",
                      "sims_per_process", "agents_per_process", "agents_reporting", "exited", "pin_cpus",
                      "in_formation", "onboard_agents", "agent_state_intake", "agents_with_zenoh_runtime",
                      "sim_vehicles_on_kernel", "host_steal_percent", "host_speed", "tick_stagger_ms", "zenoh_link"}
    assert r["zenoh_link"] == link  # the launcher's default (TCP on loopback), or every session on a Unix socket
    assert r["tick_stagger_ms"] == 1.0  # the launcher's: parents first, 1 ms apart (launcher.launch.prepare)
    assert 0.0 <= r["host_steal_percent"] <= 100.0 * os.cpu_count()
    _assert_speed_window(r)
    # --onboard-agents reached the agents: the tick intake in their scenario. The unit's runtime is in the environment
    # of every agent process of one vehicle, as the launcher starts them (launcher.launch.agent_environment), and of
    # no process of several (--pin-cpus splits a group of 2 over 2 CPUs into two of one)
    assert r["onboard_agents"] == onboard and r["agent_state_intake"] == ("tick" if onboard else "arrival")
    from launcher.launch import id_groups

    groups = id_groups(list(range(1, n + 1)), agents_per_process, len(os.sched_getaffinity(0)) if pin else 1)
    assert r["agents_with_zenoh_runtime"] == (n if onboard else sum(len(g) for g in groups if len(g) == 1))
    assert r["agents_reporting"] == n and r["exited"] == 0 and r["in_formation"] == n
    assert r["sims_per_process"] == sims_per_process and r["cpu_percent"]["sim_mean"] > 0 and r["pin_cpus"] == pin
    assert r["agents_per_process"] == agents_per_process and r["cpu_percent"]["agent_mean"] > 0
    # the mean CPU by parent count needs an agent per process (a process of two cannot be split)
    assert (r["cpu_percent"]["agent_by_parents"] is None) == (agents_per_process > 1)
    assert r["topology"] == topology and (r["router_cpu_percent"] is None) == (topology == "mesh")
    # the launcher's router runs Zenoh's runtimes handed over to one (launcher.launch.router_environment): its threads
    # are that runtime's ("net-0", and "net-1" for its blocking calls), none of the default rx / tx / app / acc pools
    if topology == "mesh":
        assert r["router_threads"] is None
    else:
        assert "net-0" in r["router_threads"] and all(t.startswith("net-") for t in r["router_threads"])
    assert set(r["achieved_rate_hz"]) == {"min", "p50"} and set(r["state_age_ms"]) == {"p50", "p99", "max"}
    assert set(r["e2e_latency_ms"]) == {"p50", "p99"}
    assert set(r["cpu_percent"]) == {"agent_mean", "sim_mean", "total", "agent_by_parents"}
    by_parents = r["cpu_percent"]["agent_by_parents"]  # the leader has no parent, vehicle 2 follows it
    assert by_parents is None or set(by_parents) == {"0", "1"} and all(v > 0 for v in by_parents.values())
    assert set(r["rss_mb"]) == {"agent_max", "sim_max"}
    assert set(r["zenoh_baseline_us"]) == {"one_way_p50", "one_way_p99"}
    assert r["vehicles"] == n and r["achieved_rate_hz"]["min"] > 0


def test_matrix_report_keys_onboard_agents_and_compiled_sims_apart(tmp_path, capsys):
    """Rows of this pass's matrix: the default agents on plain sims, the onboard agents, and (a copy marked so)
    compiled sims are three rows of the table, never one median; the figure draws them apart."""
    from bench import matrix

    rows = [json.loads(line) for line in (ROOT / "bench/results/perf-session17-matrix.jsonl").read_text().splitlines()]
    scale16 = [r for r in rows if r["bench"] == "scale" and r["result"]["vehicles"] == 16
               and r["result"]["rate_hz"] == 100.0 and r["result"]["topology"] == "mesh"
               and r["result"]["sims_per_process"] == 1]
    plain = next(r for r in scale16 if not r["result"]["onboard_agents"])
    onboard = next(r for r in scale16 if r["result"]["onboard_agents"])
    aot = json.loads(json.dumps(plain))
    aot["result"]["sim_kernel"] = "aot"
    aot["result"]["cpu_percent"]["total"] = 123.4
    staggered = json.loads(json.dumps(plain))  # the agents ticking parents first (formation launch's default)
    staggered["result"]["tick_stagger_ms"] = 1.0
    f = tmp_path / "rows.jsonl"
    f.write_text("".join(json.dumps(r) + "\n" for r in (plain, onboard, aot, staggered)))
    fig = tmp_path / "fig.png"
    assert matrix.main(["report", str(f), "--figure", str(fig)]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 16 | 100 |")]
    assert [line.split(" | ")[2] for line in table] == ["mesh", "mesh, aot sims", "mesh, onboard agents",
                                                        "mesh, stagger 1 ms"]
    assert "/ 123.4 |" in table[1] and fig.stat().st_size > 10_000


def test_matrix_figure_draws_the_rows_whose_agents_tick_parents_first():
    """Every scale row since 756667a carries the launcher's tick stagger: the figure's curves (PX4 SITL's shape,
    the default agents, plain sims) are still those rows, with the router's at 16 @ 100 Hz where both exist; the
    onboard agents and the compiled sims stay off the curves. The twenty-fifth pass's figure came out empty without."""
    from bench import matrix

    rows = matrix.load_rows(ROOT / "bench/results/perf-session25-matrix.jsonl")
    curves = matrix.figure_curves(matrix.scale_runs(rows))
    assert sorted(curves[100.0]) == [4, 8, 16] and sorted(curves[50.0]) == [4, 8, 16, 32]
    assert sorted(curves[20.0]) == [48]
    assert [r["topology"] for r in curves[100.0][16]] == ["router"] * 3
    for runs in (run for by_n in curves.values() for run in by_n.values()):
        assert all(r["tick_stagger_ms"] == 1.0 and not r["onboard_agents"] and r["sim_kernel"] == "python"
                   and r["sims_per_process"] == 1 and r["agents_per_process"] == 1 for r in runs)
    assert matrix._topology("router, onboard agents, aot sims, stagger 1 ms") == ("router", "onboard agents, aot sims")
    assert matrix._topology("mesh, stagger 1 ms") == ("mesh", "")


def test_matrix_report_gives_the_host_speed_of_the_runs_that_have_it(tmp_path, capsys):
    from bench import matrix

    rows = [json.loads(line) for line in (ROOT / "bench/results/perf-session17-matrix.jsonl").read_text().splitlines()]
    old = next(r for r in rows if r["bench"] == "inproc")
    runs = [old]
    for loop_ns in (400.0, 100.0, 250.0):  # newer rows: the probe before the window (and after it)
        r = json.loads(json.dumps(old))
        probe = {"python_loop_ns": loop_ns, "python_memory_ns": loop_ns / 2, "sha256_ns_per_kib": 2 * loop_ns}
        r["result"]["host_speed"] = {"before": probe, "after": probe}
        if loop_ns != 400.0:  # the twenty-second pass's rows also say which interpreter ran
            r["result"]["host_speed"]["interpreter"] = {"executable": "/usr/bin/python3.11", "version": "3.11.2",
                                                        "libpython": "static"}
        runs.append(r)
    f = tmp_path / "rows.jsonl"
    f.write_text("".join(json.dumps(r) + "\n" for r in runs))
    assert matrix.main(["report", str(f)]) == 0
    out = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("host speed", "interpreter"))]
    assert out == ["host speed before the runs' windows (3 runs), python_loop_ns: median 250.0, 100.0-400.0",
                   "host speed before the runs' windows (3 runs), python_memory_ns: median 125.0, 50.0-200.0",
                   "host speed before the runs' windows (3 runs), sha256_ns_per_kib: median 500.0, 200.0-800.0",
                   "interpreter of the runs: Python 3.11.2 (/usr/bin/python3.11, libpython static): 2 runs"]
    # Rows of two interpreters: the report says that its medians mix them.
    runs[1]["result"]["host_speed"]["interpreter"] = {"executable": "/opt/py/bin/python", "version": "3.11.7",
                                                      "libpython": "shared"}
    f.write_text("".join(json.dumps(r) + "\n" for r in runs))
    assert matrix.main(["report", str(f)]) == 0
    out = [line for line in capsys.readouterr().out.splitlines() if line.startswith("interpreter")]
    assert out == ["interpreters of the runs: Python 3.11.2 (/usr/bin/python3.11, libpython static): 2 runs; "
                   "Python 3.11.7 (/opt/py/bin/python, libpython shared): 1 run (the medians above mix them)"]


def test_scale_cpu_percent_is_over_each_process_own_interval():
    from bench.scale import cpu_and_time_s, cpu_percent

    # 0.5 s of CPU over the 10 s between that process's two readings: 5 %, whatever the window's own span was.
    assert cpu_percent((10.0, 100.0), (10.5, 110.0)) == pytest.approx(5.0)
    cpu_s, t_s = cpu_and_time_s(os.getpid())
    assert cpu_s > 0.0 and t_s == pytest.approx(__import__("time").monotonic(), abs=5.0)
