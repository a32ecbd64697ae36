"""Verification problems with exact solutions, as scenes for both backends.

Each problem builder returns a :class:`Problem`: ``raw(h)``, the scene's tables for a target spacing
(a dict for :meth:`meshfree.Scene.from_dict`, so that a study applies its overrides before the one
scene construction it times), ``scene(h, **overrides)`` built from them, the exact displacement
``u(points)`` and Voigt strain ``strain(points)``, the material matrix ``c`` (one matrix, or a callable
``c(points)`` for piecewise materials) and an error quadrature ``quadrature(scene)`` -> (points,
weights) independent of the discretisation.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import meshfree
from meshfree import exact
from meshfree.scene.geometry import Annulus, Box, SphericalShell, divisions
from meshfree.scene.quadrature import tensor_rule
from meshfree.scene import apply_overrides
from studies.output import REPO, atomic_write_text


@dataclass
class Problem:
    name: str
    dim: int
    raw: Callable
    u: Callable
    strain: Callable
    c: np.ndarray | Callable
    quadrature: Callable
    source: str | None = None

    def scene(self, h, **overrides):
        """The scene at spacing ``h`` with ``overrides`` (shortcuts or dotted paths), constructed once:
        for a gmsh file that construction is the meshing."""
        raw = apply_overrides(self.raw(h), overrides, self.source) if overrides else self.raw(h)
        return meshfree.Scene.from_dict(raw, source=self.source)


def _component(f, k):
    return lambda p, t=0.0: f(p)[:, k]


def cantilever(cfg):
    base = meshfree.Scene.from_toml(REPO / "examples" / "cantilever.toml")
    c = base.materials["all"].stiffness(None)
    S = np.linalg.inv(c)
    u, stress = exact.timoshenko_cantilever()
    pts, w = Box([0.0, -6.0], [48.0, 12.0]).conforming_quadrature(0.5, 5)
    return Problem("cantilever", 2, lambda h: apply_overrides(base.raw, {"spacing": h}, base.source), u,
                   lambda p: stress(p) @ S.T, c, lambda scene: (pts, w), base.source)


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
        atomic_write_text(path, text)
    return path


def kirsch(cfg, cache):
    p = cfg["problems"]["kirsch"]
    u, stress = exact.kirsch_plate(p["sigma0"], p["a"], p["E"], p["nu"], "strain")
    c = meshfree.scene.materials.reduce_2d(meshfree.scene.materials.isotropic_3d(p["E"], p["nu"]), "strain")
    S = np.linalg.inv(c)

    def traction(normal):
        def t(pts, time=0.0):
            s = stress(pts)
            sx = np.stack([s[:, 0], s[:, 2]], 1)
            sy = np.stack([s[:, 2], s[:, 1]], 1)
            return sx * normal[0] + sy * normal[1]
        return [lambda q, time=0.0, k=k: t(q)[:, k] for k in range(2)]

    def raw(h):
        return {
            "name": "kirsch", "dim": 2, "plane": "strain",
            "geometry": {"kind": "gmsh", "file": str(kirsch_geo(h, p["a"], p["L"], cache))},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "traction", "boundary": "right", "value": traction((1.0, 0.0))},
                      {"kind": "traction", "boundary": "top", "value": traction((0.0, 1.0))}],
            "constraints": [{"boundary": "left", "components": [0]}, {"boundary": "bottom", "components": [1]}],
            "discretization": {"spacing": h}}

    def quadrature(sc):
        return sc.domain.cell_quadrature(5)

    return Problem("kirsch", 2, raw, u, lambda q: stress(q) @ S.T, c, quadrature)


def annulus(cfg):
    p = cfg["problems"]["annulus"]
    u, strain = exact.lame_cylinder(p["p"], p["ri"], p["ro"], p["E"], p["nu"])
    c = meshfree.scene.materials.reduce_2d(meshfree.scene.materials.isotropic_3d(p["E"], p["nu"]), "strain")
    pts, w = Annulus([0.0, 0.0], p["ri"], p["ro"]).conforming_quadrature(0.05, 5)

    def raw(h):
        return {
            "name": "annulus", "dim": 2, "plane": "strain",
            "geometry": {"kind": "annulus", "center": [0.0, 0.0], "inner_radius": p["ri"], "outer_radius": p["ro"]},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "pressure", "boundary": "inner", "value": p["p"]}],
            "constraints": [{"boundary": "outer", "value": [_component(u, 0), _component(u, 1)]}],
            "discretization": {"spacing": h, "efgm": {"quadrature": {"scheme": "conforming"}}}}

    return Problem("annulus", 2, raw, u, strain, c, lambda sc: (pts, w))


def bimaterial_geo(h, a, b, cache):
    """A .geo file of the quarter disc r < b (x, y >= 0) with the quarter inclusion r < a as its own
    surface (the interface r = a is a mesh curve, so every mesh conforms to it); physical curves
    bottom (y = 0), left (x = 0), outer (r = b); physical surfaces inclusion and matrix."""
    path = Path(cache) / f"bimaterial_a{a:g}_b{b:g}_h{h:.6g}.geo"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        text = f"""// quarter disc r < {b}, x, y >= 0, with the inclusion r < {a}, mesh size {h}
