"""The recorder: in-process (lockstep) feeding, and the real process on loopback Zenoh (SIGKILL, SIGTERM)."""

from __future__ import annotations

import math
import os
import selectors
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from agent import wire
from agent.scenario import parse_scenario
from launcher.logfile import read_log
from launcher.recorder import InProcessRecorder
from launcher.report import compute_report
from launcher.synthetic import SyntheticRun

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------ in-process


def _feed_synthetic(rec, spec: SyntheticRun, fleet: str = "syn") -> None:
    """The synthetic run's trajectories, wire-encoded, fed as the lockstep launcher feeds the recorder."""
    sc = parse_scenario(spec.scenario_text())
    from agent.formation import FormationPlan

    plan = FormationPlan(sc)
    enc = {vid: wire.StateEncoder(vid) for vid in (1, 2, 3)}
    start = spec.start_t_s
    rec.write(f"formation/{fleet}/cmd", wire.encode_command(wire.Command("start", "c1", start - 1.0, start)),
              start - 1.0)
    dt = 1.0 / spec.rate_hz
    for k in range(int(round(spec.duration_s / dt)) + 1):
        t = start + k * dt
        for vid in (1, 2, 3):
            p = list(plan.desired(vid, k * dt)[0])
            if vid == 2:
                p[0] += spec.a_m * math.exp(-k * dt / spec.tau_s)
            if vid == 3:
                p[2] += spec.b_m
            rec.write(f"formation/{fleet}/vehicle/{vid}/state",
                      enc[vid].encode(t, tuple(p), (0.0, 0.0, 0.0), None, "formation"), t)


def test_inprocess_recorder_derives_formation_error_and_feeds_the_report(tmp_path):
    spec = SyntheticRun()
    (tmp_path / "scenario.toml").write_text(spec.scenario_text())
    with InProcessRecorder(tmp_path / "log.mcap", tmp_path / "scenario.toml") as rec:
        _feed_synthetic(rec, spec)
        rec.write("formation/syn/vehicle/2/state", b"\xc1 not msgpack", spec.start_t_s)  # logged, not fatal
        rec.write("formation/syn/vehicle/2/state", msgpack.packb([1, 2, 3]), spec.start_t_s)  # not a map
    log = read_log(tmp_path / "log.mcap")
    assert not log.truncated
    fe = log.topic("/formation/error")
    # one every 50 ms of run time over 20 s
    assert len(fe) == pytest.approx(20.0 / 0.05, abs=2)
    for m in fe:  # the live error is the closed form at the sample's formation time
        assert m.data["error_m"] == pytest.approx(spec.formation_error(m.data["formation_t"]), abs=1e-9)
    trk = log.topic("/vehicle/3/error")
    assert all(m.data["altitude_error_m"] == pytest.approx(spec.b_m, abs=1e-9) for m in trk)
    scenes = log.topic("/scene")
    assert len(scenes) == pytest.approx(20.0 / 0.1, abs=2)
    ents = {e["id"] for e in scenes[-1].data["entities"]}
    assert ents == {"vehicle_1", "vehicle_2", "vehicle_3", "edges"}
    assert len(log.topic("/undecoded")) == 2
    assert len(log.topic("/tf")[-1].data["transforms"]) == 3
    assert log.attachments["scenario.toml"] == (tmp_path / "scenario.toml").read_bytes()
    rep = compute_report(tmp_path)
    assert rep["convergence_time_s"] == pytest.approx(spec.convergence_time(), abs=2e-3)
    assert rep["vehicles"]["3"]["altitude_error_final_m"] == pytest.approx(spec.b_m, abs=1e-6)


