"""EFGM stiffness assembly (meshfree.efgm.stiffness_matrix) against the reference construction B^T D B."""
import numpy as np
import pytest
import scipy.sparse as sp

from meshfree import efgm
from meshfree.efgm import mls
from meshfree.efgm.assembly import _isotropic_lame, _sum_row_windows
from meshfree.efgm import material_operator, stiffness_matrix, strain_operator
from meshfree.efgm import assembly
from meshfree.efgm import workers


def gradients(dim, seed=0, n_side=7, n_points=400):
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, n_side)
    nodes = np.stack(np.meshgrid(*[g] * dim, indexing="ij"), -1).reshape(-1, dim)
    nodes[:, :] += rng.uniform(-0.02, 0.02, nodes.shape)
    points = rng.uniform(0.0, 1.0, (n_points, dim))          # random order: blocks touch scattered nodes
    _, grads = mls.shape_functions(nodes, points, 2.2 / (n_side - 1))
    return grads, rng.uniform(0.1, 1.0, n_points), rng


def reference(grads, c, w):
    B = strain_operator(grads)
    K = B.T @ material_operator(c, w) @ B
    return (0.5 * (K + K.T)).toarray()


def isotropic(dim, E=2.0, nu=0.3):
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    nv = 3 if dim == 2 else 6
    c = np.zeros((nv, nv))
    c[:dim, :dim] = lam
    c[np.arange(dim), np.arange(dim)] += 2 * mu
    c[np.arange(dim, nv), np.arange(dim, nv)] = mu
    return c


def anisotropic(dim, rng):
    """A positive definite, not isotropic material matrix (general Cholesky path)."""
    nv = 3 if dim == 2 else 6
    X = rng.uniform(-0.3, 0.3, (nv, nv))
    return isotropic(dim) + X @ X.T


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("block", [1 << 17, 37])
def test_stiffness_matches_reference_and_is_exactly_symmetric(dim, block):
    """Every path of stiffness_matrix: isotropic uniform (one Gram product), isotropic with Lame
    parameters varying per point (two) or piecewise constant (one per material), uniform over the points
    but given per point, and anisotropic (Cholesky factor of C), uniform or per point."""
    grads, w, rng = gradients(dim)
    c = isotropic(dim)
    q = len(w)
    scale = rng.uniform(0.5, 2.0, q)[:, None, None]
    nu_varies = np.array([isotropic(dim, nu=v) for v in rng.uniform(0.0, 0.45, q)])
    aniso = anisotropic(dim, rng)
    mixed = np.repeat(c[None], q, axis=0)
    mixed[q // 2] = aniso                                      # one anisotropic point: general path
    materials = np.array([isotropic(dim, E, nu) for E, nu in ((1.0, 0.3), (10.0, 0.25), (3.0, 0.45))])
    pieces = materials[rng.integers(0, 3, q)]                  # piecewise constant: one product per material
    cases = [(c, "uniform"), (c[None] * scale, "varying"), (nu_varies, "varying"), (pieces, "varying"),
             (np.repeat(c[None], q, axis=0), "uniform"), (aniso, None), (aniso[None] * scale, None), (mixed, None)]
    for cc, lame in cases:
        found = _isotropic_lame(cc, dim)
        assert (found is None) == (lame is None)
        if lame is not None:
            assert (np.ndim(found[0]) == 0) == (lame == "uniform")
        K = stiffness_matrix(grads, cc, w, block=block)
        R = reference(grads, cc, w)
        assert np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()
        assert (K - K.T).nnz == 0 or np.abs((K - K.T).data).max() == 0.0      # bit-for-bit symmetric
        if lame is not None or cc is aniso:                     # symmetric paths: no K + K^T at the end
            row = np.repeat(np.arange(K.shape[0]), np.diff(K.indptr))
            step = np.diff(K.indices.astype(np.int64))
            assert np.all((step > 0) | (np.diff(row) > 0))      # sorted rows, as PETSc takes them


def test_piecewise_constant_lame_parameters_take_one_product_per_material(monkeypatch):
    """Points of three materials, interleaved: the grouped path runs once per block (4 blocks), the
    blocks together see all three materials, and K matches the reference, exactly symmetric; with more
    materials than MAX_MATERIAL_GROUPS the two products over all points run instead."""
    grads, w, rng = gradients(2, seed=4)
    q = len(w)
    calls = []
    original = assembly._material_groups

    def counted(group, local):
        calls.append(np.unique(group))
        return original(group, local)

    monkeypatch.setattr(assembly, "_material_groups", counted)
    materials = np.array([isotropic(2, E, nu) for E, nu in ((1.0, 0.3), (10.0, 0.25), (3.0, 0.45))])
    which = np.where(np.arange(q) < q // 2, rng.integers(0, 2, q), 2)       # material 2 only in the second half
    cc = materials[which]
    K = stiffness_matrix(grads, cc, w, block=100)
    R = reference(grads, cc, w)
    assert np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()
    assert (K - K.T).nnz == 0 or np.abs((K - K.T).data).max() == 0.0
    assert len(calls) == 4 and set(np.concatenate(calls)) == {0, 1, 2}
    many = np.array([isotropic(2, 1.0 + k, 0.3) for k in range(assembly.MAX_MATERIAL_GROUPS + 1)])
    calls.clear()
    cm = many[np.arange(q) % len(many)]
    K = stiffness_matrix(grads, cm, w, block=100)
    R = reference(grads, cm, w)
    assert not calls and np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()


def test_stiffness_indefinite_material_falls_back_to_symmetrised_product():
    grads, w, _ = gradients(2, seed=1)
    c = isotropic(2) - 3.0 * np.eye(3)                        # not positive definite: no Cholesky factor
    K = stiffness_matrix(grads, c, w, block=50)
    R = reference(grads, c, w)
    assert np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()


def test_row_window_sum_equals_dense_sum_for_any_window_order():
    rng = np.random.default_rng(3)
    n = 60
    for starts in ([0, 5, 12, 30, 41], [30, 0, 45, 10, 10], [0, 0, 0, 0, 0]):
        parts, dense = [], np.zeros((n, n))
        for r0 in starts:
            rows = int(rng.integers(1, n - r0 + 1))
            P = sp.random(rows, n, density=0.2, random_state=rng, format="csr")
            parts.append((r0, P))
            dense[r0:r0 + rows] += P.toarray()
        S = _sum_row_windows(iter(parts), list(starts), n)
        assert S.shape == (n, n)
        assert np.abs(S.toarray() - dense).max() <= 1e-15


def test_stiffness_with_points_without_neighbours():
    """Quadrature rows with no entries (weight still given) contribute nothing, whatever their position."""
    grads, w, _ = gradients(2, seed=2, n_points=120)
    empty = sp.csr_matrix((3, grads[0].shape[1]))
    padded = [sp.vstack([g[:40], empty[:2], g[40:], empty[2:]], format="csr") for g in grads]
    wp = np.concatenate([w[:40], [1.0, 1.0], w[40:], [1.0]])
    c = isotropic(2)
    K = stiffness_matrix(padded, c, wp, block=16)
    R = reference(grads, c, w)
    assert np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()


def test_isotropic_detection_covers_plane_stress_and_rejects_negative_lame_parameters():
    E, nu = 2.0, 0.3
    plane_stress = E / (1 - nu ** 2) * np.array([[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu) / 2]])
    lam, mu = _isotropic_lame(plane_stress, 2)
    assert lam == pytest.approx(E * nu / (1 - nu ** 2), rel=1e-14) and mu == pytest.approx(E / (2 * (1 + nu)), rel=1e-14)
    auxetic = np.array([isotropic(3, nu=-0.2), isotropic(3, nu=0.3)])      # lambda < 0 at the first point
    assert _isotropic_lame(auxetic, 3) is None                               # no sqrt(w lambda): general path
    grads, w, _ = gradients(3, n_points=2)
    K = stiffness_matrix(grads, auxetic, w)
    R = reference(grads, auxetic, w)
    assert np.abs(K.toarray() - R).max() <= 1e-13 * np.abs(R).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_stiffness_is_the_same_bit_for_bit_in_any_number_of_threads(dim):
    """The quadrature blocks' products run in worker threads and are summed in the blocks' order: every
    path (isotropic uniform, varying and piecewise constant, anisotropic, indefinite) gives the same CSR
    arrays in 1, 2 and 3 threads, over many blocks whose node windows overlap (points in random order)."""
    grads, w, rng = gradients(dim, seed=4)
    c = isotropic(dim)
    q = len(w)
    pieces = np.array([isotropic(dim, E, 0.3) for E in (1.0, 4.0)])[rng.integers(0, 2, q)]
    cases = [c, c[None] * rng.uniform(0.5, 2.0, q)[:, None, None], pieces, anisotropic(dim, rng),
             c - 3.0 * np.eye(len(c))]
    for cc in cases:
        out = {}
        for n in (1, 2, 3):
            with workers.using_threads(n):
                K = stiffness_matrix(grads, cc, w, block=23)
            out[n] = (K.indptr, K.indices, K.data)
        R = reference(grads, cc, w)
        assert np.abs(sp.csr_matrix((out[1][2], out[1][1], out[1][0]), shape=R.shape).toarray() - R).max() \
            <= 1e-13 * np.abs(R).max()
        for n in (2, 3):
            assert all(np.array_equal(a, b) for a, b in zip(out[1], out[n]))


def test_default_assembly_blocks_follow_the_number_of_points_alone(monkeypatch):
    """assembly_block: q / 8 points within [MIN, MAX]; the default blocks (8 of 50 points here, the
    minimum lowered) give K equal to the reference and the same CSR arrays in 1 and 2 threads."""
    assert assembly.assembly_block(100) == assembly.MIN_ASSEMBLY_BLOCK
    assert assembly.assembly_block(54270) == 6784
    assert assembly.assembly_block(10 ** 8) == assembly.MAX_ASSEMBLY_BLOCK
    monkeypatch.setattr(assembly, "MIN_ASSEMBLY_BLOCK", 16)
    grads, w, _ = gradients(2, seed=5)
    assert assembly.assembly_block(len(w)) == 50
    c = isotropic(2)
    out = {}
    for n in (1, 2):
        with workers.using_threads(n):
            out[n] = stiffness_matrix(grads, c, w)
    R = reference(grads, c, w)
    assert np.abs(out[1].toarray() - R).max() <= 1e-13 * np.abs(R).max()
    assert all(np.array_equal(getattr(out[1], a), getattr(out[2], a)) for a in ("indptr", "indices", "data"))


@pytest.mark.parametrize("dim", [2, 3])
def test_isotropic_combination_in_pieces_is_the_same_bit_for_bit(dim, monkeypatch):
    """K = lambda S + mu (S^T + tr S I) is formed over S's blocks in pieces of COMBINE_BLOCKS: any piece
    size gives the same K, equal to the reference."""
    from meshfree import efgm
    grads, w, _ = gradients(dim, seed=5)
    c = isotropic(dim)
    whole = stiffness_matrix(grads, c, w)
    monkeypatch.setattr(assembly, "COMBINE_BLOCKS", 7)
    pieces = stiffness_matrix(grads, c, w)
    assert whole.nnz > 7 * dim * dim * 10                 # many pieces
    assert all(np.array_equal(a, b) for a, b in zip((whole.indptr, whole.indices, whole.data),
                                                    (pieces.indptr, pieces.indices, pieces.data)))
    R = reference(grads, c, w)
    assert np.abs(pieces.toarray() - R).max() <= 1e-13 * np.abs(R).max()
