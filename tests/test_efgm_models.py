"""EFGM models beyond the cantilever: mass/damping only for dynamic scenes, the pressurised thick
cylinder (annulus, Lame solution), 3D spherical shell under pressure, and the material interface."""

import numpy as np
import pytest

import meshfree
from meshfree.exact import error_norms, lame_cylinder, lame_sphere
from meshfree.solvers import checks
from meshfree.solvers import iterative
from meshfree.solvers import linear


def plate(dynamics=None, **disc):
    raw = {"name": "plate", "dim": 2, "geometry": {"kind": "rectangle", "origin": [1e3, -5e2], "size": [2.0, 1.0]},
           "materials": [{"model": "isotropic", "E": 10.0, "nu": 0.3, "density": 2.5}],
           "constraints": [{"boundary": "left"}],
           "discretization": dict({"spacing": 0.2}, **disc)}
    if dynamics:
        raw["dynamics"] = dynamics
    return meshfree.Scene.from_dict(raw)


def test_static_scene_has_no_mass_or_damping():
    m = meshfree.discretize(plate())
    assert m.M is None and m.C is None


def test_mass_matrix_sums_to_rho_area_and_rayleigh():
    m = meshfree.discretize(plate(dynamics={"rayleigh": [0.5, 0.02]}))
    # partition of unity: sum_IJ of one component block = int rho * 1 * 1 = rho |Omega|
    ones = np.zeros(m.dofs)
    ones[0::2] = 1.0
    assert abs(ones @ (m.M @ ones) - 2.5 * 2.0) < 1e-10 * 5.0
    assert abs(m.C - (0.5 * m.M + 0.02 * m.K)).max() < 1e-12 * abs(m.C).max()
    assert abs(m.M - m.M.T).max() < 1e-14 * abs(m.M).max()


def lame(p_in, ri, ro, E, nu):
    return lame_cylinder(p_in, ri, ro, E, nu)


def annulus_scene(h, basis="linear"):
    return meshfree.Scene.from_dict({
        "name": "cylinder", "dim": 2, "plane": "strain",
        "geometry": {"kind": "annulus", "center": [0.0, 0.0], "inner_radius": 1.0, "outer_radius": 2.0},
        "materials": [{"model": "isotropic", "E": 1000.0, "nu": 0.3}],
        "loads": [{"kind": "pressure", "boundary": "inner", "value": 10.0}],
        # the exact solution is prescribed weakly on the outer boundary (removes rigid modes)
        "constraints": [{"boundary": "outer", "method": "nitsche",
                         "value": [lambda p, t: lame(10.0, 1.0, 2.0, 1000.0, 0.3)[0](p)[:, 0],
                                   lambda p, t: lame(10.0, 1.0, 2.0, 1000.0, 0.3)[0](p)[:, 1]]}],
        "discretization": {"spacing": h, "efgm": {"basis": basis, "quadrature": {"scheme": "conforming"}}}})


def test_pressurised_cylinder_converges():
    u, strain = lame(10.0, 1.0, 2.0, 1000.0, 0.3)
    hs = [0.2, 0.1, 0.05]
    errs = []
    for h in hs:
        scene = annulus_scene(h)
        c = scene.materials["all"].stiffness(None)
        pts, w = scene.domain.conforming_quadrature(0.05, 5)
        errs.append(error_norms(meshfree.solve(scene), u, strain, c, pts, w))
    en_rate = np.polyfit(np.log(hs), np.log([e["energy"] for e in errs]), 1)[0]
    l2_rate = np.polyfit(np.log(hs), np.log([e["l2"] for e in errs]), 1)[0]
    assert en_rate > 0.9 and errs[-1]["energy"] < 2e-2, (en_rate, errs[-1])
    assert l2_rate > 1.8 and errs[-1]["l2"] < 2e-3, (l2_rate, errs[-1])


def test_quadratic_basis_reproduces_quadratic_patch():
    """Quadratic basis, body force of a quadratic field: u = (x^2, x*y) has constant body force."""
    E, nu = 1.0, 0.25
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    # div sigma for u = (x^2, xy): u_x,xx = 2; u_y,xy = 1 -> b = -[(lam+2mu)*2 + (lam+mu)*1 ... ] computed below
    bx = -((lam + 2 * mu) * 2 + mu * 0 + (lam + mu) * 1)
    by = -(0.0)
    value = ["x*x", "x*y"]
    scene = meshfree.Scene.from_dict({
        "name": "qpatch", "dim": 2, "plane": "strain",
        "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [1.0, 1.0]},
        "materials": [{"model": "isotropic", "E": E, "nu": nu}],
        "loads": [{"kind": "body_force", "value": [bx, by]}],
        "constraints": [{"boundary": b, "value": value, "method": "lagrange"} for b in ("left", "right", "bottom", "top")],
        "discretization": {"spacing": 0.125, "efgm": {"basis": "quadratic", "dilation": 3.0,
                                                      "quadrature": {"scheme": "conforming", "order": 6}}}})
    r = meshfree.solve(scene)
    X = scene.domain.sample_points(200)
    exact = np.stack([X[:, 0] ** 2, X[:, 0] * X[:, 1]], 1)
    assert np.abs(r.displacement(X) - exact).max() < 1e-4     # quadrature-limited; measured 3.7e-5


