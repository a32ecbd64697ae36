"""Verification problems with exact solutions, as scenes for both backends.

Each problem builder returns a :class:`Problem`: ``scene(h)`` for a target spacing, the exact
displacement ``u(points)`` and Voigt strain ``strain(points)``, the material matrix ``c`` and an
error quadrature ``quadrature(scene)`` -> (points, weights) independent of the discretisation.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import meshfree
from meshfree import exact
from meshfree.geometry import Annulus, Box, SphericalShell

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Problem:
    name: str
    dim: int
    scene: Callable
    u: Callable
    strain: Callable
    c: np.ndarray
    quadrature: Callable


def _component(f, k):
    return lambda p, t=0.0: f(p)[:, k]


def cantilever(cfg):
    base = meshfree.Scene.from_toml(REPO / "examples" / "cantilever.toml")
    c = base.materials["all"].stiffness(None)
    S = np.linalg.inv(c)
    u, stress = exact.timoshenko_cantilever()
    pts, w = Box([0.0, -6.0], [48.0, 12.0]).conforming_quadrature(0.5, 5)
    return Problem("cantilever", 2, lambda h: base.with_overrides(spacing=h), u,
                   lambda p: stress(p) @ S.T, c, lambda scene: (pts, w))


def kirsch_geo(h, a, L, cache):
    """A .geo file of the quarter plate with a hole, physical groups bottom/right/top/left/hole."""
    path = Path(cache) / f"kirsch_a{a:g}_L{L:g}_h{h:.6g}.geo"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        text = f"""// quarter plate [0, {L}]^2 minus the disk r < {a}, mesh size {h}
h = {h!r};
Point(1) = {{{a}, 0, 0, h}};
Point(2) = {{{L}, 0, 0, h}};
Point(3) = {{{L}, {L}, 0, h}};
Point(4) = {{0, {L}, 0, h}};
Point(5) = {{0, {a}, 0, h}};
Point(6) = {{0, 0, 0, h}};
Line(1) = {{1, 2}};
Line(2) = {{2, 3}};
Line(3) = {{3, 4}};
Line(4) = {{4, 5}};
Circle(5) = {{5, 6, 1}};
Curve Loop(1) = {{1, 2, 3, 4, 5}};
Plane Surface(1) = {{1}};
Physical Curve("bottom") = {{1}};
Physical Curve("right") = {{2}};
Physical Curve("top") = {{3}};
Physical Curve("left") = {{4}};
Physical Curve("hole") = {{5}};
Physical Surface("plate") = {{1}};
"""
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def kirsch(cfg, cache):
    p = cfg["problems"]["kirsch"]
    u, stress = exact.kirsch_plate(p["sigma0"], p["a"], p["E"], p["nu"], "strain")
    c = meshfree.materials.reduce_2d(meshfree.materials.isotropic_3d(p["E"], p["nu"]), "strain")
    S = np.linalg.inv(c)

    def traction(normal):
        def t(pts, time=0.0):
            s = stress(pts)
            sx = np.stack([s[:, 0], s[:, 2]], 1)
            sy = np.stack([s[:, 2], s[:, 1]], 1)
            return sx * normal[0] + sy * normal[1]
        return [lambda q, time=0.0, k=k: t(q)[:, k] for k in range(2)]

    def scene(h):
        return meshfree.Scene.from_dict({
            "name": "kirsch", "dim": 2, "plane": "strain",
            "geometry": {"kind": "gmsh", "file": str(kirsch_geo(h, p["a"], p["L"], cache))},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "traction", "boundary": "right", "value": traction((1.0, 0.0))},
                      {"kind": "traction", "boundary": "top", "value": traction((0.0, 1.0))}],
            "constraints": [{"boundary": "left", "components": [0]}, {"boundary": "bottom", "components": [1]}],
            "discretization": {"spacing": h}})

    def quadrature(sc):
        return sc.domain.cell_quadrature(5)

    return Problem("kirsch", 2, scene, u, lambda q: stress(q) @ S.T, c, quadrature)


def annulus(cfg):
    p = cfg["problems"]["annulus"]
    u, strain = exact.lame_cylinder(p["p"], p["ri"], p["ro"], p["E"], p["nu"])
    c = meshfree.materials.reduce_2d(meshfree.materials.isotropic_3d(p["E"], p["nu"]), "strain")
    pts, w = Annulus([0.0, 0.0], p["ri"], p["ro"]).conforming_quadrature(0.05, 5)

    def scene(h):
        return meshfree.Scene.from_dict({
            "name": "annulus", "dim": 2, "plane": "strain",
            "geometry": {"kind": "annulus", "center": [0.0, 0.0], "inner_radius": p["ri"], "outer_radius": p["ro"]},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "pressure", "boundary": "inner", "value": p["p"]}],
            "constraints": [{"boundary": "outer", "value": [_component(u, 0), _component(u, 1)]}],
            "discretization": {"spacing": h, "efgm": {"quadrature": {"scheme": "conforming"}}}})

    return Problem("annulus", 2, scene, u, strain, c, lambda sc: (pts, w))


def sphere(cfg):
    p = cfg["problems"]["sphere"]
    u, strain = exact.lame_sphere(p["p"], p["ri"], p["ro"], p["E"], p["nu"])
    c = meshfree.materials.isotropic_3d(p["E"], p["nu"])
    pts, w = SphericalShell([0.0, 0.0, 0.0], p["ri"], p["ro"]).conforming_quadrature(0.2, 3)

    def scene(h):
        return meshfree.Scene.from_dict({
            "name": "sphere", "dim": 3,
            "geometry": {"kind": "spherical_shell", "center": [0.0, 0.0, 0.0], "inner_radius": p["ri"],
                         "outer_radius": p["ro"]},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "pressure", "boundary": "inner", "value": p["p"]}],
            "constraints": [{"boundary": "outer", "value": [_component(u, k) for k in range(3)]}],
            "discretization": {"spacing": h, "efgm": {"quadrature": {"scheme": "conforming", "order": 3}}}})

    return Problem("sphere", 3, scene, u, strain, c, lambda sc: (pts, w))


def build(name, cfg, cache):
    if name == "cantilever":
        return cantilever(cfg)
    if name == "kirsch":
        return kirsch(cfg, cache)
    if name == "annulus":
        return annulus(cfg)
    return sphere(cfg)
