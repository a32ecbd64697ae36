"""CG preconditioned by multigrid with the rigid-body modes as near-null space: PETSc's GAMG (smoothed
aggregation) or the geometric aggregation of :mod:`.aggregation` for wide 3D rows, the options and
measurements behind them, block copies of K for the products, and the rules that stop a CG that
will not converge in time (give-up) or has stalled, so the caller falls back to the direct solve.
"""

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError
from . import aggregation
from .petsc import petsc_aij, petsc_solve, sorted_blocks
from .rigid_body import rigid_body_modes


AMG_MIN_NNZ = 15_000_000


# 3D EFGM (dilation 2: ~550-650 nonzeros per row): the direct solve's fill grows fast with the size, CG +
# geometric aggregation (meshfree.solvers.aggregation) converges in a flat 20-60 iterations on the clamped block of
# examples/cantilever_3d.toml and on the spherical shell of studies/tradeoff. Measured 2026-12-21, MUMPS /
# CG + aggregation, one process: block 1.6e6 nonzeros 0.26 / 0.44 s (44 iterations), 4.0e6 0.80 / 0.88 s
# (48), 8.1e6 3.6 / 2.5 s (51); shell 1.4e6 0.37 / 0.24 s (28), 3.7e6 1.6 / 0.56 s (23), 7.4e6 4.1 / 1.3 s
# (23). (The shell used to need 200-300 iterations under every AMG variant, which kept 3D direct up to
# 1.5e7 nonzeros: its polar quadrature cells were ~sqrt(2 h r) long, a quadrature defect since fixed in
# meshfree.scene.geometry.SphericalShell.) From AMG_TRY_NNZ_3D to AMG_MIN_NNZ_3D nonzeros, 3D EFGM ("auto") tries
# CG and gives up for the direct solve once the iteration count it projects exceeds CG_GIVE_UP_ITERATIONS
# (see :func:`give_up_test`): a penalty far stiffer than the default (alpha_factor 1e5 on the block: 140
# iterations, the residual falling fast and then slowly) gives up after CG_GIVE_UP_START iterations,
# having spent the AMG setup and those iterations; from AMG_MIN_NNZ_3D on CG runs to convergence (a CG
# that fails or stalls, CG_STALL_WINDOW, still falls back to the direct solve).
# studies/performance/solver_3d.py compares GAMG, BoomerAMG, Jacobi and SSOR with MUMPS on the shell.
AMG_MIN_NNZ_3D = 60_000_000
AMG_TRY_NNZ_3D = 4_000_000
CG_GIVE_UP_ITERATIONS = 150
CG_GIVE_UP_START = 20
CG_GIVE_UP_WINDOW = 10


# Every PETSc CG stops as stalled, and falls back to the direct solve, when its smallest residual so far has
# fallen less than CG_STALL_FACTOR times in the last CG_STALL_WINDOW iterations (instead of running to 2000
# iterations first). Worst reduction over 200 iterations, measured 2026-12-21 (running minimum of the true
# residual): converging slowly, 3D block nu = 0.4999 at 1.3e3 / 3.7e3 DOFs 21 / 9.6 (676 / 778 iterations),
# 2D cantilever nu = 0.4999 (plane strain) 894 (511); stalled, the 3D block with one Gauss point per cell
# (zero-energy modes; 3.7e3 DOFs) 1.0 (flat from ~100 iterations on), which the rule stops after 247
# iterations, and the 2D cantilever at nu = 0.499999 1.4 (not converged in 2000), stopped after 1222
# (its first 200-iteration window below 2x; after 503 with the plane-strain clamp values of the extremes
# study's cg sweep, results/extremes/cg.csv). (The Ritz values of CG's Lanczos process do not tell the
# two stalls apart: the smallest over the largest reaches 1e-7 on the under-integrated block and 3e-6 at
# nu = 0.499999, against 3e-4 at nu = 0.4999 - so the stall goes to the direct solve, whose zero-energy
# check names an under-integrated K.)
CG_STALL_WINDOW = 200
CG_STALL_FACTOR = 2.0


