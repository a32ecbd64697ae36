"""Geometric aggregation (meshfree.solvers.aggregation), the 3D EFGM CG preconditioner: whole cubes on grids,
merged small bins on scattered nodes, prolongators that reproduce the rigid-body modes exactly with
orthonormal columns, a named error for rank-deficient aggregates, and CG solves that match the direct
solution with no more iterations than GAMG."""

import numpy as np
import pytest
import scipy.sparse as sp

from meshfree import efgm
from meshfree.solvers import aggregation
from meshfree.errors import NumericalError
from meshfree.solvers import iterative
from meshfree.solvers import linear
from meshfree.solvers import petsc
from meshfree.solvers import rigid_body


def grid(nx, ny, nz, h=0.5):
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    return ijk * h + np.array([1.0, -2.0, 0.5])


def test_grid_nodes_fall_into_whole_cubes_and_thin_layers_merge():
    """9 x 9 x 9 grid nodes: 27 cubes of 27 nodes. 10 x 9 x 9: the 10th layer (bins of 9 < 14 nodes) joins
    the 9 cubes next to it, which grow to 36 nodes. The spacing estimate is the grid spacing."""
    nodes = grid(9, 9, 9)
    assert aggregation.spacing(nodes) == pytest.approx(0.5, rel=1e-12)
    ids, n = aggregation.aggregate(nodes, 3 * 0.5, 14)
    assert n == 27 and np.all(np.bincount(ids) == 27)
    ids, n = aggregation.aggregate(grid(10, 9, 9), 3 * 0.5, 14)
    assert n == 27 and sorted(np.bincount(ids)) == [27] * 18 + [36] * 9