def test_channels_use_foxglove_schema_names_and_fields(tmp_path):
    """Foxglove picks panels by schema name; the entity fields are those of its published JSON schemas."""
    spec = SyntheticRun(duration_s=2.0)
    (tmp_path / "scenario.toml").write_text(spec.scenario_text())
    with InProcessRecorder(tmp_path / "log.mcap", tmp_path / "scenario.toml") as rec:
        _feed_synthetic(rec, spec)
    with open(tmp_path / "log.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    assert by_topic["/scene"][0] == "json" and by_topic["/scene"][1].name == "foxglove.SceneUpdate"
    assert by_topic["/tf"][1].name == "foxglove.FrameTransforms"
    assert by_topic["/formation/error"][1].encoding == "jsonschema"
    ent = next(e for e in read_log(tmp_path / "log.mcap").topic("/scene")[-1].data["entities"]
               if e["id"] == "vehicle_2")
    assert {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "spheres", "cubes", "texts"} <= set(ent)
    sphere = ent["spheres"][0]
    assert set(sphere) == {"pose", "size", "color"} and set(sphere["pose"]) == {"position", "orientation"}
    assert set(ent["timestamp"]) == {"sec", "nsec"} and ent["frame_id"] == "world"
    last = read_log(tmp_path / "log.mcap").topic("/vehicle/2/state")[-1].data["p"]
    assert [sphere["pose"]["position"][k] for k in "xyz"] == pytest.approx(last, abs=0.05)


# --------------------------------------------------------------------------------------- real process


def _zenoh_cfg():
    from agent.bus import zenoh_config

    return zenoh_config()


class RecorderProcess:
    def __init__(self, fleet: str, out: Path, *extra: str):
        self.out = out
        self.p = subprocess.Popen([sys.executable, "-m", "launcher.recorder", "--fleet", fleet, "--out", str(out),
                                   *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env=os.environ | {"PYTHONUNBUFFERED": "1"})

    def wait_line(self, prefix: str, timeout_s: float = 20.0) -> str:
        sel = selectors.DefaultSelector()
        sel.register(self.p.stdout, selectors.EVENT_READ)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if sel.select(timeout=max(0.0, end - time.monotonic())):
                line = self.p.stdout.readline()
                if not line:
                    break
                if line.startswith(prefix):
                    return line
        raise AssertionError(f"recorder never printed {prefix!r} (rc {self.p.poll()})")

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(timeout=10)
        self.p.stdout.close()


@pytest.fixture
def recorder(tmp_path):
    procs = []

    def start(fleet: str) -> RecorderProcess:
        r = RecorderProcess(fleet, tmp_path / "log.mcap")
        procs.append(r)
        r.wait_line("recorder: recording")
        return r

    yield start
    for r in procs:
        r.kill()


def _publish(fleet: str, n: int, rate_hz: float = 100.0, vid: int = 2) -> list[float]:
    """n states at rate_hz from a real Zenoh session; returns their t (wall clock = run clock at speed 1)."""
    import zenoh

    ts = []
    with zenoh.open(_zenoh_cfg()) as s:
        pub = s.declare_publisher(f"formation/{fleet}/vehicle/{vid}/state",
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        end = time.monotonic() + 15.0
        while not pub.matching_status.matching:  # the recorder's subscriber is routed to us
            assert time.monotonic() < end, "recorder never matched"
            time.sleep(0.005)
        enc = wire.StateEncoder(vid)
        t_next = time.monotonic()
        for k in range(n):
            t = time.time()
            pub.put(enc.encode(t, (0.01 * k, 0.0, 1.0), (1.0, 0.0, 0.0), None, "formation"))
            ts.append(t)
            t_next += 1.0 / rate_hz
            time.sleep(max(0.0, t_next - time.monotonic()))
    return ts


def test_sigkill_loses_at_most_the_last_second(recorder, tmp_path):
    fleet = f"rk{uuid.uuid4().hex[:8]}"
    rec = recorder(fleet)
    ts = _publish(fleet, 300)  # 3 s at 100 Hz
    os.kill(rec.p.pid, signal.SIGKILL)
    t_kill = time.time()
    rec.kill()
    log = read_log(tmp_path / "log.mcap")
    assert log.truncated  # no footer: it really died mid-file
    got = sorted(m.data["t"] for m in log.topic("/vehicle/2/state"))
    assert got, "nothing survived the SIGKILL"
    lost_s = t_kill - got[-1]
    assert lost_s <= 1.0, f"lost the last {lost_s:.2f} s"
    # and nothing is missing before that: every state older than the last surviving one is there
    assert got == [t for t in ts if t <= got[-1]]
    assert len(got) >= 200


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_finishes_a_complete_file_and_exits_0(recorder, tmp_path, sig):
    fleet = f"rt{uuid.uuid4().hex[:8]}"
    rec = recorder(fleet)
    ts = _publish(fleet, 120)
    os.kill(rec.p.pid, sig)
    assert rec.p.wait(timeout=15) == 0
    with open(tmp_path / "log.mcap", "rb") as f:  # the library's seeking reader needs the summary/footer
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        chans = {c.id: c.topic for c in summary.channels.values()}
        counts = {chans[k]: v for k, v in summary.statistics.channel_message_counts.items()}
        assert counts["/vehicle/2/state"] == len(ts)
        assert sum(1 for _ in reader.iter_messages(topics=["/vehicle/2/state"])) == len(ts)
    assert not read_log(tmp_path / "log.mcap").truncated