h = {h!r};
Point(1) = {{0, 0, 0, h}};
Point(2) = {{{a}, 0, 0, h}};
Point(3) = {{{b}, 0, 0, h}};
Point(4) = {{0, {b}, 0, h}};
Point(5) = {{0, {a}, 0, h}};
Line(1) = {{1, 2}};
Line(2) = {{2, 3}};
Circle(3) = {{3, 1, 4}};
Line(4) = {{4, 5}};
Line(5) = {{5, 1}};
Circle(6) = {{2, 1, 5}};
Curve Loop(1) = {{1, 6, 5}};
Plane Surface(1) = {{1}};
Curve Loop(2) = {{2, 3, 4, -6}};
Plane Surface(2) = {{2}};
Physical Curve("bottom") = {{1, 2}};
Physical Curve("left") = {{4, 5}};
Physical Curve("outer") = {{3}};
Physical Surface("inclusion") = {{1}};
Physical Surface("matrix") = {{2}};
"""
        atomic_write_text(path, text)
    return path


def quarter_disc_quadrature(a, b, h, order):
    """Polar Gauss rule on the exact quarter disc r < b, x, y >= 0, with cells split at r = a (the
    exact strain jumps there): (points, weights), independent of any mesh."""
    ref, rw = tensor_rule(order, 2)
    pts, wts = [], []
    for r0, r1 in ((0.0, a), (a, b)):
        nr = divisions(r1 - r0, h)
        nt = max(4, divisions(0.5 * np.pi * r1, h))
        ir, it = np.meshgrid(np.arange(nr), np.arange(nt), indexing="ij")
        dr, dt = (r1 - r0) / nr, 0.5 * np.pi / nt
        r = (r0 + (ir.ravel()[:, None] + ref[None, :, 0]) * dr).ravel()
        t = ((it.ravel()[:, None] + ref[None, :, 1]) * dt).ravel()
        pts.append(r[:, None] * np.stack([np.cos(t), np.sin(t)], 1))
        wts.append(np.tile(rw, nr * nt) * dr * dt * r)
    return np.concatenate(pts), np.concatenate(wts)


def bimaterial(cfg, cache, p=None, name="bimaterial"):
    """Plane-strain bimaterial disc (weak discontinuity at r = a), quarter with symmetry conditions:
    u_y = 0 on y = 0, u_x = 0 on x = 0, the exact u on r = b. Materials by gmsh region; both backends
    run on the same conforming gmsh mesh (EFGM: its vertices as nodes, its cells for quadrature,
    default settings, no visibility criterion).

    The error is integrated on the cells of the scene's mesh (order 5), and at each of those points
    the exact solution's formula and material are those of the mesh region holding it (the
    materials the backends use). The mesh interface is a polygon inscribed in r = a: judged by
    radius, the thin slivers between the chords and the circle (matrix cells, inclusion in the
    exact problem, strain jump of O(1)) would add an O(h) geometric error that dominates P1 and
    that no fixed quadrature resolves. Each formula extends smoothly past r = a, and the extension
    jumps by only O(h^2) across the chords. Off the stored quadrature points, e.g.
    ``u(points)`` elsewhere, the formula is chosen by radius. Measured at h = 0.2, 0.1, 0.05 (relative
    energy error, by mesh region / by radius with an order-12 rule on the cells): FEM P1 0.041 / 0.146,
    0.020 / 0.075, 0.010 / 0.041; EFGM 0.178 / 0.180, 0.128 / 0.129, 0.091 / 0.091.

    ``p``: the disc's parameters (a, b, E1, nu1, E2, nu2, delta), default ``cfg["problems"]["bimaterial"]``;
    the trade-off study calibrates the interface stabilisation on another disc (``[calibration]``)."""
    p = cfg["problems"]["bimaterial"] if p is None else p
    a, b = p["a"], p["b"]
    u, strain, stiffness = exact.bimaterial_disc(a, b, p["E1"], p["nu1"], p["E2"], p["nu2"], p["delta"])
    last = {}

    def quadrature(sc):
        pts, w = sc.domain.cell_quadrature(5)
        labels = sc.region_index(pts)                       # 0 inclusion, 1 matrix (scene.region_names)
        last.update(points=pts, phase=labels)
        return pts, w

    def phase(q):
        return last["phase"] if q is last.get("points") else None

    def raw(h):
        return {
            "name": name, "dim": 2, "plane": "strain",
            "geometry": {"kind": "gmsh", "file": str(bimaterial_geo(h, a, b, cache))},
            "regions": [{"name": "inclusion"}, {"name": "matrix"}],
            "materials": [{"region": "inclusion", "model": "isotropic", "E": p["E1"], "nu": p["nu1"]},
                          {"region": "matrix", "model": "isotropic", "E": p["E2"], "nu": p["nu2"]}],
            "constraints": [{"boundary": "bottom", "components": [1]}, {"boundary": "left", "components": [0]},
                            {"boundary": "outer", "value": [_component(u, 0), _component(u, 1)]}],
            "discretization": {"spacing": h}}

    return Problem(name, 2, raw, lambda q: u(q, phase(q)), lambda q: strain(q, phase(q)),
                   lambda q: stiffness(q, phase(q)), quadrature)


def sphere(cfg):
    p = cfg["problems"]["sphere"]
    u, strain = exact.lame_sphere(p["p"], p["ri"], p["ro"], p["E"], p["nu"])
    c = meshfree.scene.materials.isotropic_3d(p["E"], p["nu"])
    pts, w = SphericalShell([0.0, 0.0, 0.0], p["ri"], p["ro"]).conforming_quadrature(0.2, 3)

    def raw(h):
        return {
            "name": "sphere", "dim": 3,
            "geometry": {"kind": "spherical_shell", "center": [0.0, 0.0, 0.0], "inner_radius": p["ri"],
                         "outer_radius": p["ro"]},
            "materials": [{"model": "isotropic", "E": p["E"], "nu": p["nu"]}],
            "loads": [{"kind": "pressure", "boundary": "inner", "value": p["p"]}],
            "constraints": [{"boundary": "outer", "value": [_component(u, k) for k in range(3)]}],
            "discretization": {"spacing": h, "efgm": {"quadrature": {"scheme": "conforming", "order": 3}}}}

    return Problem("sphere", 3, raw, u, strain, c, lambda sc: (pts, w))


def build(name, cfg, cache):
    if name == "cantilever":
        return cantilever(cfg)
    if name == "kirsch":
        return kirsch(cfg, cache)
    if name == "annulus":
        return annulus(cfg)
    if name == "bimaterial":
        return bimaterial(cfg, cache)
    return sphere(cfg)
