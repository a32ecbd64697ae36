"""The extremes study's scenes: the Timoshenko cantilever (constraint method, plane, Poisson ratio, scale,
offset, node set) and the linear patch test, their exact solutions, and the graded and holed node sets."""

import re
import tomllib

import numpy as np

import meshfree
from meshfree.exact import timoshenko_cantilever
from studies.extremes.common import CANTILEVER, SOURCE


def _shift(expr):
    """Expression in local coordinates -> the same expression in translated coordinates."""
    return re.sub(r"\by\b", "(y-y0)", re.sub(r"\bx\b", "(x-x0)", expr))


def cantilever_scene(spacing, *, method="penalty", constraint=None, plane="stress", nu=None, scale=1.0,
                     offset=0.0, nodes=None, jitter=0.0, seed=0, efgm=None, fem=None):
    """The cantilever of examples/cantilever.toml with a chosen constraint method, plane, Poisson ratio,
    length scale and translation (offset added to both coordinates) and discretisation.

    The exact clamp displacement of the file is kept verbatim at scale 1 / offset 0; otherwise the
    constants L, D, I are scaled and x, y replaced by x - x0, y - y0 in every expression. In plane strain
    the constants E, nu of the expressions become E / (1 - nu^2), nu / (1 - nu) (the exact solution's
    plane-strain form); the material keeps the true E, nu."""
    raw = tomllib.loads(CANTILEVER.read_text())
    mat = dict(raw["materials"][0])
    if nu is not None:
        mat["nu"] = nu
    E, nu = mat["E"], mat["nu"]
    raw["plane"] = plane
    consts = dict(raw["constants"])
    if plane == "strain":
        consts.update(E=E / (1 - nu ** 2), nu=nu / (1 - nu))
    else:
        consts.update(E=E, nu=nu)
    raw["materials"] = [mat]
    cons = raw["constraints"][0]
    value = list(cons["value"])
    if scale != 1.0 or offset != 0.0:
        D = consts["D"] * scale
        consts.update(L=consts["L"] * scale, D=D, I=D ** 3 / 12.0, x0=float(offset), y0=float(offset))
        g = raw["geometry"]
        raw["geometry"] = dict(g, origin=[o * scale + offset for o in g["origin"]], size=[s * scale for s in g["size"]])
        raw["loads"] = [dict(ld, value=[_shift(v) for v in ld["value"]]) for ld in raw["loads"]]
        value = [_shift(v) for v in value]
    raw["constants"] = consts
    raw["constraints"] = [dict({"boundary": cons["boundary"], "value": value, "method": method}, **(constraint or {}))]
    disc = {"spacing": spacing * scale, "efgm": dict(raw["discretization"].get("efgm", {}), **(efgm or {})),
            "fem": dict(fem or {})}
    if nodes is not None:
        disc["nodes"] = nodes
    if jitter:
        disc.update(jitter=float(jitter), seed=int(seed))
    raw["discretization"] = disc
    return meshfree.Scene.from_dict(raw, source=SOURCE)


def cantilever_exact(scene, scale=1.0, offset=0.0):
    """(u, strain_voigt) exact callables of a cantilever scene (translated and scaled)."""
    mat = scene.raw["materials"][0]
    u0, stress0 = timoshenko_cantilever(P=scene.constants["P"], E=float(mat["E"]), nu=float(mat["nu"]),
                                        L=48.0 * scale, D=12.0 * scale, plane=scene.plane)
    X0 = np.array([offset, offset], dtype=float)
    S = np.linalg.inv(scene.materials["all"].stiffness(None))
    return (lambda p: u0(np.asarray(p) - X0)), (lambda p: stress0(np.asarray(p) - X0) @ S.T)


PATCH_GRADIENT = np.array([[1e-3, 2e-3], [-1e-3, 5e-4]])        # tests/scenes.py LINEAR_2D, about (x0, y0)


def patch_scene(spacing, method, scale=1.0, offset=0.0):
    """Linear displacement prescribed on the whole boundary of [0, 2] x [0, 1] (x scale, + offset), the
    scaled and translated form of tests/scenes.py ``patch_scene`` / ``linear_field``."""
    g = PATCH_GRADIENT
    value = [f"{g[0, 0]:.17g}*(x-x0)+{g[0, 1]:.17g}*(y-y0)", f"{g[1, 0]:.17g}*(x-x0)+{g[1, 1]:.17g}*(y-y0)"]
    cons = [{"boundary": b, "value": value, "method": method} for b in ("left", "right", "bottom", "top")]
    return meshfree.Scene.from_dict({
        "name": "patch", "dim": 2, "constants": {"x0": float(offset), "y0": float(offset)},
        "geometry": {"kind": "rectangle", "origin": [float(offset), float(offset)], "size": [2.0 * scale, 1.0 * scale]},
        "materials": [{"model": "isotropic", "E": 1.0, "nu": 0.3}], "constraints": cons,
        "discretization": {"spacing": spacing * scale}})


def patch_exact(offset):
    g = PATCH_GRADIENT
    X0 = np.array([offset, offset], dtype=float)
    eps = np.array([g[0, 0], g[1, 1], g[0, 1] + g[1, 0]])
    return (lambda p: (np.asarray(p) - X0) @ g.T), (lambda p: np.tile(eps, (len(p), 1)))


def graded_nodes(g, nx=25, ny=7, L=48.0, D=12.0):
    """25 x 7 nodes with x = L s^g (clustered towards the clamp for g > 1), y uniform."""
    x = L * np.linspace(0.0, 1.0, nx) ** g
    X, Y = np.meshgrid(x, np.linspace(-D / 2, D / 2, ny), indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


def holed_nodes(spacing, center, radius):
    """The regular h-grid of the cantilever without the nodes strictly inside a disk."""
    grid = cantilever_scene(spacing).node_positions()
    return grid[np.hypot(grid[:, 0] - center[0], grid[:, 1] - center[1]) >= radius] if radius > 0 else grid
