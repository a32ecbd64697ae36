"""Stability at the extremes: every knob swept far past its comfortable range, on both backends where it
applies, recording accuracy, a condition estimate where relevant and whether (and how) a run failed.

Sweeps (one CSV and one figure each, in ``results/extremes/``; ``results/_quick/extremes/`` with --quick):

* ``penalty``        penalty alpha_factor 1e0 .. 1e14 on the Timoshenko cantilever (h = 2), EFGM and FEM
  P1/P2, against EFGM Nitsche / Lagrange and FEM strong Dirichlet / Nitsche;
* ``poisson``        nu = 0.3 .. 0.4999 in plane strain (volumetric locking), EFGM linear/quadratic, FEM P1/P2;
* ``cg``             the CG solver (multigrid-preconditioned, stall rule, direct fallback) at nu = 0.3 .. 0.499999,
  EFGM and FEM P1: iterations, fallbacks and the difference to the direct solution;
* ``dilation``       EFGM support dilation 0.5 .. 6 with adaptive growth off and on;
* ``min_neighbours`` the adaptive minimum neighbour count;
* ``quadrature``     EFGM background cells 2 x 1 .. 48 x 12 with 1 .. 3 Gauss points per direction, down to
  under-integration (zero-energy modes, caught by meshfree.efgm's count and zero-energy checks);
* ``irregularity``   jittered nodes (up to 0.45 h), graded (clustered) nodes, a node-free hole;
* ``scale_offset``   the cantilever and a linear patch test scaled by 1e-3 .. 1e3 and translated by up to 1e8;
* ``snake_tau``      the time step of the elastic GVF snake (studies/snake) up to divergence;
* ``kalman``         measurement SNR 20 .. -5 dB and process-noise mismatch (studies/kalman).

``ranges.csv`` (and the generated README.md) names, per method, the range of each knob over which the
method stays within the tolerance stated in config.toml. A method is judged against the same discretisation
at the same spacing, not against its own error: for the penalty, the dilation, the neighbour count, the
quadrature and the node irregularity, by the distance of its solution from the reference solution (the exact
constraint, the comfortable setting, the regular nodes) relative to the exact solution's norms, with one
stated absolute tolerance for every method (``kind = "absolute"``); for Poisson's ratio by the two-sided change
of its energy error from nu = 0.3, again an absolute tolerance (``kind = "deviation"``). Conventions (also in
the README): failed runs
are rows with ``failed = True``, ``stage``, ``failure_kind`` (exception class or "divergence") and
``reason``; every numeric column is finite, -1 marks "not applicable / not available" (never a measured
value: every such column is >= 0 when measured); condition numbers are np.linalg.cond of the dense
matrix actually solved (saddle-point systems with the constraint block scaled to the stiffness block),
capped at 1e300 when singular to working precision.

Independent cases run in a process pool (``--jobs``, default 2; spawned workers with one BLAS thread
each and a fixed PYTHONHASHSEED, so that the tables do not depend on the number of jobs or the run).
"""

import multiprocessing
import os
import re
import time
import tomllib
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg.norm)
from tqdm import tqdm

import meshfree
from meshfree.errors import NumericalError, SceneError
from meshfree.exact import error_norms, timoshenko_cantilever, voigt_strain
from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json

HERE = Path(__file__).resolve().parent
CANTILEVER = REPO / "examples" / "cantilever.toml"
SOURCE = "examples/cantilever.toml"
SNAKE_CONFIG = REPO / "studies" / "snake" / "config.toml"
KALMAN_CONFIG = REPO / "studies" / "kalman" / "config.toml"
NA = -1.0                     # "not applicable / not available" in numeric columns
COND_CAP = 1e300              # condition number of a matrix singular to working precision
SWEEPS = ("penalty", "poisson", "cg", "dilation", "min_neighbours", "quadrature", "irregularity", "scale_offset",
          "snake_tau", "kalman")
# failures a run may legitimately end with; anything else (TypeError, IndexError...) is a bug and propagates
FAILURES = (SceneError, NumericalError, np.linalg.LinAlgError, ValueError, RuntimeError, ArithmeticError)
# Workers run in studies.config.worker_environment(): one BLAS thread (results independent of --jobs) and a
# fixed string-hash seed: meshfree.efgm.discretize orders its boundary sample points by iterating a set of
# boundary names, so the point a SingularMomentError names would otherwise change from process to process.

COMMON = ["method", "backend", "failed", "stage", "failure_kind", "reason", "energy_error", "l2_error", "bc_error",
          "deviation_l2", "deviation_energy", "deviation", "system_cond", "moment_cond_max", "n_nodes", "dofs", "mean_neighbours"]
COLUMNS = {
    "penalty": ["alpha_factor", "constraint", "degree"] + COMMON,
    "poisson": ["nu", "degree"] + COMMON,
    "cg": ["nu", "degree", "solver", "cg_iterations", "fallback", "cg_difference"] + COMMON,
    "dilation": ["dilation", "basis", "adaptive"] + COMMON,
    "min_neighbours": ["min_neighbours", "dilation"] + COMMON,
    "quadrature": ["cells_x", "cells_y", "order", "n_quadrature", "points_per_node", "zero_energy_ratio"] + COMMON,
    "irregularity": ["kind", "jitter", "seed", "grading", "hole_radius", "min_node_distance"] + COMMON,
    "scale_offset": ["problem", "scale", "offset"] + COMMON,
    "snake_tau": ["tau", "method", "backend", "failed", "stage", "failure_kind", "reason", "converged",
                  "iterations", "mean_dist", "max_dist", "inverted_fraction", "self_intersecting"],
    "kalman": ["method", "snr_db", "q_factor", "q_ref", "q", "seeds", "failed", "stage", "failure_kind", "reason",
               "filtered_error", "filtered_error_sd", "smoothed_error", "zero_motion_error"],
}
TEXT = {"method", "backend", "stage", "failure_kind", "reason", "constraint", "basis", "kind", "problem", "solver"}


# ============================================================================ configuration
def resolve(table, quick):
    """Copy of a config table with every ``quick_X`` replacing ``X`` when quick (dropped otherwise)."""
    if not isinstance(table, dict):
        return table
    out = {}
    for k, v in table.items():
        if k.startswith("quick_"):
            continue
        out[k] = resolve(table.get(f"quick_{k}", v) if quick else v, quick)
    return configuration.Table(out, table.source, table.path) if isinstance(table, configuration.Table) else out


RULES = {"cantilever.spacing": "positive", "cantilever.error_cell": "positive", "cantilever.error_order": "count",
         "cantilever.cond_max_dofs": "count", "*.kind": ("ratio", "deviation", "absolute"), "*.tolerance": "nonnegative",
         "*.snr_tolerance": "positive", "*.q_tolerance": "positive", "*.absolute": "nonnegative",
         "penalty.alpha_factors": ["nonempty", "positive"], "penalty.fem_degrees": (1, 2),
         "penalty.comfortable": "positive", "poisson.nu": ["nonempty", "poisson"], "poisson.comfortable": "poisson",
         "poisson.quadratic_dilation": "positive", "cg.spacing": "positive", "cg.nu": ["nonempty", "poisson"],
         "cg.comfortable": "poisson", "dilation.values": ["nonempty", "positive"],
         "dilation.bases": ("linear", "quadratic"), "dilation.comfortable.*": "positive",
         "min_neighbours.values": "nonnegative", "min_neighbours.dilations": "positive",
         "min_neighbours.comfortable": "nonnegative", "quadrature.cells_x": ["nonempty", "count"],
         "quadrature.aspect": "positive", "quadrature.orders": "count", "quadrature.comfortable": "count",
         "irregularity.jitter": "nonnegative", "irregularity.seeds": "count", "irregularity.grading": "positive",
         "irregularity.hole_radius": "nonnegative", "scale_offset.scales": "positive",
         "scale_offset.patch_spacing": "positive", "snake_tau.tau": ["nonempty", "positive"],
         "snake_tau.deformation": "nonnegative",
         "snake_tau.comfortable": "positive", "kalman.q_factors": "positive", "kalman.seeds": "count"}


def check_values(raw):
    """RULES, the snake's target one of the snake study's, and each sweep's metric one of the columns the
    shipped configuration names for it."""
    from studies.snake.study import TARGETS
    configuration.check_rules(raw, {**RULES, "snake_tau.target": TARGETS})
    shipped = tomllib.loads((HERE / "config.toml").read_text())
    for sweep, table in raw.items():
        if isinstance(table, dict) and "metric" in table and sweep in shipped:
            configuration.choice(table, "metric", (shipped[sweep]["metric"],))


def load_config(path, quick):
    raw = configuration.load(path, HERE / "config.toml")
    check_values(raw)
    return raw, resolve(raw, quick)


# ============================================================================ scenes
def backend(name):
    if name == "efgm":
        return meshfree
    import fem_reference
    return fem_reference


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


# ============================================================================ measuring one run
def _reason(exc):
    msg = " ".join(str(exc).split()).replace(str(REPO) + "/", "")
    return f"{type(exc).__name__}: {msg}"


