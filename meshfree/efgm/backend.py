"""Element-free Galerkin backend of the scene contract (Section II.B): the entry points.

``discretize(scene)`` builds the EFGM model: nodes, adaptive (and optionally material-aware)
influence domains, background-cell Gauss quadrature, K (Eq. 11), f, the essential-BC terms - penalty
K^b, R^b (Eq. 13-14), symmetric Nitsche, or Lagrange multipliers - and M, C (Eq. 10, 12) only when
the scene has ``[dynamics]``. ``solve(scene)`` solves the static problem (K + K^b) U = f + R^b with
:func:`meshfree.solvers.solve_linear` and checks it for zero-energy modes.
"""

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError, SceneError
from ..results import PhaseTimer, Result, peak_rss_mb
from ..scene.materials import stiffness_at
from ..solvers.checks import zero_energy_ratio
from ..solvers.linear import solve_linear
from ..solvers.rigid_body import check_rigid_body_modes
from ..trust import solve_warnings
from .assembly import stiffness_matrix
from .boundary import assemble_constraints, assemble_loads
from .interfaces import has_nitsche, interface_quadrature, interface_terms
from .model import EFGMModel, node_region_bits, support_radii
from .quadrature import boundary_order, check_quadrature_count, domain_quadrature


def discretize(scene, **overrides):
    """Build the EFGM model of ``scene`` (see :mod:`meshfree.efgm.backend`). Returns :class:`EFGMModel`."""
    scene = scene.with_overrides(**overrides)
    timer = PhaseTimer()
    dim = scene.dim
    with timer.phase("geometry"):
        nodes = scene.node_positions()
        if not np.all(scene.domain.contains(nodes)):
            bad = int(np.nonzero(~scene.domain.contains(nodes))[0][0])
            raise SceneError(f"node {bad} {nodes[bad]} lies outside the domain", key="discretization.nodes",
                             source=scene.source)
        qpts, qw = domain_quadrature(scene, nodes)
        check_quadrature_count(scene, len(nodes), len(qw))
        # every boundary (in a fixed order): the supports must cover where loads, constraints and
        # evaluations of the solution (contours, edge measurements) happen, not only the cell quadrature
        bpts = [scene.domain.boundary_quadrature(b, scene.discretization["spacing"], boundary_order(scene))[0]
                for b in scene.domain.boundary_names]
        iq = interface_quadrature(scene)
    with timer.phase("discretize"):
        e = scene.discretization["efgm"]
        node_bits = node_region_bits(scene, nodes) if e["visibility"] else None
        # the quadrature points' regions, found once: visibility, the material at each point and a
        # second evaluation of the shape functions all need them (point location in a gmsh mesh: the
        # bimaterial disc at 3164 DOFs spent ~0.02 s per call); without regions no array is kept
        qlabels = scene.region_index(qpts) if scene.regions else None
        sample = np.concatenate([qpts, nodes] + bpts)
        labels = None
        if node_bits is not None:
            labels = scene.region_index(sample) if qlabels is None else \
                np.concatenate([qlabels, scene.region_index(sample[len(qpts):])])
        if iq is not None:                        # the interface points, seen from each of their sides
            labels = np.concatenate([labels, iq[3][:, 0], iq[3][:, 1]])
            sample = np.concatenate([sample, iq[0], iq[0]])
        # the first check of the supports evaluates the shape functions at the quadrature points; their
        # values only for a mass matrix (body forces evaluate their own), K needs the gradients
        values = scene.is_dynamic
        radius, Phi, grads = support_radii(scene, nodes, sample, node_bits, n_shape=len(qpts), values=values,
                                           sample_labels=labels)
        model = EFGMModel(scene, nodes, radius, node_bits, timer)
        model.quadrature = (qpts, qw)
        if grads is None:                                 # the supports grew: evaluate with the final ones
            Phi, grads = model.shape(qpts, derivatives=True, values=values, labels=qlabels)
        entries = grads[0].nnz
    with timer.phase("assemble"):
        model.K = stiffness_matrix(grads, stiffness_at(scene, qpts, qlabels), qw)
        del grads                                         # freed before the loads, constraints and solve
        model.f = assemble_loads(scene, model)
        model.Kb, model.Rb, model.G, model.g = assemble_constraints(scene, model)
        if iq is not None:
            model.Kb = (model.Kb + interface_terms(scene, model, iq)).tocsr()
        if scene.is_dynamic:
            rho = scene.density_at(qpts, qlabels)
            Ms = (Phi.T @ sp.diags(rho * qw) @ Phi).tocsr()
            model.M = sp.kron(Ms, sp.identity(dim), format="csr")
            l1, l2 = scene.dynamics["rayleigh"]
            model.C = (l1 * model.M + l2 * model.K).tocsr()
    model.stats = {"backend": "efgm", "n_nodes": model.n_nodes, "dofs": model.dofs,
                   "n_quadrature": int(len(qw)), "nnz": int(model.K.nnz),
                   "mean_neighbours": float(entries / max(len(qw), 1)), "timings": timer.timings}
    return model


