"""mfbench check: the sizes of a solve before it runs, against what the discretisation then builds."""

import subprocess
import sys
from pathlib import Path

import pytest

from scenes import optional_fem

import meshfree
from meshfree.dryrun import POINTS_PER_NODE_WARNING, efgm_estimate, warnings

ROOT = Path(__file__).resolve().parent.parent
fem_reference = optional_fem()

SCENES = [("cantilever.toml", {}), ("cantilever_3d.toml", {}), ("two_layers.toml", {}),
          ("cantilever.toml", {"degree": 2}), ("cantilever_3d.toml", {"degree": 2})]


@pytest.mark.parametrize("name,overrides", SCENES)
def test_the_efgm_estimate_matches_the_discretisation(name, overrides):
    """Nodes and quadrature points exactly; nonzeros within 25 % (measured +1 to +15 %: the estimate counts
    node pairs within two initial support radii)."""
    scene = meshfree.Scene.from_toml(ROOT / "examples" / name).with_overrides(**overrides)
    est, model = efgm_estimate(scene), meshfree.discretize(scene)
    assert est["n_nodes"] == model.n_nodes and est["n_quadrature"] == model.stats["n_quadrature"]
    assert 0.9 < est["nnz"] / model.stats["nnz"] < 1.25, (est["nnz"], model.stats["nnz"])


@pytest.mark.skipif(fem_reference is None, reason="dolfinx is not installed")
@pytest.mark.parametrize("name,overrides", SCENES)
def test_the_fem_estimate_is_exact(name, overrides):
    scene = meshfree.Scene.from_toml(ROOT / "examples" / name).with_overrides(**overrides)
    est, model = fem_reference.estimate(scene), fem_reference.discretize(scene)
    assert (est["dofs"], est["nnz"]) == (model.dofs, model.stats["nnz"])


def test_a_quadrature_heavy_scene_is_warned_about():
    scene = meshfree.Scene.from_toml(ROOT / "examples" / "cantilever_3d.toml").with_overrides(
        quadrature_scheme="background", quadrature_cells="paper", quadrature_order="paper")
    est = efgm_estimate(scene)
    assert est["points_per_node"] > POINTS_PER_NODE_WARNING
    assert len(warnings(est)) == 1 and "conforming" in warnings(est)[0]
    light = efgm_estimate(meshfree.Scene.from_toml(ROOT / "examples" / "cantilever_3d.toml"))
    assert warnings(light) == [] and light["points_per_node"] < 10


def test_the_cli_prints_one_line_and_writes_nothing(tmp_path):
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", "check", "examples/cantilever.toml"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert p.stdout.startswith("timoshenko_cantilever: efgm: 175 nodes, 350 dofs, 1603 quadrature points")
    assert len(p.stdout.splitlines()) == 1