def _solve_stage(exc):
    return "discretize" if isinstance(exc, SceneError) else "solve"


def blank_row():
    return {"failed": False, "stage": "", "failure_kind": "", "reason": ""}


def failure(row, stage, exc):
    row.update(failed=True, stage=stage, failure_kind=type(exc).__name__, reason=_reason(exc))
    return row


def system_condition(model, max_dofs):
    """np.linalg.cond (2-norm: ratio of extreme singular values, dense SVD) of the matrix solved:
    K + K^b (penalty, Nitsche), the saddle-point matrix [[K, s G^T], [s G, 0]] (Lagrange) with the constraint
    block scaled by s = ||K||_F / ||G||_F, the free-free block of K + K^b (strong Dirichlet: the identity rows
    of the eliminated dofs are left out). K ~ E and G ~ 1 have different units: unscaled, the saddle-point
    condition (5e15-1e21 on the plane-strain cantilever) measures the units, not the problem; the scaling
    changes only the multipliers (by 1 / s), not the displacements."""
    A, _ = model.system()
    G = getattr(model, "G", None)
    if G is not None:
        norm_g = sp.linalg.norm(G)
        G = G * (sp.linalg.norm(A) / norm_g) if norm_g > 0 else G
        A = sp.bmat([[A, G.T], [G, None]], format="csr")
    D = getattr(model, "dirichlet_dofs", None)
    if D is not None and len(D):
        free = np.setdiff1d(np.arange(A.shape[0]), D)
        A = A.tocsr()[free][:, free]
    if A.shape[0] > max_dofs:
        return NA
    c = float(np.linalg.cond(A.toarray()))
    return c if np.isfinite(c) and c < COND_CAP else COND_CAP


def moment_condition_max(model):
    """Largest condition number of the scaled MLS moment matrix over the EFGM domain quadrature points."""
    from meshfree.efgm import mls
    e = model.scene.discretization["efgm"]
    cond, _ = mls.moment_condition(model.nodes, model.quadrature[0], model.radius, basis=e["basis"],
                                   weight=e["weight"], support=e["support"])
    c = float(np.max(cond))
    return c if np.isfinite(c) and c < COND_CAP else COND_CAP


_REFERENCES = {}          # reference fields at the error quadrature, per worker process: {key: (u, strain) or None}


def reference_fields(key, scene, backend_name, points):
    """(u (q, dim), Voigt strain (q, nv)) of the reference solution ``scene`` on ``backend_name`` at the
    error quadrature ``points``, solved once per worker process and ``key``; None if it fails."""
    if key not in _REFERENCES:
        try:
            result = backend(backend_name).solve(scene)
            _REFERENCES[key] = (result.displacement(points), voigt_strain(result.strain(points)))
        except FAILURES:
            _REFERENCES[key] = None
    return _REFERENCES[key]


class _Evaluated:
    """A solution's displacement and tensor strain at one point set, evaluated once (the error norms and the
    deviation from the reference read the same values)."""

    def __init__(self, result, points):
        self.points = points
        self.u = result.displacement(points)
        self.eps = result.strain(points)

    def displacement(self, points):
        assert points is self.points
        return self.u

    def strain(self, points):
        assert points is self.points
        return self.eps


def deviations(result, ref, exact, c, points, weights):
    """(L2, energy) norms of the difference between ``result`` and the reference fields ``ref`` (u, strain)
    on the quadrature, each relative to the same norm of the exact solution ``exact`` (u, strain)."""
    u_ref, eps_ref = ref
    du = result.displacement(points) - u_ref
    de = voigt_strain(result.strain(points)) - eps_ref
    u_e, eps_e = exact[0](points), exact[1](points)
    l2 = np.sqrt(np.sum(weights * np.sum(du ** 2, 1)) / np.sum(weights * np.sum(u_e ** 2, 1)))
    energy = np.sqrt(np.sum(weights * np.einsum("qa,ab,qb->q", de, c, de))
                     / np.sum(weights * np.einsum("qa,ab,qb->q", eps_e, c, eps_e)))
    return float(l2), float(energy)


def measure(scene, backend_name, exact, error_quadrature, bc_quadrature, max_dofs, keep=False, reference=None):
    """Solve a scene with one backend and measure it. Returns the COMMON metric columns (and with ``keep``
    the solved Result as "result", for the caller to pop). ``reference``: (key, scene) of the reference
    solution (same backend) whose distance from this one gives the deviation columns (-1 without one, or
    when the reference fails)."""
    row = blank_row()
    row.update(backend=backend_name, energy_error=NA, l2_error=NA, bc_error=NA, deviation_l2=NA,
               deviation_energy=NA, deviation=NA, system_cond=NA, moment_cond_max=NA, n_nodes=NA, dofs=NA,
               mean_neighbours=NA)
    try:
        result = backend(backend_name).solve(scene)
    except FAILURES as exc:
        return failure(row, _solve_stage(exc), exc)
    model = result.model
    if keep:
        row["result"] = result
    row.update(n_nodes=int(result.stats["n_nodes"]), dofs=int(result.stats["dofs"]),
               mean_neighbours=float(result.stats.get("mean_neighbours", NA)))
    ratio = result.stats.get("zero_energy_ratio")                 # EFGM direct solves (kept by "quadrature")
    row["zero_energy_ratio"] = NA if ratio is None else float(ratio)
    row["system_cond"] = system_condition(model, max_dofs)
    if backend_name == "efgm":
        row["moment_cond_max"] = moment_condition_max(model)
    u_exact, strain_exact = exact
    try:
        pts, w = error_quadrature
        c = scene.materials["all"].stiffness(None)
        at = _Evaluated(result, pts)
        e = error_norms(at, u_exact, strain_exact, c, pts, w)
        bpts, bw = bc_quadrature
        du = result.displacement(bpts) - u_exact(bpts)
        ref = np.sqrt(np.sum(bw * np.sum(u_exact(bpts) ** 2, 1)))
        bc = float(np.sqrt(np.sum(bw * np.sum(du ** 2, 1))) / ref)
        dev = None
        if reference is not None:
            fields = reference_fields(reference[0], reference[1], backend_name, pts)
            dev = deviations(at, fields, exact, c, pts, w) if fields is not None else None
    except FAILURES as exc:
        return failure(row, "evaluate", exc)
    values = [float(e["energy"]), float(e["l2"]), bc] + (list(dev) if dev is not None else [])
    if not all(np.isfinite(values)):
        return failure(row, "evaluate", NumericalError("non-finite error norm (NaN/inf in the solution field)"))
    row.update(energy_error=values[0], l2_error=values[1], bc_error=values[2])
    if dev is not None:
        row.update(deviation_l2=dev[0], deviation_energy=dev[1], deviation=max(dev))
    return row


def measure_cantilever(cfg, scene, backend_name, scale=1.0, offset=0.0, keep=False, reference=None):
    c = cfg["cantilever"]
    dom = scene.domain
    quad = dom.conforming_quadrature(c["error_cell"] * scale, c["error_order"])
    bpts, bw, _, _ = dom.boundary_quadrature("left", c["error_cell"] * scale, c["error_order"])
    return measure(scene, backend_name, cantilever_exact(scene, scale, offset), quad, (bpts, bw), c["cond_max_dofs"],
                   keep=keep, reference=reference)


# ============================================================================ cases
def method_name(backend_name, degree=None, basis=None, constraint=None):
    name = "efgm" if backend_name == "efgm" else f"fem_p{degree}"
    if basis:
        name += f"_{basis}"
    if constraint:
        name += f"_{constraint}"
    return name


