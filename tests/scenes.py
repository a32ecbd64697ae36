"""Small scene builders shared by the tests (importable module, not a test file)."""

import os

from pathlib import Path

import numpy as np

import meshfree
from meshfree.scene.expressions import Expression

ROOT = Path(__file__).resolve().parent.parent
LINEAR_2D = ["1e-3*x+2e-3*y", "-1e-3*x+5e-4*y"]
LINEAR_3D = ["1e-3*x+2e-3*y-1e-3*z", "-1e-3*x+5e-4*y+2e-3*z", "3e-4*x-1e-3*y+1e-3*z"]


def patch_scene(dim, method="lagrange", spacing=0.25, jitter=0.0, quadrature=None, material=None, **efgm):
    """Linear displacement prescribed on the whole boundary of [0,2]x[0,1] or the unit cube."""
    if dim == 2:
        geo = {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]}
        names, value = ["left", "right", "bottom", "top"], LINEAR_2D
    else:
        geo = {"kind": "box", "origin": [0.0, 0.0, 0.0], "size": [1.0, 1.0, 1.0]}
        names, value = ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"], LINEAR_3D
    cons = []
    for b in names:
        c = {"boundary": b, "value": value, "method": method}
        if method == "penalty":
            c["alpha_factor"] = 1e6
        cons.append(c)
    return meshfree.Scene.from_dict({
        "name": "patch", "dim": dim, "geometry": geo,
        "materials": [material or {"model": "isotropic", "E": 1.0, "nu": 0.3}],
        "constraints": cons,
        "discretization": {"spacing": spacing, "jitter": jitter,
                           "efgm": dict(efgm, quadrature=quadrature or {})}})


def linear_field(points, dim):
    return np.stack([Expression(v)(points) for v in (LINEAR_2D if dim == 2 else LINEAR_3D)], 1)


def cantilever(**overrides):
    scene = meshfree.Scene.from_toml(ROOT / "examples" / "cantilever.toml")
    return scene.with_overrides(**overrides)


def with_constraint_method(scene, method, **extra):
    raw = dict(scene.raw)
    raw["constraints"] = [dict({k: v for k, v in c.items() if k not in ("alpha", "alpha_factor", "beta")},
                               method=method, **extra) for c in scene.raw["constraints"]]
    return meshfree.Scene.from_dict(raw, source=scene.source)


def optional_fem():
    """The fem_reference package, or None when dolfinx is missing (in CI, CI=true, it must be installed)."""
    try:
        import fem_reference
    except ImportError:
        if os.environ.get("CI") == "true":
            raise
        return None
    return fem_reference