def test_visibility_restricts_neighbours_to_own_material():
    scene = meshfree.Scene.from_dict({
        "name": "bimaterial", "dim": 2,
        "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]},
        "regions": [{"name": "left", "box": [[0.0, 1.0], [0.0, 1.0]]}],
        "materials": [{"region": "left", "model": "isotropic", "E": 1.0, "nu": 0.3},
                      {"model": "isotropic", "E": 5.0, "nu": 0.3}],
        "constraints": [{"boundary": "left"}],
        "loads": [{"kind": "traction", "boundary": "right", "value": [0.1, 0.0]}],
        "discretization": {"spacing": 0.1, "efgm": {"visibility": True, "dilation": 2.5}}})
    m = meshfree.discretize(scene)
    pts = np.array([[0.95, 0.5], [1.05, 0.5]])
    Phi = m.interpolation(pts).tocsr()
    left_cols = Phi[0].indices
    right_cols = Phi[1].indices
    assert np.all(m.nodes[left_cols, 0] <= 1.0 + 1e-12)
    assert np.all(m.nodes[right_cols, 0] >= 1.0 - 1e-12)
    assert abs(Phi.sum(axis=1) - 1).max() < 1e-12


def test_spherical_shell_under_pressure_3d():
    """3D: thick spherical shell, internal pressure, exact Lame displacement prescribed (Nitsche) outside,
    conforming quadrature in polar-angle bands. Rates fitted over three spacings (measured: energy 1.34,
    L2 2.26; errors at h = 0.25 0.0905 and 0.0051). With cells of equal cos(theta), whose polar caps
    are ~sqrt(2 h r) long, the errors grew from h = 0.38 to 0.2 (L2 0.018 -> 0.044)."""
    u, strain = lame_sphere(10.0, 1.0, 2.0, 1000.0, 0.3)
    errs = []
    hs = np.array([0.5, 0.35, 0.25])
    for h in hs:
        scene = meshfree.Scene.from_dict({
            "name": "shell", "dim": 3,
            "geometry": {"kind": "spherical_shell", "center": [0.0, 0.0, 0.0], "inner_radius": 1.0, "outer_radius": 2.0},
            "materials": [{"model": "isotropic", "E": 1000.0, "nu": 0.3}],
            "loads": [{"kind": "pressure", "boundary": "inner", "value": 10.0}],
            "constraints": [{"boundary": "outer", "method": "nitsche",
                             "value": [lambda p, t, k=k: u(p)[:, k] for k in range(3)]}],
            "discretization": {"spacing": float(h), "efgm": {"quadrature": {"scheme": "conforming", "order": 3}}}})
        c = scene.materials["all"].stiffness(None)
        pts, w = scene.domain.conforming_quadrature(0.3, 3)
        errs.append(error_norms(meshfree.solve(scene), u, strain, c, pts, w))
    rate_energy = np.polyfit(np.log(hs), np.log([e["energy"] for e in errs]), 1)[0]
    rate_l2 = np.polyfit(np.log(hs), np.log([e["l2"] for e in errs]), 1)[0]
    assert rate_energy > 1.0 and rate_l2 > 1.8, (rate_energy, rate_l2, errs)
    assert errs[-1]["energy"] < 0.1 and errs[-1]["l2"] < 0.006, errs[-1]


def test_amg_cg_solver_matches_direct_and_rigid_modes_are_null():
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from scenes import cantilever
    from meshfree.solvers.rigid_body import rigid_body_modes
    direct = meshfree.solve(cantilever(spacing=1.0).with_overrides(solver__method="direct"))
    cg = meshfree.solve(cantilever(spacing=1.0).with_overrides(solver__method="cg"))
    assert np.linalg.norm(cg.U - direct.U) < 1e-8 * np.linalg.norm(direct.U)
    K = direct.model.K
    for mode in rigid_body_modes(direct.model.nodes):
        assert np.abs(K @ mode).max() < 1e-9 * abs(K).max() * np.abs(mode).max()