def check_zero_energy(model, v):
    """The :func:`zero_energy_ratio` of ``v``, the softest mode of the system K + K^b (None if no direct
    solve found it: CG solves), in the stiffness K alone; raises NumericalError below the scene's
    ``solver.zero_energy_ratio`` (default ZERO_ENERGY_RATIO; 0: never) - zero-energy modes beyond the
    rigid-body motions, which the quadrature under-integrates."""
    if v is None:
        return None
    ratio = zero_energy_ratio(float(v @ (model.K @ v)), model.K, v, model.nodes.shape[1])
    limit = model.scene.solver["zero_energy_ratio"]
    if ratio < limit:
        q = model.scene.discretization["efgm"]["quadrature"]
        raise NumericalError(
            f"the stiffness matrix has a zero-energy mode (strain / difference energy {ratio:.2g} < "
            f"solver.zero_energy_ratio = {limit:g}): the quadrature ({len(model.quadrature[1])} points for "
            f"{model.n_nodes} nodes, order {q['order']!r}, cells {q['cells']!r}) under-integrates K where it has "
            "fewer points than the nodes need (too low an order, or nodes clustered within a cell); raise "
            "discretization.efgm.quadrature.order or .cells")
    return ratio


def solve(scene, **overrides):
    """Static EFGM solve of ``scene``: returns :class:`meshfree.results.Result`.

    ``overrides`` change scene keys for this solve: a dotted path with ``__`` for ``.``
    (``discretization__efgm__dilation=2.5``) or a shortcut: spacing, nodes, jitter, seed, degree (FEM), the
    keys of discretization.efgm (basis, weight, support, dilation, adaptive, min_neighbours, visibility,
    interface, interface_beta, condition_limit, growth_factor, max_growth_steps) and
    quadrature_cells, quadrature_order, quadrature_scheme, quadrature_boundary_order, quadrature_mesh_cells.
    ``meshfree.scene.OVERRIDE_SHORTCUTS`` has the full list."""
    scene = scene.with_overrides(**overrides)
    scene.check_static()
    model = discretize(scene)
    timer = model.timer
    with timer.phase("solve"), model.system_in_place() as (A, b):
        check_rigid_body_modes(A, model.nodes, model.G)
        ran = {}
        soft = {} if model.scene.solver["zero_energy_ratio"] > 0 else None
        U, lam = solve_linear(A, b, model.G, model.g, model.scene.solver["method"], model.scene.solver["tolerance"],
                              nodes=model.nodes, info=ran, definite=True, definite_small=has_nitsche(model.scene),
                              soft_mode=soft)
    with timer.phase("solve"):                         # K is itself again
        if soft is not None and "vector" in soft and soft["vector"] is None:
            raise NumericalError("the zero-energy check failed: the inverse iteration for the softest mode over- "
                                 "or underflowed (moduli and loads near the float limits?); set "
                                 "solver.zero_energy_ratio = 0 to skip the check")
        ratio = check_zero_energy(model, None if soft is None else soft.get("vector"))
    with timer.phase("post"):
        stats = dict(model.stats)
        stats["zero_energy_ratio"] = ratio
        stats["solution_norm"] = float(np.linalg.norm(U))
        stats["solver"] = ran
        stats["peak_rss_mb"] = peak_rss_mb()
        stats["warnings"] = solve_warnings(model.scene, "efgm")
    return Result(model, U, stats, multipliers=lam)