# GAMG options of the CG solve, measured on the cantilever (2e4 to 1.2e6 DOFs): aggregation threshold
# 0.02; every level smoothed by one symmetric SOR sweep (Richardson, one pre- and one post-smoothing
# step). That takes 16 CG iterations at every size against 22 with PETSc's Chebyshev/Jacobi smoother, and
# less time (3e5 DOFs: setup + solve 6.7 s against 8.5 s; 1.2e6 DOFs: 26.5 s against 29.3 s), because it
# needs no eigenvalue estimate either. Some coarse operators have zero diagonal entries, at which SOR
# fails with a zero pivot (Jacobi skips them): the levels' diagonal is shifted by AMG_SOR_SHIFT times the
# mean diagonal of the fine matrix, see amg_options.
AMG_OPTIONS = {"pc_gamg_threshold": 0.02, "mg_levels_ksp_type": "richardson", "mg_levels_ksp_max_it": 1,
               "mg_levels_pc_type": "sor", "mg_levels_pc_sor_symmetric": None}


AMG_SOR_SHIFT = 1e-12


# Wide 3D rows (WIDE_ROWS_3D nonzeros per row or more: EFGM, ~450-650 at dilation 2; P1 tetrahedra have
# ~40-80) take plain (unsmoothed) aggregation on the unsquared matrix graph: smoothing the prolongator (one
# more product with K) made GAMG's setup 35-45 % of setup + solve and bought no iterations. Same process,
# clamped block of examples/cantilever_3d.toml, setup + solve (iterations), smoothed vs plain: 1.5e4
# DOFs 6.6 s (56) vs 4.7 s (55); 5.6e4 DOFs 32.2 s (62) vs 22.6 s (61); 2e5 DOFs 135 s (65) vs 92 s (65);
# the spherical shell at 1.3e4 DOFs 16.4 s (246) vs 14.5 s (218). On 2D EFGM (~90 per row) it loses
# (7.5e4 DOFs: 15 -> 57 iterations, 2.6 s -> 4.9 s), so 2D and narrow rows (the P1 reference) keep
# AMG_OPTIONS. (PETSc >= 3.19 renames pc_gamg_square_graph to pc_gamg_aggressive_coarsening.)
AMG_OPTIONS_3D = {"pc_gamg_agg_nsmooths": 0, "pc_gamg_square_graph": 0}
WIDE_ROWS_3D = 200


# Wide 3D rows take CG + geometric aggregation (meshfree.solvers.aggregation: cubes of 3 node spacings, the
# rigid-body modes' QR per aggregate, PCMG with Galerkin coarse operators) instead of GAMG: it skips
# GAMG's graph step and its cubic aggregates take fewer iterations. Same process, setup + solve to a true
# residual of 1e-10, block of examples/cantilever_3d.toml, both on block copies of K:
# 1.5e4 DOFs 2.1 s (51 iterations) vs 2.4 s (55), 2e5 DOFs 40.1 s (58) vs 47.6 s (66), 3.1e5 DOFs 67.2 s
# (65) vs 82.0 s (80) (python -m studies.performance.aggregation_3d, 2026-12-17); with the coarse operators
# formed here and the finest residual on SBAIJ (aggregation_levels) 5.6e4 DOFs 8.65 s (56) vs 11.2 s (61),
# medians of 3, and 3.1e5 DOFs 65.2 s vs 93.5 s, once. On the scattered nodes of the penalty-clamped sphere
# (3.2e4 DOFs) both crawl: 26.5 s (348) vs 27.0 s (350). ICC(0) smoothing the finest level instead of SOR
# halves the iterations but its factorisation eats the gain at 2e5 DOFs (39.0 s vs 38.7 s; the measurements
# are in results/performance/README.md), so SOR stays.
AMG_PC_WIDE_3D = "aggregation"


def wide_3d(A, dim):
    """True for a 3D matrix with WIDE_ROWS_3D nonzeros per row or more (3D EFGM, not P1)."""
    return dim == 3 and A.nnz >= WIDE_ROWS_3D * max(A.shape[0], 1)


def amg_options(A, dim=2):
    """AMG_OPTIONS (with AMG_OPTIONS_3D for 3D matrices of WIDE_ROWS_3D nonzeros per row or more) with the
    SOR diagonal shift scaled to the matrix A (scipy.sparse)."""
    d = np.abs(A.diagonal())
    scale = float(d.mean()) if d.size and np.isfinite(d).all() and d.mean() > 0 else 1.0
    return {**AMG_OPTIONS, **(AMG_OPTIONS_3D if wide_3d(A, dim) else {}),
            "mg_levels_pc_sor_diagonal_shift": AMG_SOR_SHIFT * scale}