def test_petsc_matrix_shares_sorted_arrays_and_multiplies_like_scipy():
    """petsc_aij hands PETSc the CSR arrays without a copy, sorting unsorted rows in place first: the
    product equals scipy's to rounding for an unsorted input, and a change to the shared values shows."""
    pytest.importorskip("petsc4py")
    from petsc4py import PETSc
    from meshfree.solvers.petsc import petsc_aij
    rng = np.random.default_rng(2)
    import scipy.sparse as sp
    A = (sp.random(80, 80, 0.1, format="csr", random_state=3) + sp.eye(80, format="csr")).tocsr()
    perm = [rng.permutation(np.arange(a, b)) for a, b in zip(A.indptr[:-1], A.indptr[1:])]
    order = np.concatenate(perm)
    A = sp.csr_matrix((A.data[order], A.indices[order], A.indptr), shape=A.shape)   # rows shuffled
    assert not A.has_sorted_indices
    ref = A.copy()
    M = petsc_aij(A)
    x = rng.standard_normal(80)
    X, Y = M.createVecs()
    X.setArray(x)
    M.mult(X, Y)
    assert np.allclose(Y.getArray(), ref @ x, rtol=0, atol=1e-13 * np.abs(ref @ x).max())
    A.data *= 2.0                                                   # shared, not copied
    M.mult(X, Y)
    assert np.allclose(Y.getArray(), 2 * (ref @ x), rtol=0, atol=1e-13 * np.abs(ref @ x).max())
    M.destroy()


@pytest.mark.parametrize("dim", [2, 3])
def test_amg_cg_path_itself_converges(dim):
    """solve_linear falls back to the direct solve when CG + GAMG fails, so a broken AMG path would hide
    behind it: call the CG path itself (SSOR-smoothed levels, whose zero coarse diagonals need the shift)
    and compare with the direct solve."""
    pytest.importorskip("petsc4py")
    from meshfree.solvers.iterative import amg_cg_solve
    from meshfree.efgm import discretize
    from meshfree.solvers.linear import solve_linear
    if dim == 2:
        import sys
        from pathlib import Path
        sys.path.insert(0, str(Path(__file__).parent))
        from scenes import cantilever
        scene = cantilever(spacing=0.5)                   # 4850 DOFs: fails with a zero pivot unshifted
    else:
        scene = meshfree.Scene.from_dict({
            "name": "box", "dim": 3, "geometry": {"kind": "box", "origin": [0, 0, 0], "size": [2.0, 1.0, 1.0]},
            "materials": [{"model": "isotropic", "E": 1000.0, "nu": 0.3}],
            "loads": [{"kind": "traction", "boundary": "xmax", "value": [0.0, 0.0, -1.0]}],
            "constraints": [{"boundary": "xmin", "value": [0.0, 0.0, 0.0]}],
            "discretization": {"spacing": 0.34, "efgm": {"quadrature": {"scheme": "conforming", "order": 2}}}})
    model = discretize(scene)
    A, b = model.system()
    x = amg_cg_solve(A, b, model.nodes, 1e-10)
    assert x is not None                                  # converged, no fallback
    ref, _ = solve_linear(A, b, method="direct")
    assert np.linalg.norm(x - ref) < 1e-7 * np.linalg.norm(ref)


def test_solver_record_names_what_ran_and_the_fallback():
    """stats["solver"] says which solver produced the solution: CG + GAMG with its iteration count, the
    direct solve with none, and a CG that fails (an indefinite matrix) falls back to MUMPS, marked so."""
    pytest.importorskip("petsc4py")
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from scenes import cantilever
    from meshfree.solvers.linear import solve_linear
    cg = meshfree.solve(cantilever(spacing=1.0).with_overrides(solver__method="cg")).stats["solver"]
    assert cg["requested"] == "cg" and cg["solver"] == "cg_gamg" and not cg["fallback"]
    assert 5 <= cg["iterations"] <= 40 and cg["relative_residual"] < 1e-8
    direct = meshfree.solve(cantilever(spacing=1.0).with_overrides(solver__method="direct"))
    assert direct.stats["solver"]["solver"] == "mumps" and direct.stats["solver"]["iterations"] == 0
    A, b = direct.model.system()
    import scipy.sparse as sp
    sigma = float(np.median(A.diagonal()))
    S = (A - sigma * sp.identity(A.shape[0], format="csr")).tocsr()   # symmetric indefinite
    info = {}
    x, _ = solve_linear(S, b, method="cg", nodes=direct.model.nodes, info=info)
    assert info["requested"] == "cg" and info["fallback"] and info["solver"] == "mumps"
    assert np.linalg.norm(S @ x - b) <= 1e-8 * np.linalg.norm(b)


def test_system_in_place_equals_the_copy_and_restores_k_bit_for_bit():
    """The static solve adds K^b into K's own arrays (no 2 GB copy at 2e6 DOFs): inside the context the
    system is exactly K + K^b of system(), afterwards K is exactly what it was; a K^b outside K's
    pattern falls back to the copy, and the solve is unchanged (cantilever, penalty clamp)."""
    import sys
    from pathlib import Path
    import scipy.sparse as sp
    sys.path.insert(0, str(Path(__file__).parent))
    from scenes import cantilever
    from meshfree.efgm.assembly import _pattern_positions
    from meshfree.efgm import discretize
    model = discretize(cantilever(spacing=1.0))
    ref_A, ref_b = model.system()
    K0 = model.K.copy()
    K0.sort_indices()
    with model.system_in_place() as (A, b):
        assert A is model.K and model.Kb.nnz > 0
        assert (A != ref_A).nnz == 0 and np.array_equal(b, ref_b)
    model.K.sort_indices()
    assert np.array_equal(model.K.indptr, K0.indptr) and np.array_equal(model.K.indices, K0.indices)
    assert np.array_equal(model.K.data, K0.data)                  # restored exactly, not K + Kb - Kb
    n = model.K.shape[0]
    outside = sp.csr_matrix(([1.0], ([0], [n - 1])), shape=(n, n))  # far corner: not coupled in K
    assert _pattern_positions(model.K, outside) is None
    model.Kb = model.Kb + outside
    with model.system_in_place() as (A, b):
        assert A is not model.K and abs(A[0, n - 1] - 1.0) < 1e-15
    assert np.array_equal(model.K.data, K0.data)
    r = meshfree.solve(cantilever(spacing=1.0))
    U_ref = sp.linalg.spsolve(ref_A.tocsc(), ref_b)
    assert np.linalg.norm(r.U - U_ref) < 1e-10 * np.linalg.norm(U_ref)


def test_cantilever_3d_example_bends_like_a_beam_and_cg_iterations_stay_low():
    """The 3D scene of the cost-per-DOF benchmark (examples/cantilever_3d.toml, 4 x 1 x 1, total shear
    load 1 at the free end). Tip deflection against Timoshenko beam theory, P L^3 / (3 E I) + P L / (k G A)
    = 0.2685 (the clamped face also stops the section's Poisson contraction, so the block is a little
    stiffer: measured 0.2619 at h = 0.25, 0.2634 at h = 0.125); the 2x2x2 Gauss cells are fine enough
    (order 4 moves the deflection by 0.2 % at h = 0.25, under half of what refining to 0.125 does); CG (3D default:
    geometric aggregation) equals the direct solve, in few iterations that grow slowly with refinement (true residual
    1e-10; GAMG with the 3D options of plain aggregation took 40 at h = 0.25 and 49 at h = 0.125, 42 and 50 with
    smoothed aggregation)."""
    pytest.importorskip("petsc4py")
    from pathlib import Path
    path = Path(__file__).parents[1] / "examples" / "cantilever_3d.toml"
    base = meshfree.Scene.from_toml(path)
    E, nu, L, I = 1000.0, 0.3, 4.0, 1.0 / 12
    beam = L ** 3 / (3 * E * I) + L / (5 / 6 * E / (2 * (1 + nu)))
    tip = np.array([[4.0, 0.5, 0.5]])
    deflection, iterations = {}, {}
    for h in (0.25, 0.125):
        direct = meshfree.solve(base.with_overrides(spacing=h, solver__method="direct"))
        cg = meshfree.solve(base.with_overrides(spacing=h, solver__method="cg"))
        assert cg.stats["solver"]["solver"] == "cg_aggregation" and not cg.stats["solver"]["fallback"]
        assert np.linalg.norm(cg.U - direct.U) < 1e-7 * np.linalg.norm(direct.U)
        deflection[h] = -direct.displacement(tip)[0, 2]
        iterations[h] = cg.stats["solver"]["iterations"]
        assert direct.stats["n_quadrature"] <= 8 * direct.stats["n_nodes"]       # 2x2x2 points per cell
    assert 0.96 * beam < deflection[0.25] < deflection[0.125] < beam
    assert deflection[0.125] - deflection[0.25] < 0.01 * beam
    assert iterations[0.125] <= 60 and iterations[0.125] - iterations[0.25] <= 12, iterations
    order4 = meshfree.solve(base.with_overrides(spacing=0.25, quadrature_order=4))
    assert abs(-order4.displacement(tip)[0, 2] - deflection[0.25]) < 0.5 * (deflection[0.125] - deflection[0.25])


def test_plain_aggregation_only_for_wide_3d_rows():
    """GAMG's 3D options (plain aggregation) apply to 3D matrices of WIDE_ROWS_3D nonzeros per row or
    more (EFGM), not to the P1 reference's narrow 3D rows nor to 2D."""
    import scipy.sparse as sp
    from meshfree.solvers.iterative import AMG_OPTIONS_3D, WIDE_ROWS_3D, amg_options
    n = 600
    narrow = sp.random(n, n, density=60 / n, random_state=0, format="csr") + sp.identity(n)
    wide = sp.random(n, n, density=(WIDE_ROWS_3D + 20) / n, random_state=0, format="csr") + sp.identity(n)
    assert narrow.nnz < WIDE_ROWS_3D * n <= wide.nnz
    has_3d = lambda opts: all(opts.get(k) == v for k, v in AMG_OPTIONS_3D.items())
    assert has_3d(amg_options(wide, 3))
    assert not has_3d(amg_options(narrow, 3)) and not has_3d(amg_options(wide, 2))
    assert amg_options(wide, 3)["mg_levels_pc_sor_diagonal_shift"] > 0


def test_block_copies_multiply_like_the_csr_matrix():
    """petsc_block_copies: the SBAIJ copy (upper block triangle of a symmetric matrix) multiplies like the
    scipy CSR matrix, the BAIJ copy (every 3 x 3 block, nonsymmetric blocks) like it without the weak
    blocks (|S_IJ|_F < drop sqrt(|S_II|_F |S_JJ|_F)), or like all of it with drop 0; including an empty
    block row, whose column's blocks are kept, and pieces of a few blocks (BLOCK_COPY_BLOCKS)."""
    pytest.importorskip("petsc4py")
    import scipy.sparse as sp
    from meshfree import efgm
    rng = np.random.default_rng(3)
    nb, bs = 40, 3
    pattern = sp.random(nb, nb, density=0.15, random_state=4, format="csr")
    keep = sp.diags((np.arange(nb) != 5).astype(float))      # an empty block row and column
    pattern = (keep @ (pattern + pattern.T + sp.identity(nb)) @ keep).tocsr()
    pattern.eliminate_zeros()
    assert pattern.indptr[6] == pattern.indptr[5]
    blocks = rng.standard_normal((pattern.nnz, bs, bs))
    row = np.repeat(np.arange(nb), np.diff(pattern.indptr))
    col = pattern.indices
    weak = (row != col) & ((row + col + row * col) % 3 == 0)          # symmetric in (I, J)
    blocks[weak] *= 1e-8                                     # |S_IJ|_F ~ 1e-8 sqrt(|S_II| |S_JJ|): weak
    B = sp.bsr_matrix((blocks, pattern.indices, pattern.indptr), shape=(nb * bs, nb * bs))
    S = (B + B.T).tocsr()                                   # symmetric, with nonsymmetric off-diagonal blocks
    S.sort_indices()
    strong = (B + B.T).tobsr(blocksize=(bs, bs))
    norms = np.sqrt((strong.data ** 2).sum(axis=(1, 2)))
    brow = np.repeat(np.arange(nb), np.diff(strong.indptr))
    diag = np.zeros(nb)
    diag[brow[strong.indices == brow]] = norms[strong.indices == brow]
    is_weak = norms < 1e-5 * np.sqrt(diag[brow] * diag[strong.indices])
    assert 0.1 < is_weak.mean() < 0.5
    strong.data[is_weak] = 0.0
    x = rng.standard_normal(nb * bs)
    old = iterative.BLOCK_COPY_BLOCKS
    try:
        for drop, pieces, baij_like in ((1e-5, 7, strong), (0.0, 1 << 16, S)):
            iterative.BLOCK_COPY_BLOCKS = pieces
            Mb, Ms = iterative.petsc_block_copies(S, bs, drop=drop)
            try:
                assert Mb.getType() == "seqbaij" and Ms.getType() == "seqsbaij"
                for M, ref in ((Mb, baij_like @ x), (Ms, S @ x)):
                    X, Y = M.createVecs()
                    X.setArray(x)
                    M.mult(X, Y)
                    assert np.abs(Y.getArray() - ref).max() <= 1e-13 * np.abs(ref).max()
                assert Mb.getInfo()["nz_used"] == (pattern.nnz * bs * bs if drop == 0 else
                                                   (~is_weak).sum() * bs * bs)
            finally:
                Mb.destroy()
                Ms.destroy()
    finally:
        iterative.BLOCK_COPY_BLOCKS = old


def test_wide_3d_cg_runs_on_block_copies_with_the_same_iterations():
    """3D EFGM CG (rows of WIDE_ROWS_3D nonzeros or more): CG multiplies with the SBAIJ copy and the finest
    GAMG level smooths on the BAIJ copy (point-block SOR), GAMG's setup keeps AIJ. Same solution as the
    AIJ-only solve to 1e-8 and within 2 of its iterations (measured: 40 both at h = 0.25)."""
    pytest.importorskip("petsc4py")
    from pathlib import Path
    from petsc4py import PETSc
    from meshfree.efgm import discretize
    from meshfree.solvers import amg_options, cg_configure, petsc_aij, petsc_solve, solve_linear, wide_3d
    path = Path(__file__).parents[1] / "examples" / "cantilever_3d.toml"
    model = discretize(meshfree.Scene.from_toml(path).with_overrides(spacing=0.25))
    A, b = model.system()
    A = A.tocsr()
    assert wide_3d(A, 3)
    runs = {}
    for name, blocks in (("aij", None), ("blocks", A)):
        report = {}
        x = petsc_solve(A, b, cg_configure(model.nodes, 1e-10, amg_options(A, 3), blocks=blocks),
                         accept=lambda reason: reason > 0, report=report)
        assert x is not None
        runs[name] = (x, report["iterations"])
    M = petsc_aij(A)
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    try:
        cg_configure(model.nodes, 1e-10, amg_options(A, 3), blocks=A)(ksp, M, PETSc)
        pc = ksp.getPC()
        fine = pc.getMGSmoother(pc.getMGLevels() - 1).getOperators()[0]
        assert ksp.getOperators()[0].getType() == "seqsbaij" and ksp.getOperators()[1].getType() == "seqaij"
        assert fine.getType() == "seqbaij"
    finally:
        ksp.destroy()
        M.destroy()
    ref, _ = solve_linear(A, b, method="direct")
    for x, _ in runs.values():
        assert np.linalg.norm(x - ref) < 1e-8 * np.linalg.norm(ref)
    assert abs(runs["blocks"][1] - runs["aij"][1]) <= 2, runs
    info = {}
    solve_linear(A, b, method="cg", nodes=model.nodes, info=info)       # the library path takes the blocks
    assert info["solver"] == "cg_aggregation"      # the 3D default (tests/test_aggregation.py)


