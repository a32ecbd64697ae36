"""Solves outside the range the extremes study measured trustworthy carry a warning (not an error)."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenes import cantilever, optional_fem

import meshfree
from meshfree.trust import LOCKING_NU, locking_warnings

ROOT = Path(__file__).resolve().parent.parent

fem_reference = optional_fem()


def test_locking_limits_are_the_ranges_the_extremes_study_measured():
    with open(ROOT / "results" / "extremes" / "ranges.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["sweep"] == "poisson"]
    measured = {r["method"]: float(r["range_hi"]) for r in rows}
    assert measured == LOCKING_NU
    from meshfree.trust import LOCKING_TOLERANCE
    assert all(r["tolerance"] == f"|energy_error - reference| <= {LOCKING_TOLERANCE:g}" for r in rows)
    assert all(r["condition"] == "plane strain" and r["knob"] == "nu" for r in rows)


def _scene(nu, plane="strain", **overrides):
    raw = dict(cantilever(spacing=4.0, **overrides).raw)
    raw["plane"] = plane
    raw["materials"] = [dict(raw["materials"][0], nu=nu)]
    return meshfree.Scene.from_dict(raw)


@pytest.mark.parametrize("nu,plane,basis,expected", [
    (0.3, "strain", "linear", 0), (0.4, "strain", "linear", 0), (0.45, "strain", "linear", 1),
    (0.49999999, "strain", "linear", 1), (0.49999999, "stress", "linear", 0),
    (0.49, "strain", "quadratic", 0), (0.4999, "strain", "quadratic", 0), (0.49999, "strain", "quadratic", 1)])
def test_efgm_warns_above_its_locking_limit(nu, plane, basis, expected):
    scene = _scene(nu, plane, basis=basis, dilation=3.0)
    warnings = locking_warnings(scene, "efgm")
    assert len(warnings) == expected
    if expected:
        assert f"nu = {nu:.10g}" in warnings[0] and f"efgm_{basis}" in warnings[0] and "\n" not in warnings[0]


def test_the_warning_reaches_the_result_and_the_answer_is_still_returned():
    result = meshfree.solve(_scene(0.49999999))
    assert len(result.stats["warnings"]) == 1 and "volumetric locking" in result.stats["warnings"][0]
    assert np.all(np.isfinite(result.U))
    assert meshfree.solve(_scene(0.3)).stats["warnings"] == []


@pytest.mark.skipif(fem_reference is None, reason="dolfinx is not installed")
@pytest.mark.parametrize("degree,nu,expected", [(1, 0.3, 0), (1, 0.35, 1), (2, 0.499, 0), (2, 0.4999, 1)])
def test_fem_warns_above_its_locking_limit(degree, nu, expected):
    result = fem_reference.solve(_scene(nu, degree=degree))
    assert len(result.stats["warnings"]) == expected
    if expected:
        assert f"fem_p{degree}" in result.stats["warnings"][0]


def test_the_cli_prints_the_warning_and_exits_0(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", "solve", "examples/cantilever.toml", "--out", str(out),
                        "--set", "spacing=4.0", "--set", "plane=strain", "--set", "materials.0.nu=0.49999999"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: nu = 0.49999999 lies above 0.4,"), p.stderr
    assert (out / "summary.json").is_file()
