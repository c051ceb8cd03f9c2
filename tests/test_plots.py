"""Figures: valid PNGs of the configured size, one set per run, an overlaid set for two runs."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import pytest

from launcher.plots import DPI, SIZE_IN, curves, make_plots
from launcher.rundata import load_run
from launcher.synthetic import SyntheticRun, write_synthetic_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NAMES = ("xy.png", "altitude.png", "formation_error.png")


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    a = write_synthetic_run(tmp_path_factory.mktemp("with"), SyntheticRun(name="with"))
    b = write_synthetic_run(tmp_path_factory.mktemp("without"), SyntheticRun(b_m=0.2, zeta=0.0, tau_s=4.0,
                                                                             name="without"))
    return a, b


def test_one_run_gives_three_pngs_of_the_configured_size(runs):
    a, _ = runs
    paths = make_plots(a)
    assert [p.name for p in paths] == list(NAMES)
    assert all(p.parent == a / "plots" for p in paths)
    for p in paths:
        w, h = png_size(p)
        assert (w, h) == (round(SIZE_IN[0] * DPI), round(SIZE_IN[1] * DPI))  # 840 x 600
        assert 15_000 < p.stat().st_size < 1_000_000  # drawn, not blank, not runaway


def test_the_curves_carry_the_run(runs):
    a, _ = runs
    c = curves(load_run(a))
    spec = SyntheticRun()
    assert set(c.tracks) == {2, 3}
    assert c.takeoff_span == pytest.approx((-spec.takeoff_s, 0.0))
    assert c.landing_span == pytest.approx((spec.duration_s, spec.duration_s + spec.landing_s), abs=0.05)
    assert c.convergence_ft_s == pytest.approx(spec.convergence_time(), abs=0.05)  # 50 ms plotting grid
    assert c.tracks[2].p_m[0].tolist() == pytest.approx([1.0 + spec.a_m, 0.0, 0.0])  # initial square
    assert c.tracks[3].p_m[-1].tolist() == pytest.approx([0.0, 1.0, spec.b_m], abs=1e-9)  # final circle


def test_overlay_of_two_runs(runs):
    a, b = runs
    paths = make_plots(a, other=b)
    over = [p for p in paths if p.parent.name == f"vs-{b.name}"]
    assert [p.name for p in over] == list(NAMES)
    for p in over:
        assert png_size(p) == png_size(a / "plots" / p.name)
        # the second run's curves are drawn: the overlaid figure is not the single one
        assert p.read_bytes() != (a / "plots" / p.name).read_bytes()


def test_cli_plot(runs, tmp_path):
    a, b = runs
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "plot", str(a), str(b), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == sorted(NAMES)
    bad = subprocess.run([sys.executable, "-m", "launcher.cli", "plot", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr
