"""The ground-truth motion of the LV phantom: a fine P2 dolfinx model (neither compared model), quasi-static.

The model: the phantom's shell meshed finer (``truth.mesh_size``), P2 tetrahedra, linear elastic and
transversely isotropic along the helix fibres (E_f, E_cf, nu), base held in z (Dirichlet) and in x and y
by a weak spring (a penalty of ``truth.base_spring`` kPa/mm, which removes the rigid modes and lets the
base widen and twist a little). Two loads: an endocardial pressure p and an active fibre stress
T f (x) f (linearised: the stress adds to the elastic one). The model is linear and quasi-static, so
the motion at time t is u(t) = p(t) u_p + T(t) u_a with u_p, u_a the responses to unit loads: two
solves give the whole cycle. Quasi-static, because inertia does not matter here: the shell's first
elastic period (about 10 ms at rho = 1 g/ml) is short against the 450 ms cycle, as in the cardiac
mechanics benchmarks, which are quasi-static too.

p(t) and T(t) are sin^2 pulses (config.toml); T_peak is set so that the mean circumferential strain of
the mid-wall points at the peak of T equals ``truth.target_circumferential``; every other strain is then
what the model gives (README). The responses are sampled on a regular reference grid (1 mm) and at the
fine mesh's surface vertices; outside the shell the grid holds a smooth extension, so that the
inverse map of the image renderer is defined everywhere.
"""

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

import meshfree
from meshfree import fibers
from meshfree.errors import NumericalError
from meshfree.fibers import active_stress_load
from meshfree.fields import displacement_gradient, frame_strains
from meshfree.imaging import volume
from meshfree.scene import lv as lv_module
from meshfree.scene.lv import LVGeometry
from meshfree.solvers import solve_linear
from studies.output import read_npz, write_npz

VERSION = 2
GRID_SPACING = 1.0          # mm: the reference grid that holds u_p and u_a for the renderer
GRID_MARGIN = 4.0           # mm around the shell
# sweeps of a 3 x 3 x 3 mean filter over the grid outside the shell (inside values held): the nearest-value
# extension is piecewise constant, and the renderer's inverse map cycles at its jumps near the base rim
SMOOTHING_SWEEPS = 60
# the inverse map's Newton iterations that evaluate the Jacobian (the chord method in between: sampling the
# nine gradient components costs three times the residual)
JACOBIAN_UPDATES = (0, 2)


def pick(table, key, quick):
    return table[f"quick_{key}"] if quick and f"quick_{key}" in table else table[key]


def effective(table, quick):
    """The values a run uses: ``quick_KEY`` replaces ``KEY`` in quick runs; the other mode's keys are dropped
    (so that a change of the quick settings does not invalidate the full run's cache, and back)."""
    out = {k: v for k, v in table.items() if not k.startswith("quick_")}
    if quick:
        out.update({k[6:]: v for k, v in table.items() if k.startswith("quick_")})
    return out


def frame_times(cfg, quick):
    """Frame times (ms): frame k (1-based) at (k - 1) period / frames (paper: 50 frames in 450 ms; the quick
    run samples the same cycle with fewer frames)."""
    t = cfg["truth"]
    n = pick(t, "frames", quick)
    return np.arange(n) * t["period"] / n


def waveforms(cfg, times):
    """(pressure shape, tension shape) at the times, each peaking at 1: sin^2 pulses (module docstring)."""
    t = cfg["truth"]
    times = np.asarray(times, dtype=float)
    tw, delay = t["twitch"], t["pressure_delay"]
    tension = np.where(times < tw, np.sin(np.pi * times / tw) ** 2, 0.0)
    s = (times - delay) / (tw - delay)
    pressure = np.where((s > 0) & (s < 1), np.sin(np.pi * np.clip(s, 0, 1)) ** 2, 0.0)
    return pressure, tension