# The finest level's SOR sweeps a copy of K without its weak blocks: 3 x 3 blocks K_IJ with |K_IJ|_F below
# SMOOTHER_DROP sqrt(|K_II|_F |K_JJ|_F). A 3D EFGM row's blocks fall in two groups (3D block at 5.6e4
# DOFs): 27 % at 1e-8 to 1e-6 (node pairs whose supports overlap only in a thin lens near both edges, where
# the weight functions vanish) and the rest above 1e-4, 0.2 % between. Dropping the first group cut a
# symmetric sweep from 43.4 to 32.5 ms and left CG's iterations at 56 (same process, 2026-12-18). CG and
# the multigrid residuals keep the whole K, so the solution is that of K to the same tolerance; only the
# smoother changes, by at most SMOOTHER_DROP times the blocks in a row relative to the diagonal blocks
# (1.5e-4 on the 3D block), which keeps the smoother convergent (its M + M^T - K stays positive definite).
SMOOTHER_DROP = 1e-5
BLOCK_COPY_BLOCKS = 1 << 16       # blocks handed to PETSc at a time (4.7 MB of values in 3D)


def petsc_block_copies(S, bs, drop=SMOOTHER_DROP):
    """PETSc copies of the CSR matrix S (n x n, n a multiple of bs, symmetric; or its BSR form with bs x bs
    blocks) in bs x bs block storage, from scipy's BSR form: SBAIJ (the upper block triangle, every block) and
    BAIJ without the weak blocks, for the smoother: |S_IJ|_F < drop sqrt(|S_II|_F |S_JJ|_F) (``drop`` 0 keeps
    every block; blocks in a row or column without a diagonal block are kept). Both are preallocated and filled
    BLOCK_COPY_BLOCKS blocks at a time, so no masked copy of the whole BSR form is made: against one masked copy
    per matrix handed over whole, the same time in recycled memory (5.6e4 DOFs: 0.89 s against 0.84 s) and less
    in a fresh process (2e5 DOFs: 7.1 s against 9.5 s, and 2.8 GB more peak memory against 3.9 GB; 2026-12-18).
    PETSc's MatConvert from AIJ took 3.5 s at 5.6e4 DOFs. Returns (BAIJ, SBAIJ)."""
    from petsc4py import PETSc
    B = S if sp.isspmatrix_bsr(S) and S.blocksize == (bs, bs) else sp.csr_matrix(S).tobsr(blocksize=(bs, bs))
    it = PETSc.IntType
    n_blocks = B.shape[0] // bs
    row = np.repeat(np.arange(n_blocks, dtype=it), np.diff(B.indptr))
    columns = B.indices.astype(it)
    upper = columns >= row
    if drop > 0:
        sq = np.einsum("kij,kij->k", B.data, B.data)                       # |S_IJ|_F^2
        diag = np.zeros(n_blocks)
        on = columns == row
        diag[row[on]] = np.sqrt(sq[on])
        keep = sq >= drop ** 2 * diag[row] * diag[columns]
        del sq, on, diag
    else:
        keep = np.ones(len(columns), dtype=bool)
    Mb = PETSc.Mat().createBAIJ(size=B.shape, bsize=bs, nnz=np.bincount(row[keep], minlength=n_blocks).astype(it),
                                comm=PETSc.COMM_SELF)
    Ms = PETSc.Mat().createSBAIJ(size=B.shape, bsize=bs, nnz=np.bincount(row[upper], minlength=n_blocks).astype(it),
                                 comm=PETSc.COMM_SELF)
    for M in (Mb, Ms):
        M.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
    r0 = 0
    while r0 < n_blocks:
        r1 = int(np.searchsorted(B.indptr, B.indptr[r0] + BLOCK_COPY_BLOCKS, side="right")) - 1
        r1 = min(max(r1, r0 + 1), n_blocks)
        s, e = B.indptr[r0], B.indptr[r1]
        local, rows = row[s:e] - r0, np.arange(r0, r1, dtype=it)
        for M, mask in ((Mb, keep[s:e]), (Ms, upper[s:e])):
            ptr = np.zeros(r1 - r0 + 1, dtype=it)
            np.cumsum(np.bincount(local[mask], minlength=r1 - r0), out=ptr[1:])
            M.setValuesBlockedIJV(ptr, columns[s:e][mask], B.data[s:e][mask].reshape(-1), rowmap=rows)
        r0 = r1
    Mb.assemble()
    Ms.assemble()
    return Mb, Ms


def _block_fine_level(ksp, S, M, PETSc):
    """CG's products on an SBAIJ copy of S and the finest GAMG level smoothed on a BAIJ copy without the weak
    blocks (point-block SOR on dim x dim blocks; :func:`petsc_block_copies`); GAMG's setup keeps the AIJ matrix M
    (it needs AIJ). For the 3D EFGM rows (~600 nonzeros), block storage reads one column index per 3 x 3 block
    instead of one per entry, and SBAIJ half the entries: at 5.6e4 DOFs a product took 35 ms in AIJ, 33 ms in
    BAIJ and 21 ms in SBAIJ, a symmetric SOR sweep 79 ms in AIJ and 41-56 ms in BAIJ; the CG solve after the
    setup fell from 13.3 s to 7.8 s for the same 61 iterations (same process, 2026-12-17). PETSc's BAIJ SOR has
    no diagonal shift, so the finest level (positive diagonal, as K is SPD) drops the coarse levels'
    AMG_SOR_SHIFT."""
    Mb, Ms = petsc_block_copies(S, M.getBlockSize())
    try:
        Ms.setOption(PETSc.Mat.Option.SPD, True)
        ksp.setOperators(Ms, M)
        ksp.setUp()
        pc = ksp.getPC()
        pc.getMGSmoother(pc.getMGLevels() - 1).setOperators(Mb, Mb)
        _unshift_finest_sor(pc, PETSc)
    finally:                     # the KSP holds its own references
        Mb.destroy()
        Ms.destroy()


def _unshift_finest_sor(pc, PETSc):
    """Zero diagonal shift for the SOR of the finest level of the set-up multigrid ``pc``, which sweeps a
    BAIJ copy (PETSc's BAIJ SOR has no shift); the coarser levels keep AMG_SOR_SHIFT."""
    spc = pc.getMGSmoother(pc.getMGLevels() - 1).getPC()
    key = f"{spc.getOptionsPrefix()}pc_sor_diagonal_shift"
    opts = PETSc.Options()
    opts[key] = 0.0
    try:
        spc.setFromOptions()
    finally:
        opts.delValue(key)


def set_rigid_body_near_null_space(M, nodes, PETSc, modes=None):
    """Block size dim and the rigid-body modes of ``nodes`` (``modes``, if already computed:
    :func:`rigid_body_modes`) as near-null space of the PETSc matrix M."""
    M.setBlockSize(np.asarray(nodes).shape[1])
    modes = rigid_body_modes(nodes) if modes is None else modes
    vecs = [PETSc.Vec().createWithArray(np.ascontiguousarray(v)) for v in modes]
    M.setNearNullSpace(PETSc.NullSpace().create(vectors=vecs))


def give_up_test(rtol, max_projected=None, start=CG_GIVE_UP_START, window=CG_GIVE_UP_WINDOW, dtol=1e4,
                 stall_window=CG_STALL_WINDOW, stall_factor=CG_STALL_FACTOR):
    """A KSP convergence test (petsc4py callback) on the residual norms |r_k| (zero initial guess, so
    |r_0| = |b|): converged when |r_k| <= rtol |r_0|, diverged on NaN/inf, |r_k| > dtol |r_0| or the
    KSP's maximum iterations, as PETSc's default test; "diverged" (max iterations) when the smallest
    residual so far has fallen less than ``stall_factor`` times in the last ``stall_window`` iterations
    (a stalled CG, see CG_STALL_WINDOW); and with ``max_projected``, from iteration ``start`` on, as soon as
    k plus the iterations left at the rate of the last ``window`` iterations,
    log(rtol |r_0| / |r_k|) / log((|r_k| / |r_{k - window}|)^(1 / window)), exceeds ``max_projected``
    (a stalled residual projects infinitely many)."""
    from petsc4py import PETSc
    R = PETSc.KSP.ConvergedReason
    norms, best = [], []

    def test(ksp, its, rnorm):
        norms.append(float(rnorm))
        best.append(min(best[-1], norms[-1]) if best else norms[-1])
        r0 = norms[0]
        if not np.isfinite(rnorm):
            return R.DIVERGED_NANORINF
        if rnorm <= rtol * r0:
            return R.CONVERGED_RTOL
        if rnorm > dtol * r0:
            return R.DIVERGED_DTOL
        if its >= ksp.getTolerances()[3]:
            return R.DIVERGED_MAX_IT
        if stall_window and len(best) > stall_window and best[-1] * stall_factor > best[-1 - stall_window]:
            return R.DIVERGED_MAX_IT
        if max_projected is not None and its >= start and len(norms) > window:
            ratio = rnorm / norms[-1 - window]
            left = np.inf if ratio >= 1 else np.log(rtol * r0 / rnorm) / (np.log(ratio) / window)
            if its + left > max_projected:
                return R.DIVERGED_MAX_IT
        return R.ITERATING

    return test