def test_3d_cg_gives_up_early_on_a_stiff_penalty_not_on_the_default(monkeypatch):
    """From AMG_TRY_NNZ_3D nonzeros, 3D EFGM tries CG (+ geometric aggregation, the 3D default) and gives
    up for MUMPS when it projects more than CG_GIVE_UP_ITERATIONS iterations. The clamped block
    (examples/cantilever_3d.toml, h = 0.25) with a penalty 100 times the default (alpha_factor 1e5)
    converges in 140 iterations (measured) after a fast start; the rule gives up after 20-30. With the
    default penalty it converges steadily: the same iterations with and without the rule (40 measured).
    Through solve_linear ("auto", threshold lowered to these sizes): the stiff one falls back to MUMPS,
    the default stays on CG, both with the direct solution. (The spherical shell was the slow case
    until its polar quadrature cells were fixed: 23 iterations at h = 0.25 now, 123 before.)"""
    pytest.importorskip("petsc4py")
    from pathlib import Path
    from meshfree import efgm
    from scenes import with_constraint_method
    base = meshfree.Scene.from_toml(Path(__file__).parents[1] / "examples" / "cantilever_3d.toml") \
        .with_overrides(spacing=0.25)
    stiff = efgm.discretize(with_constraint_method(base, "penalty", alpha_factor=1e5))
    block = efgm.discretize(base)
    A_s, b_s = stiff.system()
    A_b, b_b = block.system()
    cases = {"stiff": (stiff.nodes, A_s.tocsr(), b_s), "block": (block.nodes, A_b.tocsr(), b_b)}
    its = {}
    for name, (nodes, A, b) in cases.items():
        for rule in (None, iterative.CG_GIVE_UP_ITERATIONS):
            report = {}
            x = iterative.amg_cg_solve(A, b, nodes, 1e-10, report=report, give_up=rule)
            its[name, rule] = (x is not None, report["iterations"])
    full = its["stiff", None]
    assert full[0] and 100 <= full[1] <= 180, its
    assert its["stiff", iterative.CG_GIVE_UP_ITERATIONS] == (False, its["stiff", iterative.CG_GIVE_UP_ITERATIONS][1])
    assert iterative.CG_GIVE_UP_START <= its["stiff", iterative.CG_GIVE_UP_ITERATIONS][1] <= 30, its
    assert its["block", None][0] and its["block", iterative.CG_GIVE_UP_ITERATIONS] == its["block", None], its
    monkeypatch.setattr(linear, "AMG_TRY_NNZ_3D", 0)
    for name, (nodes, A, b) in cases.items():
        info = {}
        x, _ = linear.solve_linear(A, b, nodes=nodes, info=info)
        ref, _ = linear.solve_linear(A, b, method="direct")
        assert info["requested"] == "cg" and np.linalg.norm(x - ref) < 1e-7 * np.linalg.norm(ref)
        expect = ("mumps", True) if name == "stiff" else ("cg_aggregation", False)
        assert (info["solver"], info["fallback"]) == expect, (name, info)


class _FakeKSP:
    def getTolerances(self):
        return (1e-10, 0.0, 1e4, 10 ** 5)


def _stop(test, norms):
    """The iteration at which the convergence test ``test`` stops on the residual norms, and its reason."""
    from petsc4py import PETSc
    for k, r in enumerate(norms):
        reason = test(_FakeKSP(), k, r)
        if reason != PETSc.KSP.ConvergedReason.ITERATING:
            return k, reason
    return None, None