def phantom_raw(cfg, mesh_size, E_fiber, E_cross, nu):
    """Scene tables of the phantom: the shell, the helix material, endocardial pressure 1 kPa, base in z."""
    ph, t = cfg["phantom"], cfg["truth"]
    return {"name": "lv_tracking", "dim": 3,
            "geometry": {"kind": "lv_ellipsoid", "scale": ph["scale"], "mesh_size": mesh_size},
            "materials": [{"model": "transversely_isotropic", "E_cross": E_cross, "E_fiber": E_fiber, "nu": nu,
                           "fiber": "helix", "helix_endo": ph["helix_endo"], "helix_epi": ph["helix_epi"]}],
            "loads": [{"kind": "pressure", "boundary": "endo", "value": 1.0}],
            "constraints": [{"boundary": "base", "components": [2], "method": "dirichlet"},
                            {"boundary": "base", "components": [0, 1], "method": "penalty",
                             "alpha": t["base_spring"]}]}


def truth_scene(cfg, quick):
    t = cfg["truth"]
    raw = phantom_raw(cfg, pick(t, "mesh_size", quick), t["E_fiber"], t["E_cross"], t["nu"])
    raw["discretization"] = {"fem": {"degree": 2}}
    return meshfree.Scene.from_dict(raw)


def cardiac_strains(geometry, model, U, points):
    """Strain components (m, 3): circumferential, longitudinal, radial (small strain) of U at points."""
    return frame_strains(geometry.cardiac_frame(points), displacement_gradient(model.gradient(points), U))


def midwall_points(geometry, order=2):
    """Quadrature points of the mesh with transmural coordinate within 0.1 of the mid-wall, away from the
    base (below base_z - wall thickness): where the strains are calibrated and reported."""
    pts, _ = geometry.cell_quadrature(order)
    t = geometry.transmural_coordinate(pts)
    wall = geometry.epi_axes[0] - geometry.endo_axes[0]
    keep = (np.abs(t - 0.5) < 0.1) & (pts[:, 2] < geometry.base_z - wall)
    return pts[keep]


def cavity_volume(vertices, endo_facets, base_z):
    """Volume (mm^3) enclosed by the endocardial surface and the base plane z = base_z (the base stays
    in that plane): |sum of the signed tetrahedra (facet, a point of the plane)| / 6."""
    p = vertices[endo_facets] - np.array([0.0, 0.0, base_z])
    return abs(float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum()) / 6.0)


def inverse3(J):
    """Inverses of 3 x 3 matrices (m, 3, 3) by cofactors (numpy's batched inverse is ~20 times slower here)."""
    a = J
    cof = np.empty_like(a)
    cof[:, 0, 0] = a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1]
    cof[:, 0, 1] = a[:, 1, 2] * a[:, 2, 0] - a[:, 1, 0] * a[:, 2, 2]
    cof[:, 0, 2] = a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]
    cof[:, 1, 0] = a[:, 0, 2] * a[:, 2, 1] - a[:, 0, 1] * a[:, 2, 2]
    cof[:, 1, 1] = a[:, 0, 0] * a[:, 2, 2] - a[:, 0, 2] * a[:, 2, 0]
    cof[:, 1, 2] = a[:, 0, 1] * a[:, 2, 0] - a[:, 0, 0] * a[:, 2, 1]
    cof[:, 2, 0] = a[:, 0, 1] * a[:, 1, 2] - a[:, 0, 2] * a[:, 1, 1]
    cof[:, 2, 1] = a[:, 0, 2] * a[:, 1, 0] - a[:, 0, 0] * a[:, 1, 2]
    cof[:, 2, 2] = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    det = np.einsum("mj,mj->m", a[:, 0], cof[:, 0])
    return cof.transpose(0, 2, 1) / det[:, None, None]