def galerkin_operators(B, prolongators, k):
    """Coarse operators P^T A P of a hierarchy (finest first), A = B (BSR) on the finest level, as scipy
    BSR products in node blocks: (bs, k) blocks of the finest prolongator, (k, k) below, k the
    near-null-space modes per node (a prolongator whose columns are not whole k-blocks takes the CSR
    product). At 5.6e4 DOFs (3D block) the finest took 0.18 s, against 0.64 s for scipy's CSR product and
    0.76 s for PETSc's PtAP on AIJ (2026-12-18, same process). Returns the operators as CSR, sorted rows,
    coarsest last."""
    out, A = [], B
    for P in prolongators:
        r = A.blocksize[0] if sp.isspmatrix_bsr(A) else 1
        if P.shape[0] % r == 0 and P.shape[1] % k == 0 and r > 1:
            Pb = P.tobsr(blocksize=(r, k))
            A = sorted_blocks(Pb.T @ sorted_blocks(A @ Pb))
        else:
            A = sp.csr_matrix(P.T @ (A @ P))
        C = A.tocsr()
        C.sort_indices()
        out.append(C)
    return out


def aggregation_levels(ksp, M, S, prolongators, PETSc, opts, prefix):
    """PCMG on scipy ``prolongators`` (finest first; len + 1 levels, PETSc's level 0 the coarsest) with the
    Galerkin coarse operators P^T A P computed here, so PCMG's own Galerkin step (which needs the finest
    operator in AIJ) is off. With S (scipy CSR, else None) the coarse operators are scipy block products
    from S's BSR form (:func:`galerkin_operators`) and the finest level runs on block copies of it: CG and
    the finest residual multiply with SBAIJ, SOR sweeps the BAIJ copy without the weak blocks
    (:func:`petsc_block_copies`; point-block SOR, no diagonal shift: K is SPD). Without S, PETSc's PtAP on
    the AIJ matrix M. Against PCMG's Galerkin on AIJ, where the finest residual stays on AIJ, setup +
    solve took 9.3 s against 10.5 s for the same 56 iterations (3D block, 5.6e4 DOFs, medians of 3, same
    process, 2026-12-17). The caller zeroes the finest level's SOR shift after the set-up
    (:func:`_unshift_finest_sor`)."""
    interps = [petsc_aij(P) for P in prolongators]
    coarse, copies = [], []
    try:
        if S is not None:
            bs = M.getBlockSize()
            B = sp.csr_matrix(S).tobsr(blocksize=(bs, bs))
            modes = bs * (bs + 1) // 2                 # rigid-body modes per node: the prolongators' column blocks
            coarse = [petsc_aij(C) for C in galerkin_operators(B, prolongators, modes)]
            fine_p, fine_a = copies = list(petsc_block_copies(B, bs))     # BAIJ, SBAIJ
            fine_a.setOption(PETSc.Mat.Option.SPD, True)
            del B
        else:
            current = fine_a = fine_p = M
            for Pm in interps:
                current = current.ptap(Pm)
                coarse.append(current)
        ksp.setOperators(fine_a, fine_p)
        pc = ksp.getPC()
        pc.setType("mg")
        n = len(interps) + 1
        pc.setMGLevels(n)
        opts[f"{prefix}pc_mg_galerkin"] = "none"
        opts[f"{prefix}mg_coarse_pc_type"] = "lu"
        for level, Pm in enumerate(reversed(interps)):
            pc.setMGInterpolation(level + 1, Pm)
        for level, A_l in enumerate(reversed(coarse)):           # the coarse levels, coarsest first
            pc.getMGSmoother(level).setOperators(A_l, A_l)
        pc.getMGSmoother(n - 1).setOperators(fine_a, fine_p)
    finally:                                # the PC holds its own references
        for obj in interps + coarse + copies:
            obj.destroy()