def build_cases(cfg, truth=None):
    """All independent cases: dicts with 'sweep', 'label' and parameters (order = table order)."""
    cases = []
    h = cfg["cantilever"]["spacing"]
    p = cfg["penalty"]
    for af in p["alpha_factors"]:
        cases.append({"sweep": "penalty", "backend": "efgm", "constraint": "penalty", "alpha_factor": af})
        for deg in p["fem_degrees"]:
            cases.append({"sweep": "penalty", "backend": "fem", "degree": deg, "constraint": "penalty", "alpha_factor": af})
    for con in ("lagrange", "nitsche"):
        cases.append({"sweep": "penalty", "backend": "efgm", "constraint": con, "alpha_factor": NA})
    for deg in p["fem_degrees"]:
        for con in ("dirichlet", "nitsche"):
            cases.append({"sweep": "penalty", "backend": "fem", "degree": deg, "constraint": con, "alpha_factor": NA})
    for nu in cfg["poisson"]["nu"]:
        for be, deg, basis in (("efgm", NA, "linear"), ("efgm", NA, "quadratic"), ("fem", 1, None), ("fem", 2, None)):
            cases.append({"sweep": "poisson", "backend": be, "degree": deg, "basis": basis, "nu": nu})
    for nu in cfg["cg"]["nu"]:
        for be, deg in (("efgm", NA), ("fem", 1)):
            cases.append({"sweep": "cg", "backend": be, "degree": deg, "nu": nu})
    d = cfg["dilation"]
    for basis in d["bases"]:
        for adaptive in (False, True):
            for dil in d["values"]:
                cases.append({"sweep": "dilation", "backend": "efgm", "basis": basis, "adaptive": adaptive, "dilation": dil})
    m = cfg["min_neighbours"]
    for dil in m["dilations"]:
        for mn in m["values"]:
            cases.append({"sweep": "min_neighbours", "backend": "efgm", "dilation": dil, "min_neighbours": mn})
    qd = cfg["quadrature"]
    for order in qd["orders"]:
        for cx in qd["cells_x"]:
            cases.append({"sweep": "quadrature", "backend": "efgm", "order": order, "cells_x": cx,
                          "cells_y": quadrature_cells(cfg, cx)[1]})
    ir = cfg["irregularity"]
    variants = (("efgm", True), ("efgm", False), ("fem", None))
    for j in ir["jitter"]:
        for k in range(ir["seeds"] if j > 0 else 1):
            for be, adaptive in variants:
                cases.append({"sweep": "irregularity", "kind": "jitter", "jitter": j, "seed": cfg["seed"] + k,
                              "backend": be, "adaptive": adaptive})
    for g in ir["grading"]:
        for be, adaptive in variants:
            cases.append({"sweep": "irregularity", "kind": "graded", "grading": g, "backend": be, "adaptive": adaptive})
    for r in ir["hole_radius"]:
        for be, adaptive in variants:
            cases.append({"sweep": "irregularity", "kind": "hole", "hole_radius": r, "backend": be, "adaptive": adaptive})
    so = cfg["scale_offset"]
    for s in so["scales"]:
        for off in so["offsets"]:
            for be, con in (("efgm", "penalty"), ("fem", "dirichlet")):
                cases.append({"sweep": "scale_offset", "problem": "cantilever", "scale": s, "offset": off,
                              "backend": be, "constraint": con})
            for be, con in (("efgm", "lagrange"), ("efgm", "penalty"), ("fem", "dirichlet")):
                cases.append({"sweep": "scale_offset", "problem": "patch", "scale": s, "offset": off,
                              "backend": be, "constraint": con})
    for method in ("efgm", "fem_p1"):
        for tau in cfg["snake_tau"]["tau"]:
            cases.append({"sweep": "snake_tau", "method": method, "tau": tau})
    for method in ("efgm", "fem"):
        cases.append({"sweep": "kalman", "method": method, "truth": truth})
    for i, c in enumerate(cases):
        c["index"] = i
        c["label"] = "/".join(f"{k}={v}" for k, v in c.items() if k not in ("truth", "index"))
    return cases


# ============================================================================ running one case
def run_penalty(cfg, case):
    be, con, af = case["backend"], case["constraint"], case["alpha_factor"]
    extra = {"alpha_factor": af} if con == "penalty" else {}
    fem = {"degree": case["degree"]} if be == "fem" else None
    h = cfg["cantilever"]["spacing"]
    scene = cantilever_scene(h, method=con, constraint=extra, fem=fem)
    exact = "lagrange" if be == "efgm" else "dirichlet"           # the same discretisation, exact constraint
    reference = (f"penalty/{be}/{case.get('degree', NA)}", cantilever_scene(h, method=exact, fem=fem))
    row = {"alpha_factor": af, "constraint": con, "degree": case.get("degree", NA),
           "method": method_name(be, case.get("degree"), constraint=con)}
    return [dict(row, **measure_cantilever(cfg, scene, be, reference=reference))]


def run_poisson(cfg, case):
    be, nu = case["backend"], case["nu"]
    if be == "efgm":
        efgm = {"basis": case["basis"]}
        if case["basis"] == "quadratic":
            efgm["dilation"] = cfg["poisson"]["quadratic_dilation"]
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method="lagrange", plane="strain", nu=nu, efgm=efgm)
    else:
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method="dirichlet", plane="strain", nu=nu,
                                 fem={"degree": case["degree"]})
    row = {"nu": nu, "degree": case["degree"], "method": method_name(be, case["degree"], case["basis"])}
    return [dict(row, **measure_cantilever(cfg, scene, be))]


def run_cg(cfg, case):
    """The plane-strain cantilever solved by CG (``solver.method = "cg"``) and by the direct solve: the CG
    run's metrics, what ran (the solver that produced the solution, the CG's iterations whether it converged
    or fell back, the fallback) and |U_cg - U_direct| / |U_direct|."""
    be, nu = case["backend"], case["nu"]
    fem = {"degree": case["degree"]} if be == "fem" else None
    scene = cantilever_scene(cfg["cg"]["spacing"], plane="strain", nu=nu, fem=fem)
    row = {"nu": nu, "degree": case["degree"], "method": method_name(be, case["degree"]), "solver": "",
           "cg_iterations": NA, "fallback": False, "cg_difference": NA}
    out = measure_cantilever(cfg, scene.with_overrides(solver__method="cg"), be, keep=True)
    result = out.pop("result", None)
    if result is not None:
        ran = result.stats["solver"]
        row.update(solver=ran["solver"], fallback=bool(ran["fallback"]),
                   cg_iterations=int(ran["fallback_iterations"] if ran["fallback"] else ran["iterations"]))
        try:
            direct = backend(be).solve(scene.with_overrides(solver__method="direct"))
        except FAILURES as exc:
            return [failure(dict(row, **out), "solve", exc)]
        row["cg_difference"] = float(np.linalg.norm(result.U - direct.U) / np.linalg.norm(direct.U))
    return [dict(row, **out)]