@dataclass
class Truth:
    """The cycle: ``times`` (F,) ms, ``pressure`` (F,) kPa, ``tension`` (F,) kPa; ``geometry`` the fine
    shell; ``unit_vertex`` (2, nv, 3) the unit responses at its vertices; ``grid`` and ``unit_grid``
    (2, 3, nx, ny, nz) on the reference grid; ``stats`` (sizes, time, strains, volumes)."""
    times: np.ndarray
    pressure: np.ndarray
    tension: np.ndarray
    geometry: LVGeometry
    unit_vertex: np.ndarray
    grid: volume.Grid
    unit_grid: np.ndarray
    stats: dict

    @property
    def frames(self):
        return len(self.times)

    def amplitudes(self, k):
        return np.array([self.pressure[k], self.tension[k]])

    def vertex_displacement(self, k):
        """Displacement (nv, 3) of the fine mesh's vertices at frame k (0-based)."""
        return np.tensordot(self.amplitudes(k), self.unit_vertex, axes=1)

    def unit_displacement(self, i, points):
        """The response (m, 3) to the unit pressure (i = 0) or the unit tension (i = 1) at reference points."""
        return volume.sample(self.unit_grid[i], points, self.grid)

    def displacement(self, k, points):
        """Displacement (m, 3) at reference points at frame k, trilinear on the reference grid."""
        a = self.amplitudes(k)
        field = a[0] * self.unit_grid[0] + a[1] * self.unit_grid[1]
        return volume.sample(field, points, self.grid)

    def surface(self, k, names=("endo", "epi")):
        """(points (nv, 3), triangles (nt, 3)) of the deformed fine surfaces at frame k."""
        tri = np.concatenate([self.geometry.facets[n] for n in names])
        return self.geometry.vertices + self.vertex_displacement(k), tri

    def inverse(self, x, k, iterations=30, tol=1e-6):
        """(X, step): reference points X (m, 3) with X + u(X) = x at frame k, by Newton's method on the
        trilinear grid field (Jacobian I + grad u from the grid's central differences, started at X = x),
        and the last step per point (mm). The caller checks that the points whose step is still above
        ``tol`` lie far from the shell (outside it the field is an extension)."""
        x = np.asarray(x, dtype=float)
        a = self.amplitudes(k)
        field = a[0] * self.unit_grid[0] + a[1] * self.unit_grid[1]
        grad = np.stack([np.stack(np.gradient(field[c], *self.grid.spacing)) for c in range(3)])   # (3, 3, ...)
        X = x.copy()
        step = np.full(len(x), np.inf)
        active = np.arange(len(x))
        Jinv = None
        for it in range(iterations):
            if not len(active):
                break
            Xa = X[active]
            r = Xa + volume.sample(field, Xa, self.grid) - x[active]
            if it in JACOBIAN_UPDATES:
                J = np.eye(3) + np.stack([volume.sample(grad[c], Xa, self.grid) for c in range(3)], 1)
                Jinv, kept = inverse3(J), active
            else:                                   # the chord method: the last Jacobian of each point
                Jinv = Jinv[np.searchsorted(kept, active)]
                kept = active
            dX = np.einsum("mij,mj->mi", Jinv, r)
            X[active] = Xa - dX
            step[active] = np.abs(dX).max(1)
            active = active[step[active] >= tol]
        return X, step


def compute(cfg, quick, cache_dir):
    """The :class:`Truth` of the configuration, cached in ``cache_dir`` by every input that determines it."""
    t = cfg["truth"]
    times = frame_times(cfg, quick)
    key = cache_key({"phantom": effective(cfg["phantom"], quick), "truth": effective(t, quick), "version": VERSION,
                     "code": source_hash(__file__, lv_module.__file__, fibers.__file__)})
    path = Path(cache_dir) / f"lv_truth_{key}.npz"
    scene = truth_scene(cfg, quick)
    geometry = scene.domain
    lo, hi = geometry.bbox
    grid = volume.Grid.covering(lo, hi, (GRID_SPACING,) * 3, margin=GRID_MARGIN)
    shape_v, shape_g = (2, len(geometry.vertices), 3), (2, 3) + tuple(grid.shape)
    cached = read_npz(path, {"unit_vertex": shape_v, "unit_grid": shape_g, "amplitudes": (2, len(times))})
    if cached is None:
        start = time.perf_counter()
        unit_vertex, unit_grid, stats = _solve(cfg, scene, geometry, grid)
        p_shape, t_shape = waveforms(cfg, times)
        pressure = t["pressure_peak"] * p_shape
        tension = _calibrate(cfg, stats, pressure, t_shape, times) * t_shape
        stats["seconds"] = time.perf_counter() - start
        cached = {"unit_vertex": unit_vertex, "unit_grid": unit_grid, "amplitudes": np.stack([pressure, tension]),
                  "stats": stats}
        write_npz(path, cached)
    truth = Truth(times, cached["amplitudes"][0], cached["amplitudes"][1], geometry, cached["unit_vertex"], grid,
                  cached["unit_grid"], cached["stats"])
    truth.key = key
    _summarise(truth)
    return truth