def test_stall_rule_stops_flat_residuals_not_slow_ones():
    """give_up_test's stall rule on synthetic residuals: a residual that falls 1.8x per CG_STALL_WINDOW
    iterations (its running minimum) stops at the end of the first window, diverged; one falling 2.5x per
    window, with CG-like oscillations of 3x, runs to convergence (rtol 1e-10); a flat residual stops after
    exactly one window."""
    pytest.importorskip("petsc4py")
    from petsc4py import PETSc
    from meshfree import efgm
    R, W = PETSc.KSP.ConvergedReason, iterative.CG_STALL_WINDOW
    k = np.arange(100 * W)
    slow_stall = 1.8 ** (-k / W)
    slow_ok = 2.5 ** (-k / W) * np.where(k % 7 == 3, 3.0, 1.0)
    assert _stop(iterative.give_up_test(1e-10), slow_stall) == (W, R.DIVERGED_MAX_IT)
    at, reason = _stop(iterative.give_up_test(1e-10), slow_ok)
    assert reason == R.CONVERGED_RTOL and abs(at - W * 10 / np.log10(2.5)) < 2, at
    assert _stop(iterative.give_up_test(1e-10), np.ones(3 * W)) == (W, R.DIVERGED_MAX_IT)
    assert _stop(iterative.give_up_test(1e-10, stall_window=0), np.ones(3 * W))[0] is None


def test_stalled_cg_stops_early_and_the_direct_solve_names_the_quadrature():
    """CG + aggregation on the under-integrated 3D block (examples/cantilever_3d.toml, h = 0.25, one Gauss
    point per cell: zero-energy modes) stalls from ~100 iterations on (measured: residual flat); the stall
    rule stops it after 233 (within CG_STALL_WINDOW + 50), not at 2000, and solve with solver.method = "cg"
    falls back to the direct solve, whose zero-energy check raises NumericalError naming the quadrature
    (with the check off, stats["solver"] records the CG's iterations before the fallback). Slow but steady convergence is not a stall: the same block at nu = 0.4999 takes 676 iterations (more
    than 3 windows) and matches the direct solution."""
    pytest.importorskip("petsc4py")
    import copy
    from pathlib import Path
    from meshfree import efgm
    from meshfree.errors import NumericalError
    base = meshfree.Scene.from_toml(Path(__file__).parents[1] / "examples" / "cantilever_3d.toml") \
        .with_overrides(spacing=0.25)
    m = efgm.discretize(base.with_overrides(quadrature_order=1))
    A, b = m.system()
    report = {}
    assert iterative.amg_cg_solve(A.tocsr(), b, m.nodes, 1e-10, report=report) is None
    assert iterative.CG_STALL_WINDOW < report["iterations"] <= iterative.CG_STALL_WINDOW + 50, report
    with pytest.raises(NumericalError, match=r"zero-energy mode .*quadrature\.order"):
        efgm.solve(base.with_overrides(quadrature_order=1, solver__method="cg"))
    unchecked = efgm.solve(base.with_overrides(quadrature_order=1, solver__method="cg", solver__zero_energy_ratio=0))
    ran = unchecked.stats["solver"]                     # the record keeps what the stalled CG spent
    assert ran["fallback"] and ran["solver"] == "mumps" and ran["fallback_iterations"] == report["iterations"], ran
    raw = copy.deepcopy(base.raw)
    raw["materials"][0]["nu"] = 0.4999
    m = efgm.discretize(meshfree.Scene(raw, source=base.source))
    A, b = m.system()
    report = {}
    x = iterative.amg_cg_solve(A.tocsr(), b, m.nodes, 1e-10, report=report)
    assert x is not None and report["iterations"] > 3 * iterative.CG_STALL_WINDOW, report
    ref, _ = linear.solve_linear(A, b, method="direct")
    assert np.linalg.norm(x - ref) < 1e-6 * np.linalg.norm(ref)


def test_under_integrated_stiffness_is_detected_not_solved():
    """One Gauss point per cell on the clamped 3D block (examples/cantilever_3d.toml) leaves K with
    zero-energy modes beyond the rigid-body motions (19 at h = 0.25, by eigvalsh). At h = 0.5 there are
    fewer point-strains than DOFs (32 x 6 < 243 - 6): discretize refuses, naming the quadrature keys. At
    h = 0.25 the count passes and MUMPS solves with a small residual, but the softest mode's strain /
    difference energy ratio is at rounding level (8.9e-11 measured) against 4.2e-3 with 2 x 2 x 2 points,
    so solve raises NumericalError (a margin of 11x below ZERO_ENERGY_RATIO, 4e6x above for the
    properly integrated block)."""
    from pathlib import Path
    from meshfree import efgm
    from meshfree.errors import NumericalError
    base = meshfree.Scene.from_toml(Path(__file__).parents[1] / "examples" / "cantilever_3d.toml")
    with pytest.raises(NumericalError, match=r"192 < 237 DOFs .*quadrature\.order"):
        efgm.discretize(base.with_overrides(spacing=0.5, quadrature_order=1))
    with pytest.raises(NumericalError, match=r"zero-energy mode .*quadrature\.order"):
        efgm.solve(base.with_overrides(spacing=0.25, quadrature_order=1))
    ok = efgm.solve(base.with_overrides(spacing=0.25))
    assert 2e-3 < ok.stats["zero_energy_ratio"] < 1e-2
    off = efgm.solve(base.with_overrides(spacing=0.25, quadrature_order=1, solver__zero_energy_ratio=0))
    assert off.stats["zero_energy_ratio"] is None                  # the check turned off: solved, unchecked
    with pytest.raises(meshfree.SceneError, match="solver.zero_energy_ratio"):
        base.with_overrides(solver__zero_energy_ratio=-1.0)
    ratios = {}
    for order in (1, 2):
        m = efgm.discretize(base.with_overrides(spacing=0.25, quadrature_order=order))
        A, b = m.system()
        soft = {}
        linear.solve_linear(A, b, method="direct", soft_mode=soft)
        v = soft["vector"]
        ratios[order] = checks.zero_energy_ratio(v @ (m.K @ v), m.K, v, 3)
    assert ratios[1] < 0.2 * checks.ZERO_ENERGY_RATIO and ratios[2] > 1e6 * checks.ZERO_ENERGY_RATIO, ratios


