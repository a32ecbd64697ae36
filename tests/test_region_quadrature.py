"""EFGM volume quadrature is exact per region whenever regions carry their own materials.

Before, cells were cut at the region boxes only with interface coupling on: a cell straddling two
materials integrated both with one Gauss rule, and Gauss points on the interface all took the first region
(on the Kalman plate 0.531 of the area went to the left half instead of 0.510, and 1'M1 of a two-density
plate was 2 % off). Now each region's measure is integrated to round-off, with and without coupling, on
and off the node columns, for every cell scheme, and the mass matrix's total is sum(rho_r |Omega_r|) dim.
"""

import os
from pathlib import Path

import numpy as np
import pytest

import meshfree
from meshfree.efgm import domain_quadrature

ROOT = Path(__file__).resolve().parent.parent
RHO = {"left": 1.0, "all": 3.0}


def two_density_scene(dim, split, h, cells="paper", scheme="background", interface="none"):
    """[0, 2] x [0, 1] (or [0, 2] x [0, 1] x [0, 0.5]) with a box region "left" below x = split."""
    if dim == 2:
        geo = {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]}
        box, fixed = [[0.0, split], [0.0, 1.0]], "left"
    else:
        geo = {"kind": "box", "origin": [0.0, 0.0, 0.0], "size": [2.0, 1.0, 0.5]}
        box, fixed = [[0.0, split], [0.0, 1.0], [0.0, 0.5]], "xmin"
    return meshfree.Scene.from_dict({
        "name": "two_densities", "dim": dim, "geometry": geo,
        "regions": [{"name": "left", "box": box}],
        "materials": [{"region": "left", "model": "isotropic", "E": 1.0, "nu": 0.3, "density": RHO["left"]},
                      {"model": "isotropic", "E": 10.0, "nu": 0.3, "density": RHO["all"]}],
        "constraints": [{"boundary": fixed}],
        "dynamics": {"rayleigh": [0.0, 0.0]},
        "discretization": {"spacing": h, "efgm": {"visibility": interface != "none", "interface": interface,
                                                  "quadrature": {"cells": cells, "scheme": scheme}}}})


def _measures(scene):
    q, w = domain_quadrature(scene, scene.node_positions())
    labels = scene.region_index(q)
    return q, w, np.bincount(labels, weights=w, minlength=len(scene.region_names))


# (dim, split, h): the interface on a node column (split a multiple of h) and between columns
LAYOUTS = [(2, 1.0, 0.25), (2, 0.9, 0.25), (2, 1.02, 0.2), (3, 1.0, 0.25), (3, 0.9, 0.25)]
SCHEMES = [("paper", "background"), ("paper_literal", "background"), (5, "background"), ("paper", "conforming")]


@pytest.mark.parametrize("dim,split,h", LAYOUTS)
@pytest.mark.parametrize("cells,scheme", SCHEMES, ids=["paper", "paper_literal", "cells5", "conforming"])
def test_each_region_is_integrated_exactly_and_no_point_lies_on_the_interface(dim, split, h, cells, scheme):
    scene = two_density_scene(dim, split, h, cells, scheme)
    q, w, measure = _measures(scene)
    depth = 1.0 if dim == 2 else 0.5
    np.testing.assert_allclose(measure, [split * depth, (2.0 - split) * depth], rtol=1e-12)
    assert np.min(np.abs(q[:, 0] - split)) > 1e-9


@pytest.mark.parametrize("dim,split,h", LAYOUTS)
def test_mass_matrix_total_is_the_mass_times_dim(dim, split, h):
    model = meshfree.discretize(two_density_scene(dim, split, h))
    depth = 1.0 if dim == 2 else 0.5
    mass = (RHO["left"] * split + RHO["all"] * (2.0 - split)) * depth
    one = np.ones(model.M.shape[0])
    assert one @ (model.M @ one) == pytest.approx(mass * dim, rel=1e-12)


def test_coupled_interfaces_still_integrate_exactly():
    scene = two_density_scene(2, 0.9, 0.25, interface="nitsche")
    _, _, measure = _measures(scene)
    np.testing.assert_allclose(measure, [0.9, 1.1], rtol=1e-12)


def test_one_material_keeps_the_uncut_cells():
    """Without regions (one material) nothing is cut: the paper's cells, as before."""
    raw = two_density_scene(2, 0.9, 0.25).raw
    one = {k: v for k, v in raw.items() if k != "regions"}
    one["materials"] = [raw["materials"][1]]
    scene = meshfree.Scene.from_dict(one)
    q, w = domain_quadrature(scene, scene.node_positions())
    from meshfree.efgm.quadrature import background_cells
    q0, w0 = background_cells(scene.domain, scene.node_positions(), "paper", "paper")
    np.testing.assert_array_equal(q, q0)
    assert w.sum() == pytest.approx(2.0, rel=1e-12)


@pytest.mark.skipif(os.environ.get("CI", "").lower() != "true" and not __import__("importlib").util.find_spec("gmsh"),
                    reason="gmsh is not installed")
def test_gmsh_regions_are_integrated_exactly():
    scene = meshfree.Scene.from_toml(ROOT / "examples" / "two_layers.toml")
    _, _, measure = _measures(scene)
    np.testing.assert_allclose(measure, [1.0, 1.0, 0.0], rtol=1e-12, atol=0)   # soft, stiff, all
