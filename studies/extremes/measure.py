"""Measuring one run of the extremes study: solve, condition estimates, error norms against the exact
solution, the distance from a reference solution, and the failure columns of a run that did not finish."""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg.norm)

import meshfree
from meshfree.errors import NumericalError, SceneError
from meshfree.exact import error_norms, voigt_strain
from studies.extremes.common import COND_CAP, FAILURES, NA
from studies.extremes.scenes import cantilever_exact
from studies.output import REPO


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
            result = meshfree.backend(backend_name).solve(scene)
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
        result = meshfree.backend(backend_name).solve(scene)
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