def test_scattered_nodes_aggregate_without_small_aggregates_and_reproduce_rigid_modes():
    """4000 random nodes in a ball: every aggregate has at least the minimum size, P @ B_coarse = B to 1e-12
    (rigid-body modes in P's range), P^T P = I, on every level of the hierarchy; the coarsest level is below
    COARSE_DOFS and each level coarsens by at least 4x."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(12000, 3))
    nodes = x[np.linalg.norm(x, axis=1) < 1.5][:4000]
    assert len(nodes) == 4000
    h = aggregation.spacing(nodes)
    ids, n = aggregation.aggregate(nodes, 3 * h, 14)
    assert np.bincount(ids).min() >= 14 and n < len(nodes) / 14
    B = rigid_body.rigid_body_modes(nodes).T.copy()
    levels = aggregation.hierarchy(nodes, B)
    assert len(levels) >= 1 and levels[-1].shape[1] < aggregation.COARSE_DOFS
    for k, P in enumerate(levels):
        assert P.shape[0] >= 4 * P.shape[1] and (k == 0 or levels[k - 1].shape[1] == P.shape[0])
        assert np.abs((P.T @ P).toarray() - np.eye(P.shape[1])).max() < 1e-12
    ids, n = aggregation.aggregate(nodes, 3 * h, 14)
    P, Bc = aggregation.tentative_prolongator(ids, n, B, 3)
    assert np.abs(P @ Bc - B).max() < 1e-12 * np.abs(B).max()
    assert np.abs((P.T @ P).toarray() - np.eye(P.shape[1])).max() < 1e-12


def test_rank_deficient_aggregates_are_named():
    """Nodes on a line cannot carry the six rigid-body modes; one node per aggregate has 3 DOFs < 6; a
    single node does not coarsen."""
    line = np.stack([np.linspace(0, 1, 30), np.zeros(30), np.zeros(30)], 1)
    B = rigid_body.rigid_body_modes(line).T
    with pytest.raises(NumericalError, match="rank-deficient"):
        aggregation.tentative_prolongator(np.zeros(30, dtype=np.int64), 1, B, 3)
    with pytest.raises(NumericalError, match="fewer than the 6"):
        aggregation.tentative_prolongator(np.arange(30), 30, B, 3)
    one = np.zeros((1, 3))
    with pytest.raises(NumericalError, match="do not coarsen"):
        aggregation.hierarchy(one, rigid_body.rigid_body_modes(one).T)


def test_galerkin_operators_are_the_block_products_on_every_level():
    """galerkin_operators: P^T A P on every level of a two-level hierarchy of grid nodes, from the BSR form
    of a random symmetric matrix with 3 x 3 blocks (node blocks (3, 6), then (6, 6)), equal to the plain
    product to 1e-13 with sorted rows; a prolongator whose columns are not whole 6-blocks takes the CSR
    product and gives the same."""
    nodes = grid(9, 9, 9)
    prolongators = aggregation.hierarchy(nodes, rigid_body.rigid_body_modes(nodes).T.copy(), coarse_dofs=10)
    assert len(prolongators) == 2
    n = 3 * len(nodes)
    R = sp.random(n, n, density=0.02, random_state=5, format="csr")
    A = (R + R.T + sp.identity(n)).tocsr()
    ref, P_all = [], None
    for P in prolongators:
        P_all = P if P_all is None else P_all @ P
        ref.append((P_all.T @ A @ P_all).toarray())
    got = iterative.galerkin_operators(A.tobsr(blocksize=(3, 3)), prolongators, 6)
    for C, D in zip(got, ref):
        assert sp.isspmatrix_csr(C) and C.has_sorted_indices
        assert np.abs(C.toarray() - D).max() <= 1e-13 * np.abs(D).max()
    odd = [prolongators[0][:, :-1]]                          # 6 * n_agg - 1 columns: no 6-blocks
    (C,) = iterative.galerkin_operators(A.tobsr(blocksize=(3, 3)), odd, 6)
    D = (odd[0].T @ A @ odd[0]).toarray()
    assert np.abs(C.toarray() - D).max() <= 1e-13 * np.abs(D).max()


def _block(h):
    from studies.performance.aggregation_3d import problem_scene
    model = efgm.discretize(problem_scene("block", h))
    A, b = model.system()
    return model.nodes, A.tocsr(), b


def test_aggregation_cg_solves_the_block_with_no_more_iterations_than_gamg(monkeypatch):
    """examples/cantilever_3d.toml at h = 0.25 (1275 DOFs; h = 0.2 2178): the default 3D preconditioner is
    the aggregation; CG reaches the direct solution to 1e-8 in no more iterations than GAMG (measured 39
    against 40 at h = 0.25); CG and the finest residual multiply with the SBAIJ copy, the finest SOR sweeps
    the BAIJ copy, the coarsest operator is P^T K P (1e-10). A rank-deficient hierarchy falls back to GAMG."""
    pytest.importorskip("petsc4py")
    nodes, A, b = _block(0.2)
    assert iterative.wide_3d(A, 3) and iterative.AMG_PC_WIDE_3D == "aggregation"
    ref, _ = linear.solve_linear(A, b, method="direct")
    its = {}
    for name in ("aggregation", "gamg", None):
        report = {}
        x = iterative.amg_cg_solve(A, b, nodes, 1e-10, report=report, preconditioner=name)
        assert x is not None and np.linalg.norm(x - ref) < 1e-8 * np.linalg.norm(ref)
        its[name] = (report["preconditioner"], report["iterations"])
    assert its[None] == its["aggregation"] and its["aggregation"][0] == "aggregation"
    assert its["aggregation"][1] <= its["gamg"][1], its
    info = {}
    linear.solve_linear(A, b, method="cg", nodes=nodes, info=info)
    assert info["solver"] == "cg_aggregation" and info["iterations"] == its["aggregation"][1]
    # operators: CG and the finest residual on SBAIJ, the finest SOR on BAIJ, coarse levels AIJ (P^T A P)
    from petsc4py import PETSc
    M = petsc.petsc_aij(A)
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    try:
        prolongators = aggregation.hierarchy(nodes, rigid_body.rigid_body_modes(nodes).T.copy())
        options = {k: v for k, v in iterative.amg_options(A, 3).items() if not k.startswith("pc_gamg_")}
        iterative.cg_configure(nodes, 1e-10, options, pc_type="aggregation", blocks=A, prefix="test_agg_",
                          prolongators=prolongators)(ksp, M, PETSc)
        pc = ksp.getPC()
        n = pc.getMGLevels()
        assert n == len(prolongators) + 1
        assert [m.getType() for m in ksp.getOperators()] == ["seqsbaij", "seqbaij"]
        assert [m.getType() for m in pc.getMGSmoother(n - 1).getOperators()] == ["seqsbaij", "seqbaij"]
        A_c = pc.getMGSmoother(0).getOperators()[0]
        P = prolongators[0]
        for Q in prolongators[1:]:
            P = P @ Q
        ref_c = (P.T @ A @ P).toarray()
        # copied out of PETSc: getDenseArray of a temporary convert("dense") is a view of memory freed with it
        indptr, indices, values = A_c.getValuesCSR()
        got = sp.csr_matrix((values, indices, indptr), shape=A_c.getSize()).toarray()
        assert A_c.getType() == "seqaij" and np.abs(got - ref_c).max() < 1e-10 * np.abs(ref_c).max()
    finally:
        ksp.destroy()
        M.destroy()

    def deficient(*args, **kwargs):
        raise NumericalError("aggregation: aggregate 0 is rank-deficient")
    monkeypatch.setattr(aggregation, "hierarchy", deficient)
    report = {}
    x = iterative.amg_cg_solve(A, b, nodes, 1e-10, report=report)
    assert report["preconditioner"] == "gamg" and report["iterations"] == its["gamg"][1]
    assert np.linalg.norm(x - ref) < 1e-8 * np.linalg.norm(ref)


def test_aggregation_diagnostic_compares_on_scattered_sphere_nodes():
    """studies/performance/aggregation_3d.py on the sphere (gmsh nodes of a curved shell, h = 0.5): both
    preconditioners converge to the same solution (1e-7: the penalty-clamped system is ill-conditioned)."""
    pytest.importorskip("petsc4py")
    from studies.performance.aggregation_3d import compare
    out = compare("sphere", 0.5, repeats=1)
    assert out["aggregation"]["ran"] == "aggregation" and out["gamg"]["ran"] == "gamg"
    assert out["difference"] < 1e-7, out


def test_aggregation_variants_diagnostic_runs_the_library_setup():
    """`python -m studies.performance.aggregation_3d --variants` on the block at h = 0.2 (2178 DOFs): its
    default variant is the library's solve (the same iterations as amg_cg_solve), every variant converges,
    the two-level variant has one coarse level, aggregates of 2 spacings make more coarse DOFs than of 3,
    and two SOR sweeps a level take fewer iterations than one."""
    pytest.importorskip("petsc4py")
    from studies.performance import aggregation_3d as diag
    nodes, A, b = _block(0.2)
    report = {}
    iterative.amg_cg_solve(A, b, nodes, 1e-10, report=report)
    out = diag.variants("block", 0.2)
    v = out["variants"]
    assert set(v) == set(diag.VARIANTS) and all(r["converged"] for r in v.values()), v
    assert v["default"]["iterations"] == report["iterations"]
    assert len(v["two levels (LU on the first coarse level)"]["coarse_dofs"]) == 1
    assert v["aggregates of 2 spacings"]["coarse_dofs"][0] > v["default"]["coarse_dofs"][0]
    assert v["two SOR sweeps a level"]["iterations"] < v["default"]["iterations"]
    # the smoothed prolongator keeps the rigid-body modes' coarse space: P_s has P's shape, more entries
    P = aggregation.hierarchy(nodes, rigid_body.rigid_body_modes(nodes).T.copy())[0]
    Ps = diag.smoothed_prolongator(P, A)
    assert Ps.shape == P.shape and Ps.nnz > 3 * P.nnz
    # (I - w D^-1 A) with w = 4 / (3 rho): its spectrum lies in [-1/3, 1), so it shrinks a random vector
    d = A.diagonal()
    x = np.random.default_rng(0).standard_normal(A.shape[0])
    y = diag.smoothed_prolongator(sp.csr_matrix(x[:, None]), A).toarray().ravel()
    norm = lambda v: np.linalg.norm(np.sqrt(d) * v)             # the D^1/2 norm, where the operator is symmetric
    assert norm(y) <= norm(x) * (1 + 1e-6) and norm(y) < 0.99 * norm(x), (norm(y), norm(x))
