"""The benchmarks' command lines and `formation cmd` refuse bad input before anything starts: argparse's usage line
and one error line naming the argument, exit 2, no traceback. bench.matrix neither measures for minutes before
finding that it cannot write its rows, nor reads a file that is not its rows without saying which line; and
`formation cmd` sends no command that every agent would drop (its operator would see only "no ack")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agent import command as agent_command
from bench import agent, inproc, matrix, paper, scale, sim, tick_sections, zenoh_pair
from launcher import cli

ROOT = Path(__file__).resolve().parents[1]

BAD = [
    (scale, ["--vehicles", "0"], "argument --vehicles: must be 1..250, got 0"),
    (scale, ["--vehicles", "251"], "argument --vehicles: must be 1..250, got 251"),
    (scale, ["--rate", "-5"], "argument --rate: must be 1..1000, got -5"),
    (scale, ["--duration", "-1"], "argument --duration: must be > 0, got -1"),
    (scale, ["--duration", "nan"], "argument --duration: must be finite, got 'nan'"),
    (scale, ["--vehicles", "4.5"], "argument --vehicles: expected an integer, got '4.5'"),
    (scale, ["--sims-per-process", "0"], "argument --sims-per-process: must be >= 1, got 0"),
    (scale, ["--agents-per-process", "-2"], "argument --agents-per-process: must be >= 1, got -2"),
    (scale, ["--port-offset", "-1"], "argument --port-offset: must be >= 0, got -1"),
    (scale, ["--error-s", "-1"], "argument --error-s: must be >= 0, got -1"),
    (inproc, ["--vehicles", "-3"], "argument --vehicles: must be 1..250, got -3"),
    (inproc, ["--rate", "0"], "argument --rate: must be 1..1000, got 0"),
    (inproc, ["--duration", "-5"], "argument --duration: must be > 0, got -5"),
    (inproc, ["--workers", "0"], "argument --workers: must be >= 1, got 0"),
    (agent, ["--startup-runs", "0"], "argument --startup-runs: must be >= 1, got 0"),
    (agent, ["--flight-seconds", "-1"], "argument --flight-seconds: must be >= 0, got -1"),
    (sim, ["--seconds", "-1"], "argument --seconds: must be > 0, got -1"),
    (sim, ["--setpoint-hz", "0"], "argument --setpoint-hz: must be in (0, 1000], got 0"),
    (matrix, ["run", "--out", "x.jsonl", "--runs", "0"], "argument --runs: must be >= 1, got 0"),
    (matrix, ["run", "--out", "x.jsonl", "--only", "scal"],
     "argument --only: expected a comma-separated subset of agent,inproc,scale, got 'scal'"),
    (matrix, ["run", "--out", "x.jsonl", "--pause", "-1"], "argument --pause: must be >= 0, got -1"),
    (zenoh_pair, ["pub", "--key", "k", "--rate", "0"], "argument --rate: must be > 0, got 0"),
    (paper, ["--speed", "0"], "argument --speed: must be in (0, 50], got 0"),
    (paper, ["--only", "exp3"], "argument --only: invalid choice: 'exp3'"),
    (tick_sections, ["--out", "x", "--vid", "0", "--", "agent"], "argument --vid: must be >= 1, got 0"),
]


@pytest.mark.parametrize("module, argv, message", BAD, ids=[f"{m.__name__} {' '.join(a)}" for m, a, _ in BAD])
def test_bad_argument_is_refused_in_one_line(module, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative --out stays here (it is never written: the parser refuses first)
    with pytest.raises(SystemExit) as e:
        module.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"python -m {module.__name__}") and message in last, err
    assert not any(tmp_path.iterdir())  # nothing written, nothing started


def test_as_a_user_runs_it_nothing_starts():
    """The user's view of one case: a negative window used to run a whole 4-vehicle flight and exit 0."""
    r = subprocess.run([sys.executable, "-m", "bench.scale", "--vehicles", "4", "--duration", "-1", "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines()[-1] == "python -m bench.scale: error: argument --duration: must be > 0, got -1"


def test_matrix_refuses_an_unwritable_out_before_measuring(capsys, tmp_path):
    out = tmp_path / "no-such-dir" / "rows.jsonl"
    assert matrix.main(["run", "--out", str(out), "--only", "agent"]) == 2
    err = capsys.readouterr().err
    assert err == f"python -m bench.matrix: error: --out {out}: No such file or directory\n"


def test_matrix_report_names_the_file_and_the_line(capsys, tmp_path):
    missing = tmp_path / "missing.jsonl"
    assert matrix.main(["report", str(missing)]) == 2
    assert capsys.readouterr().err == f"python -m bench.matrix: error: {missing}: No such file or directory\n"
    rows = tmp_path / "rows.jsonl"
    good = {"bench": "inproc", "args": [], "load1": 0.5, "t": "2026-12-17T19:00:00Z",
            "result": {"vehicles": 1, "workers": 1, "sim_seconds": 16.5, "wall_seconds": 0.1, "realtime_factor": 165.0}}
    rows.write_text(json.dumps(good) + "\n\n" + "{not json\n")
    assert matrix.main(["report", str(rows)]) == 2
    assert capsys.readouterr().err == (f"python -m bench.matrix: error: {rows}: line 3 is not a row of bench.matrix "
                                       "run\n")
    no_result = {k: v for k, v in good.items() if k != "result"}
    for bad in ([1, 2], {**good, "bench": "scale"}, {**good, "load1": None}, no_result):
        rows.write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
        assert matrix.main(["report", str(rows)]) == 2
        assert "line 2 is not a row" in capsys.readouterr().err
    rows.write_text("\n")
    assert matrix.main(["report", str(rows)]) == 2
    assert capsys.readouterr().err == f"python -m bench.matrix: error: {rows}: no rows\n"
    rows.write_text(json.dumps(good) + "\n")
    assert matrix.main(["report", str(rows)]) == 0
    assert "165" in capsys.readouterr().out  # the one inproc row's factor, in its table


ARG = "formation cmd: error: argument"
CMD_BAD = [
    (["goto", "--target", "1,2,3", "--duration", "-1"], f"{ARG} --duration: must be in (0, 9999], got -1"),
    (["goto", "--target", "1,2,3", "--duration", "nan"], f"{ARG} --duration: must be finite, got 'nan'"),
    (["start", "--start-in", "-2"], f"{ARG} --start-in: must be >= 0, got -2"),
    (["land", "--timeout", "-1"], f"{ARG} --timeout: must be >= 0, got -1"),
    (["goto", "--target", "1,nan,3"], "formation: error: --target: expected X,Y,Z in metres, got '1,nan,3'"),
    (["goto", "--target", "1,2"], "formation: error: --target: expected X,Y,Z in metres, got '1,2'"),
    (["goto", "--target", "1,2,1e6"],
     "formation: error: --target: each coordinate must be within +-10000 m, got '1,2,1e6'"),
    (["goto"], "formation: error: goto needs --target X,Y,Z"),
]


@pytest.mark.parametrize("argv, message", CMD_BAD, ids=[" ".join(a) for a, _ in CMD_BAD])
def test_formation_cmd_refuses_what_agents_would_drop(argv, message, capsys, monkeypatch):
    def never(*a, **k):
        raise AssertionError("a command was sent")

    monkeypatch.setattr(agent_command, "send_command", never)
    try:
        code = cli.main(["cmd", *argv, "--fleet", "nobody"])
    except SystemExit as e:
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == message


@pytest.mark.parametrize("offset", ["-6424", "50496", "60000"])
def test_launch_port_offset_must_keep_every_port_valid(offset, capsys, tmp_path):
    out = tmp_path / "run"
    assert cli.main(["launch", str(ROOT / "scenarios" / "exp1-static-square.toml"), "--out", str(out),
                     "--port-offset", offset]) == 2
    assert capsys.readouterr().err == ("formation: error: --port-offset must be -6423..50495 (every port it moves "
                                       f"within 1024..65535), got {offset}\n")
    assert not out.exists()  # refused before anything is written


BAD_ZENOH = '{mode: "peer", listen: {endpoints: ["bogus"]}}\n'
BAD_ENDPOINT = "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: bogus"


def test_zenoh_errors_read_as_one_line_without_rust_source_paths(tmp_path):
    import zenoh

    from agent.bus import zenoh_error_text

    bad = tmp_path / "bad.json5"
    bad.write_text(BAD_ZENOH)
    with pytest.raises(zenoh.ZError) as e:
        zenoh.Config.from_file(str(bad))
    assert "/root/.cargo" in str(e.value) or ".rs:" in str(e.value)  # what zenoh itself says
    assert zenoh_error_text(e.value) == BAD_ENDPOINT
    assert zenoh_error_text(RuntimeError("invalid port value at /x/y/lib.rs:62.")) == "invalid port value"
    assert zenoh_error_text(RuntimeError("")) == "RuntimeError"


@pytest.mark.parametrize("argv, prefix", [
    (["-m", "launcher.cli", "cmd", "land", "--fleet", "nobody", "--zenoh", "{bad}"],
     "formation: error: --zenoh {bad}: "),
    (["-m", "agent.main", "--scenario", str(ROOT / "scenarios" / "exp1-static-square.toml"), "--id", "2", "--zenoh",
      "{bad}"], "formation-agent: --zenoh {bad}: "),
], ids=["formation cmd", "formation-agent"])
def test_a_bad_zenoh_file_is_one_line_exit_2(argv, prefix, tmp_path):
    """`formation cmd --zenoh` with a bad file used to end in zenoh's traceback."""
    bad = tmp_path / "bad.json5"
    bad.write_text(BAD_ZENOH)
    argv = [a.replace("{bad}", str(bad)) for a in argv]
    r = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr == prefix.replace("{bad}", str(bad)) + BAD_ENDPOINT + "\n"


def test_a_router_that_cannot_listen_names_its_endpoint():
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "router", "--listen", "tcp/127.0.0.1:99999"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr == "formation router: cannot open the router on tcp/127.0.0.1:99999: invalid port value\n"


@pytest.mark.parametrize("value", ["-5", "0", "101"])
def test_router_keep_alive_is_the_scenarios_range(value, capsys):
    assert cli.main(["router", "--keep-alive", value]) == 2  # refused before a session opens
    assert capsys.readouterr().err == f"formation router: --keep-alive must be 1..100, got {value}\n"


@pytest.mark.parametrize("vid", ["0", "251"])
def test_keys_are_issued_only_for_a_possible_vehicle_id(vid, capsys, tmp_path):
    keys = tmp_path / "keys"
    assert cli.main(["keys", "init", str(keys)]) == 0
    before = sorted(p.name for p in keys.iterdir())
    capsys.readouterr()
    assert cli.main(["keys", "issue", str(keys), "--vehicle", vid]) == 2
    assert capsys.readouterr().err == f"formation: error: --vehicle must be 1..250 (a vehicle id), got {vid}\n"
    assert sorted(p.name for p in keys.iterdir()) == before  # no key, no certificate