def cg_configure(nodes, tol, options, pc_type="gamg", prefix="mfbench_amg_", max_it=2000, blocks=None,
                 give_up=None, prolongators=None, modes=None, stall_window=CG_STALL_WINDOW):
    """A ``configure`` for :func:`petsc_solve`: CG with the PC ``pc_type`` and the PETSc ``options``
    (keys without prefix) under ``prefix``, the rigid-body near-null space of ``nodes`` (if given),
    relative tolerance ``tol`` on the true residual |b - A x| / |b| (PETSc's CG default, the preconditioned
    residual, ran 40 iterations to 9e-8 true residual on the 3D cantilever at 1.5e4 DOFs and reached 6e-7 at
    3.1e5 DOFs, near solve_linear's 1e-6 rejection: the penalty rows dominate the true residual and the
    preconditioner hides them; the true residual to 1e-10 took 56 there and 15 instead of 16 in 2D). The
    matrix is flagged SPD (CG assumes it anyway), which spares GAMG symmetrising its graph. With ``blocks``
    (the scipy CSR matrix of M; GAMG or aggregation), CG and the finest level run on block copies of it
    (:func:`_block_fine_level`, :func:`aggregation_levels`). CG stops early, unconverged, when it stalls
    (over ``stall_window`` iterations; 0: never), and with ``give_up`` (iterations)
    when it projects more (:func:`give_up_test`). ``pc_type="aggregation"`` is PCMG
    on ``prolongators`` (scipy, finest first; :func:`meshfree.solvers.aggregation.hierarchy`) with Galerkin coarse
    operators, the smoothers of ``options`` and LU on the coarsest level. ``modes``: the rigid-body modes
    of ``nodes`` if the caller has them (:func:`rigid_body_modes`)."""
    def configure(ksp, M, PETSc):
        M.setOption(PETSc.Mat.Option.SPD, True)
        if nodes is not None:
            set_rigid_body_near_null_space(M, nodes, PETSc, modes)
        ksp.setOptionsPrefix(prefix)
        opts = PETSc.Options()
        for key, value in options.items():
            opts[f"{prefix}{key}"] = value
        ksp.setType("cg")
        if pc_type == "aggregation":
            aggregation_levels(ksp, M, blocks, prolongators, PETSc, opts, prefix)
        else:
            ksp.setOperators(M)
            ksp.getPC().setType(pc_type)
        ksp.setTolerances(rtol=tol, atol=0.0, max_it=max_it)
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setFromOptions()
        ksp.setConvergenceTest(give_up_test(tol, give_up, stall_window=stall_window))
        if pc_type == "aggregation":
            ksp.setUp()
            if blocks is not None:
                _unshift_finest_sor(ksp.getPC(), PETSc)
        elif blocks is not None and pc_type == "gamg":
            _block_fine_level(ksp, blocks, M, PETSc)

    return configure


def amg_cg_solve(A, b, nodes, tol, report=None, give_up=None, preconditioner=None):
    """CG + multigrid (PETSc) with the rigid-body near-null space; None if unavailable, not converged or
    given up (``give_up``: see :func:`cg_configure`). ``preconditioner`` "gamg" or "aggregation"
    (geometric aggregation of ``nodes``, :mod:`meshfree.solvers.aggregation`); default: "aggregation" for wide 3D
    rows (:func:`wide_3d`), else "gamg". Aggregation falls back to GAMG on a rank-deficient aggregate.
    ``report`` also gets the preconditioner that ran."""
    dim = 2 if nodes is None else np.asarray(nodes).shape[1]
    wide = nodes is not None and wide_3d(A, dim)
    blocks = A if wide else None
    if preconditioner is None:
        preconditioner = AMG_PC_WIDE_3D if wide else "gamg"
    prolongators = modes = None
    if preconditioner == "aggregation":
        modes = rigid_body_modes(nodes)
        try:
            prolongators = aggregation.hierarchy(nodes, modes.T.copy())
        except NumericalError:
            preconditioner = "gamg"
    options = amg_options(A, dim)
    if preconditioner == "aggregation":
        options = {k: v for k, v in options.items() if not k.startswith("pc_gamg_")}
    if report is not None:
        report["preconditioner"] = preconditioner
    configure = cg_configure(nodes, tol, options, pc_type=preconditioner, blocks=blocks, give_up=give_up,
                             prefix="mfbench_agg_" if preconditioner == "aggregation" else "mfbench_amg_",
                             prolongators=prolongators, modes=modes)
    return petsc_solve(A, b, configure, accept=lambda reason: reason > 0, report=report)
