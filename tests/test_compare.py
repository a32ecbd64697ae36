"""mfbench compare: the speed-accuracy trade on the user's own scene, the same pipeline for every backend."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import meshfree
from meshfree.compare import compare, parse_backend
from meshfree.errors import SceneError

ROOT = Path(__file__).resolve().parent.parent
CANTILEVER = ROOT / "examples" / "cantilever.toml"
try:
    import fem_reference  # noqa: F401
    HAVE_FEM = True
except ImportError:                                      # pragma: no cover - dolfinx missing
    if os.environ.get("CI") == "true":
        raise
    HAVE_FEM = False
needs_fem = pytest.mark.skipif(not HAVE_FEM, reason="dolfinx is not installed")


@needs_fem
def test_errors_against_the_exact_solution_converge_at_the_expected_rates():
    """Against the scene's [exact] displacement at 2000 fixed points: P1's displacement error falls as h^2
    and its strain error as h (fitted over 3 levels); EFGM is below P1 at every level (measured 1.2e-4,
    3.8e-5, 2.9e-5 against 8.4e-2, 2.3e-2, 5.7e-3 at h = 2, 1, 0.5)."""
    scene = meshfree.Scene.from_toml(CANTILEVER)
    rows = compare(scene, ["efgm", "fem:1"], levels=3)
    assert [(r["backend"], r["level"]) for r in rows] == [("efgm", 0), ("efgm", 1), ("efgm", 2),
                                                          ("fem:1", 0), ("fem:1", 1), ("fem:1", 2)]
    assert {r["reference"] for r in rows} == {"exact"}
    p1 = [r for r in rows if r["backend"] == "fem:1"]
    h = np.log([r["spacing"] for r in p1])
    rate_u = np.polyfit(h, np.log([r["displacement_error"] for r in p1]), 1)[0]
    rate_e = np.polyfit(h, np.log([r["strain_error"] for r in p1]), 1)[0]
    assert 1.7 < rate_u < 2.3 and 0.8 < rate_e < 1.3, (rate_u, rate_e)
    assert p1[-1]["displacement_error"] < 1e-2
    efgm = [r for r in rows if r["backend"] == "efgm"]
    assert all(e["displacement_error"] < f["displacement_error"] for e, f in zip(efgm, p1))
    assert all(r["seconds"] > 0 and r["peak_mb"] > 0 and r["dofs"] == 2 * r["n_nodes"] for r in rows)


@needs_fem
def test_without_an_exact_solution_the_reference_is_a_finer_p2_solve():
    raw = meshfree.Scene.read_toml(CANTILEVER)
    raw.pop("exact")
    rows = compare(meshfree.Scene.from_dict(raw, source=str(CANTILEVER)), ["efgm"], levels=1)
    assert rows[0]["reference"] == "fem:2 at spacing 1"
    assert 1e-5 < rows[0]["displacement_error"] < 1e-3


@pytest.mark.parametrize("text,parsed", [("efgm", ("efgm", None)), ("fem", ("fem", 1)), ("fem:2", ("fem", 2))])
def test_backend_names(text, parsed):
    assert parse_backend(text) == parsed


@pytest.mark.parametrize("text", ["fem:3", "efgm:1", "dolfinx", ""])
def test_unknown_backends_are_refused(text):
    with pytest.raises(SceneError, match="unknown backend"):
        parse_backend(text)


def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "meshfree.cli", "compare", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


@needs_fem
def test_the_cli_writes_the_table_and_the_figure(tmp_path):
    out = tmp_path / "cmp"
    p = _cli(CANTILEVER, "--out", out, "--levels", "2", "--set", "spacing=4.0")
    assert p.returncode == 0, p.stderr
    with open(out / "compare.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["backend"] for r in rows] == ["efgm", "efgm", "fem:1", "fem:1"]
    assert [float(r["spacing"]) for r in rows] == [4.0, 2.0, 4.0, 2.0]
    assert (out / "compare.png").stat().st_size > 10_000 and (out / "compare.json").is_file()
    assert "error against exact" in p.stdout and p.stdout.count("dofs=") == 4


def test_a_gmsh_file_scene_is_refused_in_one_line(tmp_path):
    p = _cli(ROOT / "examples" / "two_layers.toml", "--out", tmp_path / "cmp")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "[geometry.kind]" in p.stderr and "mesh size is set in its file" in p.stderr
    assert not (tmp_path / "cmp").exists()


def test_the_lv_phantom_is_refused_in_one_line(tmp_path):
    p = _cli(ROOT / "examples" / "lv_phantom.toml", "--out", tmp_path / "cmp")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "[geometry.kind]" in p.stderr and "geometry.mesh_size" in p.stderr
    assert not (tmp_path / "cmp").exists()