def run_dilation(cfg, case):
    h = cfg["cantilever"]["spacing"]
    efgm = {"basis": case["basis"], "adaptive": case["adaptive"], "dilation": case["dilation"]}
    scene = cantilever_scene(h, efgm=efgm)
    comfortable = cfg["dilation"]["comfortable"][case["basis"]]
    reference = (f"dilation/{case['basis']}/{case['adaptive']}", cantilever_scene(h, efgm=dict(efgm, dilation=comfortable)))
    row = {"dilation": case["dilation"], "basis": case["basis"], "adaptive": case["adaptive"],
           "method": f"efgm_{case['basis']}_{'adaptive' if case['adaptive'] else 'fixed'}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def run_min_neighbours(cfg, case):
    h = cfg["cantilever"]["spacing"]
    efgm = {"dilation": case["dilation"], "min_neighbours": case["min_neighbours"], "adaptive": True}
    scene = cantilever_scene(h, efgm=efgm)
    comfortable = int(cfg["min_neighbours"]["comfortable"])
    reference = (f"min_neighbours/{case['dilation']:g}", cantilever_scene(h, efgm=dict(efgm, min_neighbours=comfortable)))
    row = {"min_neighbours": case["min_neighbours"], "dilation": case["dilation"],
           "method": f"efgm_dilation_{case['dilation']:g}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def quadrature_cells(cfg, cells_x):
    return [cells_x, max(1, cells_x // cfg["quadrature"]["aspect"])]


def run_quadrature(cfg, case):
    h = cfg["cantilever"]["spacing"]
    cells = [case["cells_x"], case["cells_y"]]
    scene = cantilever_scene(h, efgm={"quadrature": {"cells": cells, "order": case["order"]}})
    ref_cells = quadrature_cells(cfg, int(cfg["quadrature"]["comfortable"]))
    reference = (f"quadrature/{case['order']}",
                 cantilever_scene(h, efgm={"quadrature": {"cells": ref_cells, "order": case["order"]}}))
    n_q = int(np.prod(cells)) * case["order"] ** 2                 # every cell lies inside the rectangle
    row = {"cells_x": case["cells_x"], "cells_y": case["cells_y"], "order": case["order"], "n_quadrature": n_q,
           "points_per_node": n_q / len(scene.node_positions()), "method": f"efgm_order_{case['order']}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def run_irregularity(cfg, case):
    h = cfg["cantilever"]["spacing"]
    ir = cfg["irregularity"]
    kind, be = case["kind"], case["backend"]
    row = {"kind": kind, "jitter": case.get("jitter", 0.0), "seed": case.get("seed", NA) if kind == "jitter" else NA,
           "grading": case.get("grading", 1.0), "hole_radius": case.get("hole_radius", 0.0)}

    def nodes_of(jitter=0.0, grading=1.0, hole_radius=0.0):
        if kind == "jitter":
            return {"jitter": jitter, "seed": case["seed"]} if jitter else {}
        if kind == "graded":
            return {"nodes": graded_nodes(grading).tolist()}
        return {"nodes": holed_nodes(h, ir["hole_center"], hole_radius).tolist()}

    def scene_with(kw):
        if be == "efgm":
            return cantilever_scene(h, efgm={"adaptive": case["adaptive"]}, **kw)
        return cantilever_scene(h, method="dirichlet", fem={"degree": 1, "mesh": "nodes"}, **kw)
    kw = nodes_of(case.get("jitter", 0.0), case.get("grading", 1.0), case.get("hole_radius", 0.0))
    scene = scene_with(kw)
    row["method"] = ("efgm_adaptive" if case["adaptive"] else "efgm_fixed") if be == "efgm" else "fem_p1_delaunay"
    reference = (f"irregularity/{kind}/{row['method']}", scene_with(nodes_of()))        # the regular nodes
    nodes = scene.node_positions()
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(nodes).query(nodes, k=2)
    row["min_node_distance"] = float(dist[:, 1].min())
    return [dict(row, **measure_cantilever(cfg, scene, be, reference=reference))]


def run_scale_offset(cfg, case):
    s, off, be, con = case["scale"], case["offset"], case["backend"], case["constraint"]
    row = {"problem": case["problem"], "scale": s, "offset": off, "method": method_name(be, 1, constraint=con)}
    if case["problem"] == "cantilever":
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method=con, scale=s, offset=off, fem={"degree": 1})
        return [dict(row, **measure_cantilever(cfg, scene, be, s, off))]
    so, c = cfg["scale_offset"], cfg["cantilever"]
    scene = patch_scene(so["patch_spacing"], con, s, off)
    quad = scene.domain.conforming_quadrature(so["patch_spacing"] * s / 2, c["error_order"])
    bpts, bw, _, _ = scene.domain.boundary_quadrature("left", so["patch_spacing"] * s / 2, c["error_order"])
    return [dict(row, **measure(scene, be, patch_exact(off), quad, (bpts, bw), c["cond_max_dofs"]))]


def run_snake_tau(cfg, case):
    from meshfree.imaging import gvf, snake
    from studies.snake import study as snake_study
    scfg = tomllib.loads(SNAKE_CONFIG.read_text())
    scfg["snake"]["tau"] = case["tau"]
    st = cfg["snake_tau"]
    clean, tin, tout = snake_study.target_geometry(scfg, st["target"])
    f = gvf.edge_map(clean, scfg["gvf"]["edge_sigma"])
    gx, gy = gvf.gvf(f, scfg["gvf"]["mu"])
    mag = np.hypot(gx, gy).max()
    row = blank_row()
    row.update(tau=case["tau"], method=case["method"], backend="efgm" if case["method"] == "efgm" else "fem",
               converged=False, iterations=NA, mean_dist=NA, max_dist=NA, inverted_fraction=NA, self_intersecting=False)
    try:
        out = snake_study.run_snake(scfg, case["method"], st["deformation"], gx / mag, gy / mag)
    except FAILURES as exc:
        return [failure(row, "solve", exc)]
    run, cin, cout, jac = out[:4]            # (run, inner, outer, jacobians[, element quality])
    row.update(converged=bool(run.converged), iterations=int(run.iterations))
    if run.failure is not None:
        row.update(failed=True, stage="evolve", failure_kind="divergence", reason=f"SnakeRun.failure: {run.failure}")
        return [row]
    score, _, _ = snake_study.score_contours(scfg, {"inner": cin, "outer": cout}, {"inner": tin, "outer": tout})
    row.update(mean_dist=score["mean_dist"], max_dist=score["hausdorff"], inverted_fraction=float(np.mean(jac <= 0)),
               self_intersecting=bool(snake.polygon_self_intersects(cin) or snake.polygon_self_intersects(cout)
                                      or snake.polygons_cross(cin, cout)))
    return [row]


def run_kalman(cfg, case):
    """One method: model, q_ref calibrated by likelihood at the paper's SNR (seed - 1, as studies/kalman),
    then every SNR x q-factor with the same noise draws (seeds kalman.seed + k) at every SNR."""
    from studies.kalman import grid as kg
    from studies.kalman import model as km
    kc = cfg["kalman"]
    kcfg = tomllib.loads(KALMAN_CONFIG.read_text())
    truth = case["truth"]
    nodes = km.plate_nodes(kcfg)
    edge = km.edge_node_index(kcfg, nodes)
    z = truth[:, edge, :]
    fm = km.FilterModel(kcfg, case["method"], True)
    paper = kcfg["measurement"]["snr_db"]
    s2_paper = kg.noise_variance(z, paper)
    q_ref, _ = fm.calibrate(kg.measurements(truth, edge, s2_paper, kcfg["seed"] - 1), kcfg, s2_paper)
    zero = float(kg.nodal_errors(np.zeros_like(truth), truth).mean())
    rows = []
    for snr in kc["snr_db"]:
        s2 = kg.noise_variance(z, snr)
        ys = [kg.measurements(truth, edge, s2, kcfg["seed"] + k) for k in range(kc["seeds"])]
        for fac in kc["q_factors"]:
            row = blank_row()
            row.update(method=case["method"], snr_db=snr, q_factor=fac, q_ref=q_ref, q=q_ref * fac, seeds=kc["seeds"],
                       filtered_error=NA, filtered_error_sd=NA, smoothed_error=NA, zero_motion_error=zero)
            try:
                filt, smooth = zip(*(fm.run(y, kcfg, s2, q_ref * fac) for y in ys))
                ef = [float(kg.nodal_errors(x, truth).mean()) for x in filt]
                es = [float(kg.nodal_errors(x, truth).mean()) for x in smooth]
                if not np.all(np.isfinite(ef + es)):
                    raise NumericalError("non-finite state estimate")
                row.update(filtered_error=float(np.mean(ef)), filtered_error_sd=float(np.std(ef)),
                           smoothed_error=float(np.mean(es)))
            except FAILURES as exc:
                failure(row, "filter", exc)
            rows.append(row)
    return rows


RUNNERS = {"penalty": run_penalty, "poisson": run_poisson, "cg": run_cg, "dilation": run_dilation,
           "min_neighbours": run_min_neighbours, "quadrature": run_quadrature, "irregularity": run_irregularity,
           "scale_offset": run_scale_offset,
           "snake_tau": run_snake_tau, "kalman": run_kalman}


def run_case(cfg, case):
    """Worker entry point: (case index, sweep, rows, seconds)."""
    start = time.perf_counter()
    rows = RUNNERS[case["sweep"]](cfg, case)
    return case["index"], case["sweep"], rows, time.perf_counter() - start


# ============================================================================ tables
def finalize(sweep, rows):
    """DataFrame with the sweep's columns; missing numbers -> NA, missing text -> ''; asserts no NaN."""
    cols = COLUMNS[sweep]
    df = pd.DataFrame(rows)
    for c in cols:
        if c not in df:
            df[c] = "" if c in TEXT else NA
        elif c in TEXT:
            df[c] = df[c].fillna("").astype(str)
        elif df[c].dtype == object:
            df[c] = df[c].where(df[c].notna(), NA)
        else:
            df[c] = df[c].fillna(NA)
    df = df[cols]
    num = df.select_dtypes(include=[np.number])
    if not np.all(np.isfinite(num.to_numpy(dtype=float))):
        raise AssertionError(f"{sweep}: non-finite numbers in the table")
    return df


def knob_range(values, ok, failed, kinds, comfortable):
    """Contiguous range of the knob around the comfortable value where ok holds.

    values sorted ascending (one per setting). Returns (lo, hi, lo_limited_by, hi_limited_by, reference index)."""
    values = np.asarray(values, dtype=float)
    i0 = int(np.argmin(np.abs(values - comfortable)))
    if not ok[i0]:
        why = f"failure ({kinds[i0]})" if failed[i0] else "tolerance"
        return NA, NA, f"comfortable setting: {why}", f"comfortable setting: {why}", i0

    def limit(j):
        return f"failure ({kinds[j]})" if failed[j] else "tolerance"
    lo = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = i0
    while hi < len(values) - 1 and ok[hi + 1]:
        hi += 1
    return (values[lo], values[hi], "sweep end" if lo == 0 else limit(lo - 1),
            "sweep end" if hi == len(values) - 1 else limit(hi + 1), i0)


def range_rows(df, knob, metrics, comfortable, tol, kind, absolute=0.0, group=None, condition="", sweep="",
               extra_ok=None, reducer="max", reference=None):
    """ranges.csv rows for each method (and ``group`` value) of a sweep table.

    Rows of one knob value are reduced with ``reducer`` (several seeds); a value is within tolerance when no
    run failed, ``extra_ok`` holds and every metric meets the tolerance: ``kind`` "ratio": metric <= tol x
    reference; "deviation": |metric - reference| <= tol x reference + absolute (two-sided); "absolute":
    0 <= metric <= tol (the metric is itself a distance from a reference solution; -1, not measured, fails).
    The reference is the value at the comfortable setting, or ``reference(key)`` (dict metric -> value, None
    if it failed)."""
    out = []
    for key, d in df.groupby(["method", group] if group else "method", sort=True):
        key = key if isinstance(key, tuple) else (key,)
        agg = []
        for v, dv in d.groupby(knob, sort=True):
            failed = bool(dv.failed.any())
            kinds = ", ".join(sorted(set(dv.failure_kind[dv.failed])))
            vals = {m: float(getattr(dv[m], reducer)()) for m in metrics}
            good = True if extra_ok is None else bool(extra_ok(dv))
            agg.append((float(v), failed, kinds, vals, good))
        values = [a[0] for a in agg]
        i0 = int(np.argmin(np.abs(np.asarray(values) - comfortable(key))))
        ref = reference(key) if reference is not None else (None if agg[i0][1] else agg[i0][3])
        ok = []
        for v, failed, kinds, vals, good in agg:
            if failed or ref is None or not good:
                ok.append(False)
            elif kind == "ratio":
                ok.append(all(vals[m] <= tol * ref[m] for m in metrics))
            elif kind == "absolute":
                ok.append(all(0 <= vals[m] <= tol for m in metrics))
            else:
                ok.append(all(abs(vals[m] - ref[m]) <= tol * ref[m] + absolute for m in metrics))
        lo, hi, lo_by, hi_by, _ = knob_range(values, ok, [a[1] for a in agg], [a[2] for a in agg], comfortable(key))
        if kind == "ratio":
            tol_text = f"{' & '.join(metrics)} <= {tol:g} x reference"
        elif kind == "absolute":
            tol_text = f"{' & '.join(metrics)} <= {tol:g}"
        else:
            rel = f"{tol:g} x reference + " if tol else ""
            tol_text = f"|{' & '.join(metrics)} - reference| <= {rel}{absolute:g}"
        cond = condition
        if group:
            cond = (condition + ", " if condition else "") + f"{group}={key[1]:g}"
        out.append({"sweep": sweep, "method": key[0], "condition": cond, "knob": knob, "tolerance": tol_text,
                    "comfortable": float(values[i0]), "reference_value": NA if ref is None else float(ref[metrics[0]]),
                    "range_lo": lo, "range_hi": hi, "lo_limited_by": lo_by, "hi_limited_by": hi_by,
                    "n_within": int(sum(ok)), "n_values": len(values), "n_failed": int(sum(a[1] for a in agg)),
                    "sweep_lo": float(min(values)), "sweep_hi": float(max(values))})
    return out


def ranges_table(tables, cfg):
    rows = []

    def judged(table, knob, sweep, comfortable, **kw):
        c = cfg[sweep]
        return range_rows(table, knob, [c["metric"]], comfortable, c["tolerance"], c["kind"],
                          absolute=c.get("absolute", 0.0), sweep=sweep, **kw)
    p = cfg["penalty"]
    pen = tables["penalty"][tables["penalty"].constraint == "penalty"]
    rows += judged(pen, "alpha_factor", "penalty", lambda k: p["comfortable"],
                   condition="cantilever h=2, reference: the exact constraint (EFGM Lagrange, FEM Dirichlet)")
    rows += judged(tables["poisson"], "nu", "poisson", lambda k: cfg["poisson"]["comfortable"], condition="plane strain")
    g = cfg["cg"]
    rows += judged(tables["cg"], "nu", "cg", lambda k: g["comfortable"],
                   condition=f"plane strain, penalty, h={g['spacing']:g}, solver.method = cg")
    d = cfg["dilation"]
    comf = {f"efgm_{b}_{a}": d["comfortable"][b] for b in d["comfortable"] for a in ("adaptive", "fixed")}
    rows += judged(tables["dilation"], "dilation", "dilation", lambda k: comf[k[0]],
                   condition="reference: the comfortable dilation")
    rows += judged(tables["min_neighbours"], "min_neighbours", "min_neighbours",
                   lambda k: cfg["min_neighbours"]["comfortable"], condition="adaptive, reference: no minimum")
    qd = cfg["quadrature"]
    rows += judged(tables["quadrature"], "cells_x", "quadrature", lambda k: qd["comfortable"],
                   condition=f"cells_y = cells_x / {qd['aspect']}, reference: cells_x = {qd['comfortable']:g}")
    t = tables["irregularity"]
    for kind, knob, comfortable in (("jitter", "jitter", 0.0), ("graded", "grading", 1.0), ("hole", "hole_radius", 0.0)):
        rows += judged(t[t.kind == kind], knob, "irregularity", lambda k, c=comfortable: c,
                       condition=kind + (" (worst seed)" if kind == "jitter" else "") + ", reference: regular nodes")
    so = cfg["scale_offset"]
    t = tables["scale_offset"]
    metrics = ["energy_error", "l2_error"]
    for problem in ("cantilever", "patch"):
        tp = t[t.problem == problem]
        base = tp[(tp.scale == 1.0) & (tp.offset == 0.0)].set_index("method")

        def reference(key, base=base):      # the same method at scale 1, offset 0
            if key[0] not in base.index or bool(base.loc[key[0], "failed"]):
                return None
            return {mm: float(base.loc[key[0], mm]) for mm in metrics}
        for s in sorted(set(tp.scale)):
            rows += range_rows(tp[tp.scale == s], "offset", metrics, lambda k: 0.0, so["tolerance"], so["kind"],
                               absolute=so["absolute"], sweep="scale_offset", condition=f"{problem}, scale={s:g}",
                               reference=reference)
        rows += range_rows(tp[tp.offset == 0.0], "scale", metrics, lambda k: 1.0, so["tolerance"], so["kind"],
                           absolute=so["absolute"], sweep="scale_offset", condition=f"{problem}, offset=0",
                           reference=reference)
    st = cfg["snake_tau"]
    rows += judged(tables["snake_tau"], "tau", "snake_tau", lambda k: st["comfortable"],
                   condition=f"{st['target']}, d={st['deformation']:g} px, converged",
                   extra_ok=lambda dv: bool(dv.converged.all()))
    kc = cfg["kalman"]
    t = tables["kalman"]
    rows += range_rows(t[t.q_factor == 1.0], "snr_db", [kc["metric"]], lambda k: kc["comfortable_snr"],
                       kc["snr_tolerance"], kc["kind"], sweep="kalman", condition="q = q_ref", reducer="mean")
    rows += range_rows(t, "q_factor", [kc["metric"]], lambda k: 1.0, kc["q_tolerance"], kc["kind"], group="snr_db",
                       sweep="kalman", reducer="mean")
    return pd.DataFrame(rows)


# ============================================================================ figures
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out):
    fig.subplots_adjust(wspace=0.32)
    save_figure(fig, out)


STYLES = ["o-", "s--", "^-.", "v:", "D-", "P--", "X-.", "*:"]


def _mark_failures(ax, x):
    if len(x):
        ax.plot(x, np.full(len(x), 0.03), "x", color="k", ms=8, mew=1.5, transform=ax.get_xaxis_transform(),
                clip_on=False)


def _curves(ax, df, x, y, by, logx=True, logy=True, styles=None):
    """One curve per group; failed runs (and -1 = n/a values) are left out, failures marked x on the axis."""
    plotted = False
    for i, (name, d) in enumerate(df.groupby(by, sort=True)):
        d = d.sort_values(x)
        good = d[~d.failed & (d[y] > 0)]
        style = (styles or {}).get(name, STYLES[i % len(STYLES)])
        ax.plot(good[x], good[y], style, ms=4, label=str(name))
        plotted |= len(good) > 0
        _mark_failures(ax, d[d.failed][x].to_numpy(dtype=float))
    if logx and (df[x] > 0).any():
        ax.set_xscale("log")
    if logy and plotted:
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.grid(True, which="both", alpha=0.3)


def figure_penalty(df, out):
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    pen = df[df.constraint == "penalty"]
    refs = df[df.constraint != "penalty"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, y in zip(axes.ravel(), ("l2_error", "bc_error", "energy_error", "system_cond")):
        _curves(ax, pen, "alpha_factor", y, "method")
        for i, (_, r) in enumerate(refs[~refs.failed].iterrows()):
            if r[y] > 0:
                ax.axhline(r[y], color=colors[(i + 3) % len(colors)], ls=":", lw=1.2, label=f"{r.method} (no alpha)")
        ax.set_xlabel("alpha_factor (alpha = factor x E / h)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=7, bbox_to_anchor=(0.5, -0.04))
    fig.suptitle("Penalty alpha on the cantilever (h = 2): error window and conditioning (x = failed)", fontsize=10)
    _save(fig, out)


def _against_incompressibility(df, out, columns, title, mark=None):
    """Three panels of ``columns`` against 0.5 - nu (reversed: towards incompressibility), one curve per
    method; ``mark(ax, d, y)`` adds to each panel."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    d = df.assign(incompressibility=0.5 - df.nu)
    for ax, y in zip(axes, columns):
        _curves(ax, d, "incompressibility", y, "method")
        if mark is not None:
            mark(ax, d, y)
        ax.invert_xaxis()
        ax.set_xlabel("0.5 - nu")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    _save(fig, out)


def figure_poisson(df, out):
    _against_incompressibility(df, out, ("energy_error", "l2_error", "system_cond"),
                               "Plane-strain cantilever towards incompressibility (volumetric locking)")


def figure_cg(df, out):
    def fallbacks(ax, d, y):
        back = d[~d.failed & d.fallback.astype(bool) & (d[y] > 0)]
        if len(back):
            ax.plot(back.incompressibility, back[y], "o", ms=9, mfc="none", color="k", label="CG fell back to direct")
    _against_incompressibility(df, out, ("cg_iterations", "energy_error", "cg_difference"),
                               "CG (multigrid, stall rule, direct fallback) on the plane-strain cantilever towards "
                               "incompressibility", mark=fallbacks)


def figure_dilation(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, y in zip(axes, ("energy_error", "moment_cond_max", "system_cond")):
        _curves(ax, df, "dilation", y, "method", logx=False)
    axes[0].legend(fontsize=7)
    fig.suptitle("EFGM support dilation, adaptive growth off (fixed) and on; x = failed run", fontsize=10)
    _save(fig, out)


def figure_quadrature(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, y in zip(axes, ("energy_error", "l2_error", "zero_energy_ratio")):
        _curves(ax, df, "points_per_node", y, "method")
        ax.set_xlabel("quadrature points per node")
    axes[2].axhline(1e-9, color="k", ls=":", lw=1, label="solver.zero_energy_ratio")
    axes[0].legend(fontsize=7)
    fig.suptitle("EFGM background quadrature from under- to over-integration (x = failed: the count or "
                 "zero-energy check)", fontsize=10)
    _save(fig, out)


def figure_min_neighbours(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, y in zip(axes, ("energy_error", "mean_neighbours")):
        _curves(ax, df, "min_neighbours", y, "method", logx=False, logy=(y == "energy_error"))
    axes[0].legend(fontsize=7)
    fig.suptitle("Adaptive supports with a minimum neighbour count", fontsize=10)
    _save(fig, out)


def figure_irregularity(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (kind, knob) in zip(axes, (("jitter", "jitter"), ("graded", "grading"), ("hole", "hole_radius"))):
        d = df[df.kind == kind]
        if kind == "jitter":       # worst seed per setting; failed if any seed failed
            d = d.groupby(["method", "jitter"], as_index=False).agg(energy_error=("energy_error", "max"),
                                                                    failed=("failed", "any"))
        _curves(ax, d, knob, "energy_error", "method", logx=False)
        ax.set_title(kind + (" (worst seed)" if kind == "jitter" else ""), fontsize=9)
    axes[0].set_xlabel("jitter (fraction of h)")
    axes[1].set_xlabel("grading g (x = L s^g)")
    axes[2].set_xlabel("hole radius (h = 2)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Irregular node sets on the cantilever; x = failed run", fontsize=10)
    _save(fig, out)


def figure_scale_offset(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, problem in zip(axes, ("cantilever", "patch")):
        d = df[df.problem == problem].copy()
        d["offset_plot"] = d.offset.where(d.offset > 0, 1.0)       # offset 0 drawn at 1 on the log axis
        d["curve"] = d.method + ", scale " + d.scale.map(lambda s: f"{s:g}")
        _curves(ax, d, "offset_plot", "l2_error", "curve")
        ax.set_xlabel("offset (0 drawn at 1)")
        ax.set_title(f"{problem}: relative L2 error", fontsize=9)
        ax.legend(fontsize=6)
    fig.suptitle("Translated and scaled problems (the errors should not change)", fontsize=10)
    _save(fig, out)


def figure_snake(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    _curves(axes[0], df, "tau", "mean_dist", "method")
    _curves(axes[1], df.assign(iterations=df.iterations.astype(float)), "tau", "iterations", "method")
    axes[0].set_ylabel("mean contour distance (px)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Elastic GVF snake: time step tau up to divergence (x = diverged; 1500 iterations = not converged)",
                 fontsize=10)
    _save(fig, out)


def figure_kalman(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    d1 = df[df.q_factor == 1.0]
    _curves(axes[0], d1, "snr_db", "filtered_error", "method", logx=False)
    axes[0].axhline(d1.zero_motion_error.iloc[0], color="0.5", ls=":", label="zero-motion estimate")
    axes[0].invert_xaxis()
    axes[0].set_xlabel("measurement SNR (dB)")
    axes[0].set_title("q = q_ref", fontsize=9)
    axes[0].legend(fontsize=7)
    snrs = sorted(set(df.snr_db), reverse=True)
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(snrs)))
    for ax, method in zip(axes[1:], ("efgm", "fem")):
        for color, snr in zip(colors, snrs):
            d = df[(df.method == method) & (df.snr_db == snr)].sort_values("q_factor")
            good = d[~d.failed]
            ax.loglog(good.q_factor, good.filtered_error, "o-", color=color, ms=4, label=f"{snr:g} dB")
            _mark_failures(ax, d[d.failed].q_factor.to_numpy(dtype=float))
        ax.set_xlabel("q / q_ref")
        ax.set_ylabel("filtered_error")
        ax.set_title(f"{method.upper()}: process-noise mismatch", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle("Kalman motion recovery (anisotropic model constraint): SNR and process-noise mismatch", fontsize=10)
    _save(fig, out)


FIGURES = {"penalty": figure_penalty, "poisson": figure_poisson, "cg": figure_cg, "dilation": figure_dilation,
           "min_neighbours": figure_min_neighbours, "quadrature": figure_quadrature, "irregularity": figure_irregularity,
           "scale_offset": figure_scale_offset, "snake_tau": figure_snake, "kalman": figure_kalman}


# ============================================================================ README
def rule_text(sweep, c):
    """One sentence: the tolerance rule of a sweep's table ``c[sweep]``."""
    t = c[sweep]
    reference = {"penalty": "the exact-constraint solution (EFGM Lagrange, FEM strong Dirichlet)",
                 "dilation": "the solution at the comfortable dilation (" + ", ".join(
                     f"{v:g} {b}" for b, v in c["dilation"]["comfortable"].items()) + ")",
                 "min_neighbours": f"the solution with min_neighbours = {c['min_neighbours']['comfortable']}",
                 "quadrature": f"the solution on cells_x = {c['quadrature']['comfortable']:g} with the same order",
                 "irregularity": "the same method's solution on the regular nodes (worst seed for the jitter)"}
    knob = {"poisson": "nu", "cg": "nu", "snake_tau": "tau"}.get(sweep, "")
    comfortable = t.get("comfortable", "")
    if t["kind"] == "absolute":
        return (f"distance from {reference.get(sweep, 'the reference solution')} at the same spacing, relative to the "
                f"exact solution (larger of L2 and energy), <= {t['tolerance']:g}")
    if t["kind"] == "deviation":
        band = (f"({t['tolerance']:g} x that value + {t.get('absolute', 0.0):g})" if t["tolerance"]
                else f"{t.get('absolute', 0.0):g}")
        extra = "; the evolution converged" if sweep == "snake_tau" else ""
        return f"{t['metric']} within +-{band} of its value at {knob} = {comfortable:g}{extra}"
    return f"{t['metric']} <= {t['tolerance']:g} x its value at {knob} = {comfortable:g} (solver effort, not accuracy)"


def _g(x):
    return "n/a" if x == NA else f"{x:.4g}"


def _md_table(df, cols):
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            cells.append(_g(v) if isinstance(v, float) else str(v).replace("|", "/"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def findings(tables, cfg):
    """Data-driven sentences per sweep."""
    out = []
    t = tables["penalty"]
    pen = t[(t.constraint == "penalty") & ~t.failed]
    for method, d in pen.groupby("method", sort=True):
        best = d.loc[d.l2_error.idxmin()]
        out.append(f"- penalty, {method}: smallest L2 error {best.l2_error:.3g} at alpha_factor {best.alpha_factor:g}; "
                   f"L2 error {d.l2_error.iloc[0]:.3g} at {d.alpha_factor.iloc[0]:g} and {d.l2_error.iloc[-1]:.3g} at "
                   f"{d.alpha_factor.iloc[-1]:g}; condition of K + K^b {d.system_cond.min():.2g} .. "
                   f"{d.system_cond.max():.2g}.")
    refs = t[(t.constraint != "penalty") & ~t.failed]
    out.append("- penalty references (no alpha): " + "; ".join(
        f"{r.method} L2 {r.l2_error:.3g}, energy {r.energy_error:.3g}, cond {r.system_cond:.2g}" for _, r in refs.iterrows())
        + f". Failed penalty runs: {int(t.failed.sum())} — an over-constraining or ill-conditioned penalty is "
        "silent (the LU residual check in solve_linear passes); only the error shows it.")
    t = tables["poisson"]
    for method, d in t.groupby("method", sort=True):
        d = d.sort_values("nu")
        ok = d[~d.failed]
        if len(ok) >= 2:
            out.append(f"- poisson, {method}: energy error {ok.energy_error.iloc[0]:.3g} at nu = {ok.nu.iloc[0]:g} -> "
                       f"{ok.energy_error.iloc[-1]:.3g} at nu = {ok.nu.iloc[-1]:g} "
                       f"(x{ok.energy_error.iloc[-1] / ok.energy_error.iloc[0]:.3g}); condition "
                       f"{ok.system_cond.iloc[0]:.2g} -> {ok.system_cond.iloc[-1]:.2g}.")
    paper = t[(t.nu == 0.47) & ~t.failed].set_index("method")
    base = t[(t.nu == cfg["poisson"]["comfortable"]) & ~t.failed].set_index("method")
    if len(paper):
        out.append("- poisson at the paper's nu = 0.47: energy error / its value at nu = 0.3: " + ", ".join(
            f"{m} x{paper.energy_error[m] / base.energy_error[m]:.3g}" for m in paper.index if m in base.index) + ".")
    for method, d in tables["cg"].groupby("method", sort=True):
        d = d[~d.failed].sort_values("nu")
        if not len(d):
            continue
        conv = d[~d.fallback.astype(bool)]
        back = d[d.fallback.astype(bool)]
        text = (f"- cg, {method}: CG iterations {int(d.cg_iterations.iloc[0])} at nu = {d.nu.iloc[0]:g}"
                + (f", {int(conv.cg_iterations.iloc[-1])} at nu = {conv.nu.iloc[-1]:g} (the last it converged at)"
                   if len(conv) > 1 else ""))
        lo, hi = (int(back.cg_iterations.min()), int(back.cg_iterations.max())) if len(back) else (0, 0)
        text += (f"; from nu = {back.nu.iloc[0]:g} it stopped unconverged after {lo if lo == hi else f'{lo}-{hi}'} "
                 "iterations and the direct solve took over" if len(back) else "; it never fell back")
        if len(conv) >= 3:                # CG iterations ~ sqrt(condition) ~ (1 - 2 nu)^(-1/2) expected
            slope = np.polyfit(np.log(0.5 - conv.nu.to_numpy(dtype=float)),
                               np.log(conv.cg_iterations.to_numpy(dtype=float)), 1)[0]
            text += f"; fitted iterations ~ (0.5 - nu)^{slope:.2f} where it converged"
        text += f"; largest difference to the direct solution {d.cg_difference.max():.2g}."
        out.append(text)
    for sweep, knob in (("dilation", "dilation"), ("quadrature", "cells_x")):
        for method, d in tables[sweep].groupby("method", sort=True):
            bad = d[d.failed]
            if len(bad):
                by = "; ".join(f"{k} at {knob} {', '.join(f'{v:g}' for v in sorted(g[knob]))}"
                               for k, g in bad.groupby(bad.stage + " " + bad.failure_kind, sort=True))
            else:
                by = "none"
            out.append(f"- {sweep}, {method}: failures: {by}.")
    t = tables["irregularity"]
    for (kind, method), d in t.groupby(["kind", "method"], sort=True):
        bad = d[d.failed]
        if len(bad):
            knob = {"jitter": "jitter", "graded": "grading", "hole": "hole_radius"}[kind]
            out.append(f"- irregularity ({kind}), {method}: " + "; ".join(
                f"{k} at {knob} {', '.join(f'{v:g}' for v in sorted(set(g[knob])))}"
                for k, g in bad.groupby(bad.stage + " " + bad.failure_kind, sort=True)) + ".")
    t = tables["scale_offset"]
    for (problem, method), d in t.groupby(["problem", "method"], sort=True):
        ref = d[(d.scale == 1.0) & (d.offset == 0.0)]
        ok = d[~d.failed]
        if len(ref) and not ref.failed.iloc[0] and len(ok):
            dev = np.maximum(np.abs(ok.energy_error / ref.energy_error.iloc[0] - 1),
                             np.abs(ok.l2_error / ref.l2_error.iloc[0] - 1))
            w = ok.loc[dev.idxmax()]
            out.append(f"- scale_offset, {problem}, {method}: largest relative change of the errors {dev.max():.2g} "
                       f"(scale {w.scale:g}, offset {w.offset:g}; energy {w.energy_error:.4g}, L2 {w.l2_error:.4g} vs "
                       f"{ref.energy_error.iloc[0]:.4g}, {ref.l2_error.iloc[0]:.4g}); system condition "
                       f"{ok.system_cond.min():.2g} .. {ok.system_cond.max():.2g}.")
    t = tables["snake_tau"]
    for method, d in t.groupby("method", sort=True):
        div = d[d.failed]
        nc = d[~d.failed & ~d.converged]
        out.append(f"- snake, {method}: converged for tau in {{{', '.join(f'{v:g}' for v in d[d.converged].tau)}}}; "
                   f"not converged in the iteration limit for {{{', '.join(f'{v:g}' for v in nc.tau)}}}; diverged "
                   f"for {{{', '.join(f'{v:g}' for v in div.tau)}}}.")
    t = tables["kalman"]
    for method, d in t.groupby("method", sort=True):
        d1 = d[d.q_factor == 1.0].sort_values("snr_db")
        worse = d1[d1.filtered_error > d1.zero_motion_error]
        out.append(f"- kalman, {method}: q_ref = {d.q_ref.iloc[0]:g}; filtered error {d1.filtered_error.iloc[-1]:.3g} at "
                   f"{d1.snr_db.iloc[-1]:g} dB -> {d1.filtered_error.iloc[0]:.3g} at {d1.snr_db.iloc[0]:g} dB (zero-motion "
                   f"estimate {d1.zero_motion_error.iloc[0]:.3g}; worse than it at "
                   f"{', '.join(f'{v:g}' for v in worse.snr_db) or 'no'} dB); over q / q_ref in "
                   f"[{d.q_factor.min():g}, {d.q_factor.max():g}] the error varies by "
                   f"x{(d.groupby('snr_db').filtered_error.max() / d.groupby('snr_db').filtered_error.min()).max():.3g} "
                   "at most.")
    return out


def failure_table(tables):
    rows = []
    for sweep in SWEEPS:
        t = tables[sweep]
        bad = t[t.failed]
        for (method, stage, kind), d in bad.groupby(["method", "stage", "failure_kind"], sort=True):
            rows.append({"sweep": sweep, "method": method, "stage": stage, "failure_kind": kind, "runs": len(d),
                         "example": d.reason.iloc[0][:180]})
    return pd.DataFrame(rows, columns=["sweep", "method", "stage", "failure_kind", "runs", "example"])


def write_readme(out, tables, ranges, cfg, quick):
    c = cfg
    lines = [
        "# Stability at the extremes — generated by `python -m studies.extremes`" + (" --quick" if quick else ""),
        "",
        "Every knob swept far past its comfortable range, on both backends where it applies. Accuracy on the "
        "Timoshenko cantilever (`examples/cantilever.toml`, h = 2, exact solution `meshfree.exact.timoshenko_cantilever`, "
        "error quadrature of 0.5-cells with 5 x 5 Gauss points as in `tests/test_cantilever.py`): relative energy-norm "
        "error `energy_error`, relative L2 displacement error `l2_error`, relative L2 error of the displacement on the "
        "clamped edge `bc_error` (boundary-condition error). Rules, fixed before the numbers: each method's range "
        "is judged against the same discretisation at the same spacing with one absolute tolerance for every method "
        f"(the distance from the exact-constraint, comfortable-setting or regular-node solution, <= "
        f"{c['penalty']['tolerance']:g} for the penalty and {c['dilation']['tolerance']:g} for the discretisation knobs; "
        f"the energy error within +-{c['poisson']['absolute']:g} of its value at nu = 0.3 for Poisson's ratio), never "
        "against a multiple of its own error; the table's rules per sweep are listed below it.",
        "",
        "## Conventions",
        "- A failed run is a row with `failed = True`, the `stage` where it failed (discretize, solve, evaluate — the "
        "solution could not be evaluated at the error quadrature points —, evolve, filter), `failure_kind` (the "
        "exception class, or `divergence` for a snake) and `reason` (the message). Detection: `SingularMomentError` "
        "is raised by the MLS moment-matrix check (fewer neighbours than basis functions or cond > limit); "
        "`NumericalError` by `meshfree.solvers.linear.solve_linear` (singular LU factor, NaN/inf, relative residual > 1e-6) and "
        "by the under-integration checks of `meshfree.efgm` (fewer quadrature point-strains than DOFs; a softest mode "
        "of (near) zero strain energy, `solver.zero_energy_ratio`); "
        "`divergence` is `meshfree.imaging.snake.SnakeRun.failure` (NaN or a boundary leaving the image).",
        "- Numeric columns are always finite. **-1 means not applicable / not available** (e.g. the metrics of a failed "
        "run, `alpha_factor` of a non-penalty method, the moment-matrix condition of FEM); every such column is >= 0 "
        "when measured. Text columns are empty when not applicable.",
        "- Condition numbers: `np.linalg.cond` (2-norm, ratio of the extreme singular values of a dense SVD) of the "
        "matrix actually solved — K + K^b (penalty, Nitsche), the saddle-point matrix [[K, s G^T], [s G, 0]] "
        "(Lagrange) with its constraint block scaled by s = ||K||_F / ||G||_F (K ~ E and G ~ 1 have different "
        "units; unscaled, the condition measures the units; the scaling changes only the multipliers), the "
        "free-free block of K (strong Dirichlet, leaving out the unit rows of eliminated dofs); capped at 1e300 "
        f"when singular to working precision; -1 above {cfg['cantilever']['cond_max_dofs']} unknowns. "
        "`moment_cond_max` is the largest condition number of the scaled MLS moment matrix over the EFGM domain "
        "quadrature points (`meshfree.efgm.mls.moment_condition`).",
        "- `deviation_l2`, `deviation_energy`: the L2 and energy norms of the difference between the run's solution "
        "and its sweep's reference solution — the same discretisation at the same spacing, at the reference setting "
        "(penalty: the exact constraint, EFGM Lagrange and FEM strong Dirichlet; dilation, neighbour minimum, "
        "quadrature: the comfortable setting; irregularity: the regular nodes) — each relative to the exact "
        "solution's norm on the error quadrature; `deviation` is the larger of the two; -1 where a sweep has no "
        "reference solution.",
        "- Failures are recorded for SceneError (incl. SingularMomentError), NumericalError, LinAlgError, ValueError "
        "(incl. KalmanError), RuntimeError and ArithmeticError; any other exception is a bug and stops the study.",
        "- Tables hold no timings (`timings.json` does) and are byte-identical across runs with the same seeds.",
        "",
        "## Range over which each method stays within tolerance (`ranges.csv`)",
        "",
        "`range_lo .. range_hi` is the contiguous range of the knob around the comfortable setting (`comfortable`, "
        "whose metric is `reference_value`) where the run did not fail and the metric met the tolerance; "
        "`*_limited_by` says what ended it (the end of the sweep, the tolerance, or a failure). Accuracy is judged "
        "against the same discretisation at the same spacing, with the same absolute tolerance for every method, "
        "not against a multiple of the method's own error (only the CG effort and the Kalman noise sweeps are "
        "ratios). Rules per sweep (config.toml; fixed before the numbers):",
        "",
    ]
    lines += [f"- {sweep}: {rule_text(sweep, c)}" for sweep in ("penalty", "poisson", "cg", "dilation", "min_neighbours",
                                                                  "quadrature", "irregularity", "snake_tau")]
    lines += [f"- scale_offset: energy and L2 errors within {100 * c['scale_offset']['tolerance']:g} % "
              f"(+{c['scale_offset']['absolute']:g}) of the same method's values at scale 1, offset 0 (the problem is "
              "invariant, any change is an artefact).",
              f"- kalman: filtered error <= {c['kalman']['snr_tolerance']:g} x its value at "
              f"{c['kalman']['comfortable_snr']:g} dB (SNR sweep, q = q_ref) and <= {c['kalman']['q_tolerance']:g} x its "
              "value at q = q_ref (process-noise sweep, per SNR): one-sided, since a lower error at a higher SNR is not "
              "a failure.", ""]
    lines += _md_table(ranges, ["sweep", "method", "condition", "knob", "comfortable", "reference_value", "range_lo",
                                "range_hi", "lo_limited_by", "hi_limited_by", "n_within", "n_values", "n_failed"])
    lines += ["", "## Findings (from the tables)", ""] + findings(tables, cfg)
    lines += ["", "## Failure modes detected", ""]
    ft = failure_table(tables)
    lines += _md_table(ft, list(ft.columns)) if len(ft) else ["(none)"]
    lines += [
        "", "## Set-up",
        "- penalty: alpha = alpha_factor x E / h on the clamped edge, EFGM (linear basis, dilation 2) and FEM "
        f"P{'/P'.join(str(d) for d in cfg['penalty']['fem_degrees'])}; references: EFGM Lagrange multipliers and "
        "Nitsche (beta = 100 E/h), FEM strong Dirichlet and Nitsche.",
        "- poisson: plane strain, exact constraints (EFGM Lagrange, FEM strong Dirichlet) so that only the material "
        f"changes; EFGM quadratic at dilation {cfg['poisson']['quadratic_dilation']:g}.",
        f"- cg: plane strain at h = {cfg['cg']['spacing']:g}, penalty clamp (1e3 E/h) on both backends, solved with "
        "`solver.method = \"cg\"` (PETSc CG + GAMG with the rigid-body near-null space; a CG whose smallest residual "
        "falls less than 2x in 200 iterations stops as stalled, and a CG that fails falls back to the direct solve) "
        "and again directly; `solver` = what produced the solution, `cg_iterations` = the CG's iterations whether it "
        "converged or fell back, `cg_difference` = |U_cg - U_direct| / |U_direct|.",
        "- dilation / min_neighbours: EFGM linear (and quadratic) basis, penalty 1e3 E/h; `fixed` = adaptive = false.",
        "- quadrature: EFGM (linear basis, penalty, adaptive supports) on cells_x x cells_x / "
        f"{cfg['quadrature']['aspect']} background cells with `order` Gauss points per direction (the paper's rule "
        "gives 26 x 7 cells and ceil(sqrt(m)) + 2 points here); `points_per_node` = points / nodes; "
        "`zero_energy_ratio` = meshfree.efgm.check_zero_energy's ratio (-1 when the run failed before it). Too "
        "few points for K's rank fail in discretize (the count check); a rank-complete but marginal rule can "
        "lose accuracy with a ratio far above the 1e-9 threshold, which only flags (near) zero-energy modes.",
        "- irregularity: `discretization.jitter` (interior nodes, seeds seed + k), graded nodes x = 48 s^g "
        "(explicit node list, 25 x 7), the regular grid without the nodes inside a disk at (24, 0) (the domain stays "
        "the full rectangle); EFGM adaptive on/off, FEM P1 on a Delaunay mesh of exactly the same nodes "
        "(`fem.mesh = \"nodes\"`). Explicit node lists size supports by the local spacing, so the graded/hole "
        "references (g = 1, radius 0) differ slightly from the generated grid.",
        "- scale_offset: the cantilever with all lengths x scale and both coordinates + offset (constants and "
        "expressions translated consistently; EFGM penalty, FEM P1 Dirichlet) and the linear patch test on "
        "[0, 2] x [0, 1] x scale + offset (EFGM Lagrange and penalty, FEM P1).",
        f"- snake_tau: `studies/snake` run_snake on the {cfg['snake_tau']['target']} target (clean), deformation "
        f"{cfg['snake_tau']['deformation']:g} px, config of studies/snake except tau.",
        "- kalman: `studies/kalman` FilterModel (anisotropic model constraint, Table 2) and ground truth; q_ref "
        "calibrated by likelihood at the paper's SNR on seed - 1 as in that study; the same standard-normal draws "
        f"(seeds 2912 + k, {cfg['kalman']['seeds']} seeds) scaled to every SNR; errors are mean nodal position "
        "errors (plate units); `zero_motion_error` is the error of estimating no motion at all.",
        "",
        "Files: " + ", ".join(f"`{s}.csv`/`{s}.png`" for s in SWEEPS) + ", `ranges.csv`, `failures.csv`, "
        "`provenance.json`, `timings.json` (wall time per case). Parameters: `studies/extremes/config.toml`.",
    ]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


# ============================================================================ main
def kalman_truth():
    from studies.kalman import model as km
    kcfg = tomllib.loads(KALMAN_CONFIG.read_text())
    Lx, Ly = km.plate_size(kcfg)
    gx, gy = np.meshgrid(np.linspace(0, Lx, 41), np.linspace(0, Ly, 21))   # the Kalman study's grid: same cache
    truth, _, _ = km.ground_truth(kcfg, REPO / "results" / "_cache", np.column_stack([gx.ravel(), gy.ravel()]))
    return truth


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.extremes")
    parser.add_argument("--quick", action="store_true", help="small sweeps, written to results/_quick/extremes")
    parser.add_argument("--jobs", type=configuration.jobs_count, default=2,
                        help=f"worker processes (1 to {configuration.MAX_JOBS}, default 2)")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    raw_cfg, cfg = load_config(args.config, args.quick)
    out = results_dir("extremes", args.quick)
    t0 = time.perf_counter()
    cases = build_cases(cfg, truth=kalman_truth())
    # longest first (Kalman, snake), so that the pool stays busy to the end
    weight = {"kalman": 0, "snake_tau": 1}
    order = sorted(cases, key=lambda c: (weight.get(c["sweep"], 2), c["index"]))
    results, timings = {}, {}
    with configuration.worker_environment(), configuration.process_pool(args.jobs,
                                                          mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_case, cfg, c) for c in order]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="extremes", disable=None):
            index, sweep, rows, seconds = fut.result()
            results[index] = (sweep, rows)
            timings[cases[index]["label"]] = seconds
        per_sweep = {s: [] for s in SWEEPS}
        for index in sorted(results):
            sweep, rows = results[index]
            per_sweep[sweep].extend(rows)
        tables = {s: finalize(s, per_sweep[s]) for s in SWEEPS}
        figures = [pool.submit(FIGURES[s], tables[s], out / s) for s in SWEEPS]   # drawn while we write tables
        for s in SWEEPS:
            write_csv(tables[s], out / f"{s}.csv")
        ranges = ranges_table(tables, cfg)
        write_csv(ranges, out / "ranges.csv")
        write_csv(failure_table(tables), out / "failures.csv")
        for fut in figures:
            fut.result()
    write_readme(out, tables, ranges, cfg, args.quick)
    write_json(provenance(seed=cfg["seed"], parameters=dict(raw_cfg, quick=args.quick), timestamp=False),
               out / "provenance.json")
    timings["total"] = time.perf_counter() - t0
    write_json({"seconds": timings, "jobs": args.jobs}, out / "timings.json")
    return 0