def unit_solutions(scene):
    """(the P2 model, [U_p, U_a]): its solutions for the unit pressure and the unit active tension."""
    import fem_reference
    geometry = scene.domain
    model = fem_reference.discretize(scene)
    A, b_p = model.system()
    pts, w = geometry.cell_quadrature(3)
    b_a = active_stress_load(model, pts, w, geometry.fiber_directions(pts, scene.raw["materials"][0]["helix_endo"],
                                                                          scene.raw["materials"][0]["helix_epi"]))
    b_a[model.dirichlet_dofs] = 0.0                      # zero prescribed values: the eliminated rows stay 0
    return model, [solve_linear(A, b, method="direct")[0] for b in (b_p, b_a)]


def _solve(cfg, scene, geometry, grid):
    """Unit responses (pressure 1 kPa, tension 1 kPa) at the vertices and on the grid, and the unit strains."""
    model, U = unit_solutions(scene)
    vertices = geometry.vertices
    P = model.interpolation(vertices)
    unit_vertex = np.stack([P @ u.reshape(-1, 3) for u in U])
    # the grid: inside points from the model, outside ones extended smoothly
    X = grid.points()
    inside = geometry.contains(X)
    Pg = model.interpolation(X[inside])
    unit_grid = np.zeros((2, 3) + tuple(grid.shape))
    mask = inside.reshape(grid.shape)
    _, nearest = ndimage.distance_transform_edt(~mask, return_indices=True)
    for i, u in enumerate(U):
        val = Pg @ u.reshape(-1, 3)
        for c in range(3):
            full = np.zeros(grid.shape)
            full[mask] = val[:, c]
            full = full[tuple(nearest)]
            for _ in range(SMOOTHING_SWEEPS):          # relax the outside towards a smooth (harmonic) extension
                full = ndimage.uniform_filter(full, 3, mode="nearest")
                full[mask] = val[:, c]
            unit_grid[i, c] = full
    mid = midwall_points(geometry)
    strains = [cardiac_strains(geometry, model, u, mid).mean(0).tolist() for u in U]
    stats = {"dofs": int(model.dofs), "vertices": int(len(vertices)), "cells": int(len(geometry.cells)),
             "unit_strain_pressure": strains[0], "unit_strain_tension": strains[1], "midwall_points": int(len(mid))}
    return unit_vertex, unit_grid, stats


def _calibrate(cfg, stats, pressure, tension_shape, times):
    """T_peak: the mean mid-wall circumferential strain at the peak of T equals the target."""
    k = int(np.argmax(tension_shape))
    e_p, e_a = stats["unit_strain_pressure"][0], stats["unit_strain_tension"][0]
    peak = (cfg["truth"]["target_circumferential"] - pressure[k] * e_p) / (tension_shape[k] * e_a)
    if not (np.isfinite(peak) and peak > 0):
        raise NumericalError(f"no positive active tension gives the target circumferential strain (T_peak = "
                             f"{peak:.3g} kPa from unit strains {e_p:.3g} per kPa of pressure, {e_a:.3g} of tension)")
    strain = [pressure[k] * a + peak * tension_shape[k] * b
              for a, b in zip(stats["unit_strain_pressure"], stats["unit_strain_tension"])]
    stats.update({"tension_peak": float(peak), "peak_frame": k + 1, "peak_time": float(times[k]),
                  "peak_strain": {"circumferential": strain[0], "longitudinal": strain[1], "radial": strain[2]}})
    return peak


def _summarise(truth):
    """Cavity volume per frame and the ejection fraction into stats (cheap; not cached)."""
    g = truth.geometry
    vol = [cavity_volume(g.vertices + truth.vertex_displacement(k), g.facets["endo"], g.base_z)
           for k in range(truth.frames)]
    truth.stats["cavity_volume"] = vol
    truth.stats["ejection_fraction"] = 1.0 - min(vol) / vol[0]
    truth.stats["end_systole_frame"] = int(np.argmin(vol)) + 1
    x = (g.vertices + truth.vertex_displacement(int(np.argmin(vol))))[g.cells]
    wall = np.abs(np.einsum("ci,ci->c", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))).sum() / 6
    truth.stats["wall_volume_change"] = wall / g.measure - 1.0


def source_hash(*paths):
    """A short hash of source files: a cache entry is recomputed when the code that made it changes."""
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:16]


def cache_key(obj):
    """A short hash of a JSON-able object: the cache entry's name."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