def test_zero_energy_ratio_is_mesh_independent_and_small_systems_are_checked_by_superlu(monkeypatch):
    """The ratio is a property of the discretised operator, not of h: on the 2D Timoshenko cantilever
    at h = 2, 1, 0.5 the fitted slope of log(ratio) against log(h) is ~0 (|slope| < 0.1; measured
    6.2e-3 to 6.7e-3 from h = 1 to 0.125), so one threshold serves every size. With PETSc's size limit
    raised, the same system through SuperLU gives the same ratio to 1e-6 (the same inverse iteration,
    another factorisation)."""
    from meshfree import efgm
    from scenes import cantilever, with_constraint_method
    hs, ratios = [2.0, 1.0, 0.5], []
    for h in hs:
        ratios.append(efgm.solve(cantilever(spacing=h)).stats["zero_energy_ratio"])
    slope = np.polyfit(np.log(hs), np.log(ratios), 1)[0]
    assert abs(slope) < 0.1 and min(ratios) > 1e-3, ratios
    # the constraint method does not enter: the softest mode of K + K^b, or of K on the multipliers'
    # constrained space, is the same bending mode (measured 6.278e-3 / 6.279e-3 / 6.280e-3 at h = 1)
    by = {m: efgm.solve(with_constraint_method(cantilever(spacing=1.0), m)).stats["zero_energy_ratio"]
          for m in ("penalty", "lagrange", "nitsche")}
    assert max(by.values()) < 1.01 * min(by.values()), by
    monkeypatch.setattr(linear, "PETSC_MIN_SIZE", 10 ** 9)
    r = efgm.solve(cantilever(spacing=0.5))
    assert r.stats["solver"]["solver"] == "superlu"
    assert abs(r.stats["zero_energy_ratio"] - ratios[-1]) < 1e-6 * ratios[-1]


def test_cli_names_an_under_integrated_scene_in_one_line(tmp_path):
    """``mfbench solve examples/cantilever_3d.toml --set discretization.efgm.quadrature.order=1``: exit 3,
    one line naming the file and the key to raise, no output folder; order 2 (the file's own) solves."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).parents[1]
    scene = root / "examples" / "cantilever_3d.toml"

    def run(*extra, out):
        return subprocess.run([sys.executable, "-m", "meshfree.cli", "solve", str(scene), "--out", str(out),
                               *extra], capture_output=True, text=True, cwd=root, timeout=300)
    bad = run("--set", "discretization.efgm.quadrature.order=1", out=tmp_path / "bad")
    assert bad.returncode == 3 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "cantilever_3d.toml" in bad.stderr and "discretization.efgm.quadrature.order" in bad.stderr
    assert "zero-energy mode" in bad.stderr and not (tmp_path / "bad").exists()
    good = run(out=tmp_path / "good")
    assert good.returncode == 0, good.stderr
    summary = json.loads((tmp_path / "good" / "summary.json").read_text())
    assert summary["stats"]["zero_energy_ratio"] > 1e-3


@pytest.mark.parametrize("grading, fails", [(2.0, False), (3.0, True)])
def test_clustered_nodes_inside_a_quadrature_cell_are_caught(grading, fails):
    """The extremes study's graded node set x = 48 s^g (25 x 7 nodes, background cells): at g = 3 its
    first columns are 0.0035 apart, within one quadrature cell, and the solve used to return a relative
    energy error of 1.03 (system condition 2e17) without complaint; the zero-energy check names it
    (ratio ~3e-18 measured). g = 2 (energy error 0.041) stays a normal solve: ratio 1.3e-4, 1e5 times
    the threshold."""
    from meshfree import efgm
    from meshfree.errors import NumericalError
    from studies.extremes.study import cantilever_scene, graded_nodes
    scene = cantilever_scene(2.0, nodes=graded_nodes(grading).tolist())
    if fails:
        with pytest.raises(NumericalError, match="zero-energy mode"):
            efgm.solve(scene)
    else:
        assert efgm.solve(scene).stats["zero_energy_ratio"] > 1e4 * checks.ZERO_ENERGY_RATIO
