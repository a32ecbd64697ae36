"""Element-free Galerkin backend of the scene contract (Section II.B).

``discretize(scene)`` builds the EFGM model: nodes, adaptive (and optionally material-aware)
influence domains, background-cell Gauss quadrature, K (Eq. 11), f, the essential-BC terms - penalty
K^b, R^b (Eq. 13-14), symmetric Nitsche, or Lagrange multipliers - and M, C (Eq. 10, 12) only when
the scene has ``[dynamics]``. ``solve(scene)`` solves the static problem (K + K^b) U = f + R^b.

Degrees of freedom are node-major: dof = node * dim + component, so U.reshape(n_nodes, dim).
"""

import contextlib

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import aggregation, mls
from .errors import NumericalError, SceneError, SingularMomentError
from .materials import n_voigt
from .quadrature import background_cells, cell_gauss, grid_cells, piecewise_edges
from .results import PhaseTimer, Result, peak_rss_mb
from .rigid_body import check_rigid_body_modes, rigid_body_modes
from .trust import solve_warnings


# ----------------------------------------------------------------------------- operators
def component_selector(n_nodes, dim, k):
    """(n_nodes, n_nodes*dim) CSR that places nodal values into component k of the dof vector."""
    return sp.csr_matrix((np.ones(n_nodes), (np.arange(n_nodes), np.arange(n_nodes) * dim + k)),
                         shape=(n_nodes, n_nodes * dim))


def _same_pattern(mats):
    """True if the CSR matrices share one sparsity pattern (indptr and indices)."""
    a = mats[0]
    def same(x, y):
        return x is y or np.array_equal(x, y)
    return all(m.shape == a.shape and same(m.indptr, a.indptr) and same(m.indices, a.indices) for m in mats[1:])


def _stack_rows(blocks, shape):
    """CSR from row blocks given as (indptr, indices, data) with local indptr, stacked vertically."""
    indptr = [np.zeros(1, dtype=np.int64)]
    offset = 0
    for ip, _, _ in blocks:
        indptr.append(np.asarray(ip[1:], dtype=np.int64) + offset)
        offset += int(ip[-1])
    M = sp.csr_matrix((np.concatenate([b[2] for b in blocks]), np.concatenate([b[1] for b in blocks]),
                       np.concatenate(indptr)), shape=shape)
    M.eliminate_zeros()          # as the sparse products of the reference construction do
    return M


def vector_operator(Phi, dim):
    """Phi (q, n) -> (dim*q, dim*n) CSR, rows component-major (component k, point q)."""
    Phi = sp.csr_matrix(Phi)
    q, n = Phi.shape
    return _stack_rows([(Phi.indptr, Phi.indices.astype(np.int64) * dim + k, Phi.data) for k in range(dim)],
                       (dim * q, dim * n))


def voigt_pairs(dim):
    """Strain components in Voigt order as (i, j) pairs: normal (i, i), engineering shear (i, j)."""
    return [(i, i) for i in range(dim)] + ([(0, 1)] if dim == 2 else [(0, 1), (1, 2), (2, 0)])


def strain_operator(grads):
    """B of Eq. 15/17: (n_voigt*q, dim*n) CSR, rows Voigt-major, engineering shear."""
    dim = len(grads)
    q, n = grads[0].shape
    grads = [sp.csr_matrix(g) for g in grads]
    if not _same_pattern(grads):
        grads = _common_pattern(grads)
    ip, cols = grads[0].indptr, grads[0].indices.astype(np.int64) * dim
    g = [x.data for x in grads]
    blocks = []
    for i, j in voigt_pairs(dim):
        if i == j:               # eps_ii = du_i/dx_i
            blocks.append((ip, cols + i, g[i]))
        else:                    # gamma_ij = du_i/dx_j + du_j/dx_i: two columns per node, in column order
            lo, hi = min(i, j), max(i, j)
            value = {i: g[j], j: g[i]}                 # column of component i holds du_i/dx_j's factor
            c2 = np.stack([cols + lo, cols + hi], 1).ravel()
            v2 = np.stack([value[lo], value[hi]], 1).ravel()
            blocks.append((2 * np.asarray(ip), c2, v2))
    return _stack_rows(blocks, (len(blocks) * q, dim * n))


def _common_pattern(grads):
    """Gradient matrices on the union of their patterns (explicit zeros where one is structurally zero)."""
    pattern = abs(grads[0])
    for g in grads[1:]:
        pattern = pattern + abs(g)
    pattern = pattern.tocsr()
    pattern.sort_indices()
    out = []
    for g in grads:
        m = pattern.copy()
        m.data = np.asarray(g[m.nonzero()]).ravel() if m.nnz else m.data
        out.append(m)
    return out


def material_operator(c, weights):
    """Block matrix D (nv*q, nv*q), Voigt-major, with blocks diag(w_q c_q[a, b]); c is (nv, nv) or (q, nv, nv)."""
    q = len(weights)
    c = np.asarray(c)
    nv = c.shape[-1]
    if not q:
        return sp.csr_matrix((0, 0))
    blocks = [[sp.diags(weights * (c[a, b] if c.ndim == 2 else c[:, a, b])) for b in range(nv)]
              for a in range(nv)]
    return sp.bmat(blocks, format="csr")


def stiffness_matrix(grads, c, weights, block=None):
    """K = sum_q w_q B_q^T C_q B_q (dofs, dofs) CSR, dof = node * dim + component.

    grads: dim CSR (q, n) shape-function gradients at the quadrature points, c (nv, nv) or (q, nv, nv),
    weights (q,). Equal to the symmetrised (B^T D B + (B^T D B)^T) / 2 of :func:`strain_operator` and
    :func:`material_operator`, computed without them: with C_q = L_q L_q^T (Cholesky) each quadrature
    point contributes blocks S_qI = sqrt(w_q) L_q^T B_qI (nv x dim, one per neighbour I), and K = S^T S
    is one block-sparse (BSR) product in which K_IJ and K_JI are the same sums of the same products,
    so K is exactly symmetric. Quadrature points are taken in blocks of ``block`` (default
    :func:`assembly_block`: from the number of points alone) to bound memory and to share the work among
    threads; each block's product covers only the rows of the nodes it touches, and the blocks are summed
    row window by row window (:func:`_sum_row_windows`).
    Isotropic C_q = lambda_q m m^T + mu_q diag(2 (normal), 1 (shear)) (detected from ``c``) takes a
    cheaper product: with G_qI = sqrt(w_q) grad phi_I (1 x dim blocks), S = G^T G has the blocks
    S_IJ = sum_q w_q grad phi_I grad phi_J^T, and K_IJ = lambda S_IJ + mu (S_IJ^T + tr(S_IJ) I): dim^2
    multiplications per pair of neighbours and point instead of nv dim^2 (9 against 54 in 3D, 4 against 12
    in 2D; K's assembly measured 2.2x faster in 3D, 1.7x in 2D). Lame parameters that vary over the points
    take two such products, of sqrt(w lambda) and sqrt(w mu) grad phi (both must be >= 0), unless they
    take at most MAX_MATERIAL_GROUPS distinct pairs (regions of constant material): then one product per
    material over its points. K stays exactly symmetric.
    Falls back to the product with D and explicit symmetrisation if some C_q is not positive definite.
    The blocks' products run in :func:`meshfree.mls.threads` worker threads (scipy's sparse products
    release the GIL) and are summed in the blocks' order, so K is the same to the last bit for any
    number of threads.
    """
    dim = len(grads)
    q, n = grads[0].shape
    block = assembly_block(q) if block is None else int(block)
    grads = [sp.csr_matrix(g) for g in grads]
    if not _same_pattern(grads):
        grads = _common_pattern(grads)
    c = np.asarray(c, dtype=float)
    weights = np.asarray(weights, dtype=float)
    lame = _isotropic_lame(c, dim) if np.all(weights >= 0) else None
    symmetric, L = lame is not None, None              # the Gram products are exactly symmetric
    if lame is None:
        try:
            L = np.linalg.cholesky(c)
            symmetric = bool(np.all(np.isfinite(L))) and bool(np.all(weights >= 0))
        except np.linalg.LinAlgError:
            symmetric = False
    group = None
    if lame is not None and np.ndim(lame[0]) > 0:
        # the distinct (lambda, mu) pairs, from the distinct values of each (np.unique over rows sorts
        # structured elements: 15-17 ms at 27e3 points where this takes 2.5)
        (lam_values, lam_code), (mu_values, mu_code) = (np.unique(x, return_inverse=True) for x in lame)
        pairs, group = np.unique(lam_code.reshape(-1) * len(mu_values) + mu_code.reshape(-1), return_inverse=True)
        if len(pairs) <= MAX_MATERIAL_GROUPS:
            lame, group = (lam_values[pairs // len(mu_values)], mu_values[pairs % len(mu_values)]), group.reshape(-1)
        else:
            group = None
    ip, ix = grads[0].indptr, grads[0].indices
    count = np.diff(ip)
    # points in the order of their first neighbour (rows are sorted), so that consecutive blocks touch
    # advancing windows of nodes whatever the quadrature's own order
    # (points without neighbours: key n, so they come last and blocks of only them are dropped)
    key = np.full(q, n, dtype=np.int64)
    key[count > 0] = ix[ip[:-1][count > 0]]
    order = None if np.all(key[1:] >= key[:-1]) else np.argsort(key, kind="stable")
    first = [int(key[a] if order is None else key[order[a]]) for a in range(0, q, block)]
    ranges = [(a, min(q, a + block)) for a, f in zip(range(0, q, block), first) if f < n]
    first_node = [f for f in first if f < n]

    def part(start, stop):                   # one block's rows of K (a pure function: worker threads)
        if order is None:
            points = np.arange(start, stop)
            pos = slice(ip[start], ip[stop])
            local = ip[start:stop + 1] - ip[start]
        else:
            points = order[start:stop]
            local, pos = _row_entries(ip[points], count[points])
        cols = ix[pos]
        rows = np.repeat(points, count[points])
        g = [x.data[pos] for x in grads]
        n0, n1 = int(cols.min()), int(cols.max()) + 1            # the nodes (rows of K) this block touches
        if lame is not None:
            return n0 * dim, _isotropic_block(g, weights[rows], lame, rows, cols, local, n0, n1, n, dim,
                                              None if group is None else group[points])
        if symmetric:
            root_w = np.sqrt(weights[rows])
            left = right = _strain_blocks([gk * root_w for gk in g], dim, L if c.ndim == 2 else L[rows])
        else:
            left = _strain_blocks(g, dim)
            right = _full_times(c if c.ndim == 2 else c[rows], left) * weights[rows][:, None, None]
        SL = sp.bsr_matrix((left, cols - n0, local), shape=((len(local) - 1) * left.shape[1], (n1 - n0) * dim))
        SR = sp.bsr_matrix((right, cols, local), shape=SL.shape[:1] + (n * dim,))
        return n0 * dim, _sorted(SL.T @ SR).tocsr()

    jobs = ((None, part, r) for r in ranges)
    parts = (P for _, P in mls.in_order(jobs, mls.threads() if len(ranges) > 1 else 1))
    K = _sum_row_windows(parts, [f * dim for f in first_node], n * dim)
    if not symmetric:
        K = 0.5 * (K + K.T)
    return K.tocsr()


def _row_entries(start, count):
    """Rows of a CSR matrix taken out as a smaller CSR: for rows whose entries begin at ``start`` (their
    indptr values) and number ``count``, the new row pointer (len + 1, int64) and the positions of their
    entries in the old arrays, row by row (:func:`meshfree.mls.run_positions`)."""
    count = np.asarray(count, dtype=np.int64)
    pointer = np.zeros(len(count) + 1, dtype=np.int64)
    np.cumsum(count, out=pointer[1:])
    return pointer, mls.run_positions(np.asarray(start, dtype=np.int64), count)


ASSEMBLY_BLOCKS = 8               # quadrature blocks of K's assembly: about this many, of MIN_ASSEMBLY_BLOCK
MIN_ASSEMBLY_BLOCK = 2048         # to MAX_ASSEMBLY_BLOCK points each (see assembly_block)
MAX_ASSEMBLY_BLOCK = 1 << 17


def assembly_block(q):
    """Quadrature points per block of :func:`stiffness_matrix` for ``q`` points: q / ASSEMBLY_BLOCKS, within
    [MIN_ASSEMBLY_BLOCK, MAX_ASSEMBLY_BLOCK]. A function of q alone, so the blocks, and K to the last bit,
    are the same for any number of threads. Several blocks let threads share problems of a few 1e4
    points, which one block of 2^17 left to one thread: K alone, medians of 5, 2026-12-22, one / two
    threads, 2^17 against q / 8 points: 3D shell (54270 points, 7161 DOFs) 1.12 / 1.11 s against 1.20 /
    0.67 s, 2D cantilever h = 0.125 (336493 points) 1.00 / 0.61 s against 0.93 / 0.50 s. Whole solves in
    two threads (medians of 5, alternating): cantilever h = 0.25 0.70 -> 0.61 s, bimaterial disc h = 0.05
    0.26 -> 0.23 s, shell h = 0.32 1.08 -> 0.92 s, Kirsch plate h = 0.125 0.29 -> 0.25 s."""
    return int(np.clip(-(-q // ASSEMBLY_BLOCKS), MIN_ASSEMBLY_BLOCK, MAX_ASSEMBLY_BLOCK))


def _sorted(P):
    """The BSR product P with its blocks sorted by column in each block row (in place). scipy's sparse
    product leaves them unsorted, and PETSc and the canonical sum of the row windows need sorted rows:
    sorting the 3 x 3 blocks here took 0.49 s where sorting K's CSR rows took 0.89 s (3D block, 5.6e4
    DOFs, 2026-12-18), and sorted parts add by merging."""
    P.sort_indices()
    return P


def _isotropic_lame(c, dim, rtol=1e-12):
    """(lambda, mu) if the material matrix c ((nv, nv) or (q, nv, nv), Voigt order of :func:`voigt_pairs`,
    engineering shear) is isotropic, lambda m m^T + mu diag(2 (normal), 1 (shear)), to rounding: scalars
    if c is uniform, else (q,) arrays (None if some lambda or mu is negative). Plane stress and plane
    strain are isotropic with their effective lambda. None if c is not isotropic."""
    pairs = voigt_pairs(dim)
    normal = np.array([i == j for i, j in pairs], dtype=float)
    shear = len(pairs) - 1                                 # a shear row: its diagonal entry is mu
    lam, mu = c[..., 0, 1], c[..., shear, shear]
    iso = (np.asarray(lam)[..., None, None] * np.outer(normal, normal)
           + np.asarray(mu)[..., None, None] * np.diag(np.where(normal > 0, 2.0, 1.0)))
    scale = float(np.abs(c).max()) if c.size else 0.0
    if not np.all(np.isfinite(c)) or scale == 0.0 or np.abs(c - iso).max() > rtol * scale:
        return None
    if c.ndim == 2:
        return float(lam), float(mu)
    if np.all(lam == lam[0]) and np.all(mu == mu[0]):
        return float(lam[0]), float(mu[0])
    if np.any(lam < 0) or np.any(mu < 0):
        return None
    return lam, mu


MAX_MATERIAL_GROUPS = 8           # piecewise constant Lame parameters with at most this many values: one
                                  # Gram product per material (see _isotropic_block), else two over all points
COMBINE_BLOCKS = 1 << 13          # dim x dim blocks of K combined at a time (~0.6 MB in 3D)


def _isotropic_block(g, w, lame, rows, cols, local, n0, n1, n, dim, group=None):
    """One quadrature block's rows n0 .. n1 of K for isotropic material (see :func:`stiffness_matrix`):
    g the gradient values at the block's entries, w their points' weights, rows the point of each entry,
    cols its node, local the block's CSR row pointer. Lame parameters: scalars, per-point arrays, or with
    ``group`` (the material of each of the block's points) per-material arrays indexed by it. CSR, rows
    relative to n0 * dim."""
    lam, mu = lame
    width = (n1 - n0) * dim

    def gram(scale, g, cols, local):                   # blocks sum_q scale_q grad phi_I grad phi_J^T
        G = np.stack(g, -1)[:, None, :] * np.sqrt(scale)[:, None, None]
        m = len(local) - 1
        SL = sp.bsr_matrix((G, cols - n0, local), shape=(m, width))
        SR = sp.bsr_matrix((G, cols, local), shape=(m, n * dim))
        return _sorted(SL.T @ SR)

    def shear(B, factor):                              # blocks factor (S_IJ^T + tr(S_IJ) I) of B = S's
        K = factor * B.transpose(0, 2, 1)
        K[:, np.arange(dim), np.arange(dim)] += factor * np.trace(B, axis1=1, axis2=2)[:, None]
        return K

    def combine(S, lam, mu):
        # K = lambda S + mu (S^T + tr I), written over S's blocks in pieces that stay in cache, the same
        # operations in the same order as the whole-array form, which allocated two more arrays of S's
        # size (fresh memory for every quadrature block). K from the gradients, one thread, same
        # process, 2026-12-18: 3D block h = 0.0625 3.95 s -> 3.20 s, h = 0.04 18.6-19.3 s -> 15.5-15.7 s;
        # 2D cantilever h = 0.0625 unchanged (3.6 s)
        B = S.data
        for b in (B[i:i + COMBINE_BLOCKS] for i in range(0, len(B), COMBINE_BLOCKS)):
            K = shear(b, mu)
            K += lam * b
            b[...] = K
        return S.tocsr()

    if group is not None:
        # piecewise constant: one product per material over its points with its scalar lambda and mu,
        # the parts summed in material order (each exactly symmetric, so the sum is too): one product's
        # multiplications where per-point parameters take two over all points (bimaterial disc, 3164
        # DOFs, 2026-12-22: the assembly's products 0.11 -> 0.06 s)
        K = None
        for k, pos, sub in _material_groups(group, local):
            part = combine(gram(w[pos], [gk[pos] for gk in g], cols[pos], sub), float(lam[k]), float(mu[k]))
            K = part if K is None else K + part
        return K
    if np.ndim(lam) == 0:
        return combine(gram(w, g, cols, local), lam, mu)
    S, M = gram(w * lam[rows], g, cols, local), gram(w * mu[rows], g, cols, local)
    return S.tocsr() + sp.bsr_matrix((shear(M.data, 1.0), M.indices, M.indptr), shape=M.shape).tocsr()


def _material_groups(group, local):
    """For each material k present in ``group`` (one per point of a CSR row pointer ``local``), in
    ascending order: k, the positions of its points' entries, and their own row pointer."""
    count = np.diff(local)
    for k in np.unique(group):
        pts = np.flatnonzero(group == k)
        sub, pos = _row_entries(local[:-1][pts], count[pts])
        yield int(k), pos, sub


def _sum_row_windows(parts, starts, n_rows):
    """Sum of CSR row windows: ``parts`` yields (r0, P) - P holds rows r0 .. r0 + P.shape[0] of an
    (n_rows, n_rows) matrix - and ``starts`` lists every part's r0 in advance. Rows below every later
    part's start are final and leave the running sum, so each entry is added about once when the windows
    advance with the parts (quadrature blocks and nodes both in spatial order); O(nnz * parts) if not."""
    later = np.minimum.accumulate(np.asarray(starts, dtype=np.int64)[::-1])[::-1]    # later[i] = min(starts[i:])
    counts = np.zeros(n_rows, dtype=np.int64)
    out = None                                     # final rows' (indices, data), in ascending row order
    acc, a0 = None, 0                              # running sum over rows a0 .. a0 + acc.shape[0]

    def finish(k):
        nonlocal out
        e = acc.indptr[k]
        counts[a0:a0 + k] = np.diff(acc.indptr[:k + 1])
        if out is None:
            out = mls.Appender([acc.indices.dtype, acc.data.dtype], n_rows)
        out.append([acc.indices[:e], acc.data[:e]], a0 + k)

    for i, (r0, P) in enumerate(parts):
        if acc is not None and later[i] > a0:      # rows a0 .. later[i] receive nothing more
            k = min(int(later[i]) - a0, acc.shape[0])
            finish(k)
            acc, a0 = _drop_rows(acc, k), a0 + k
        if acc is None or acc.shape[0] == 0:
            acc, a0 = P, r0
            continue
        w0, w1 = min(a0, r0), max(a0 + acc.shape[0], r0 + P.shape[0])
        acc = _pad_rows(acc, a0 - w0, w1 - a0 - acc.shape[0]) + _pad_rows(P, r0 - w0, w1 - r0 - P.shape[0])
        a0 = w0
    if acc is None:
        return sp.csr_matrix((n_rows, n_rows))
    finish(acc.shape[0])
    indices, data = out.result()
    itype = np.int32 if max(len(data), n_rows) < np.iinfo(np.int32).max else np.int64
    indptr = np.zeros(n_rows + 1, dtype=itype)
    np.cumsum(counts, out=indptr[1:])
    return sp.csr_matrix((data, indices.astype(itype, copy=False), indptr), shape=(n_rows, n_rows))


def _pattern_positions(K, B):
    """Positions in ``K.data`` of B's entries, in B's order, for CSR K and B of the same shape; None if
    some entry of B lies outside K's pattern. Sorts K's column indices in place (same matrix) and puts B
    in canonical form (duplicates summed, sorted)."""
    if K.shape != B.shape or not sp.isspmatrix_csr(K) or not sp.isspmatrix_csr(B):
        return None
    K.sort_indices()
    B.sum_duplicates()
    if B.nnz == 0:
        return np.zeros(0, dtype=np.int64)
    n = np.int64(K.shape[1])
    rows_b = np.repeat(np.arange(B.shape[0], dtype=np.int64), np.diff(B.indptr))
    keys_b = rows_b * n + B.indices                          # ascending: B is canonical
    rows = np.unique(rows_b)                                 # K's entries in the rows B touches
    length = np.diff(K.indptr)[rows].astype(np.int64)
    _, idx = _row_entries(K.indptr[rows], length)
    keys_k = np.repeat(rows, length) * n + K.indices[idx]   # ascending: K's rows are sorted
    loc = np.searchsorted(keys_k, keys_b)
    if np.any(loc >= len(keys_k)) or np.any(keys_k[loc] != keys_b):      # the second only when all in range
        return None
    return idx[loc]


def _drop_rows(M, k):
    """CSR M without its first k rows, sharing M's entries (M[k:] copies them; 3D block h = 0.04, K from
    the gradients in one thread: 15.04-15.06 s against 15.17-15.20 s, K the same to the bit)."""
    e = M.indptr[k]
    return sp.csr_matrix((M.data[e:], M.indices[e:], M.indptr[k:] - e), shape=(M.shape[0] - k, M.shape[1]))


def _pad_rows(M, top, bottom):
    """CSR M with ``top`` empty rows above and ``bottom`` below (no copy of the entries)."""
    if not top and not bottom:
        return M
    ip = np.concatenate([np.zeros(top, dtype=M.indptr.dtype), M.indptr,
                         np.full(bottom, M.indptr[-1], dtype=M.indptr.dtype)])
    return sp.csr_matrix((M.data, M.indices, ip), shape=(M.shape[0] + top + bottom, M.shape[1]))


def _strain_blocks(g, dim, L=None):
    """Blocks (e, nv, dim) at the pattern entries from gradient values g[k] (e,): the strain-displacement
    blocks B_qI, or with L (nv, nv) or (e, nv, nv) lower triangular, L^T B_qI (sums over the small axes
    skip the structural zeros of B)."""
    pairs = voigt_pairs(dim)
    nv = len(pairs)
    entry = {}                                             # (voigt row b, component j) -> gradient index
    for b, (i, j) in enumerate(pairs):
        entry[b, i] = j
        entry[b, j] = i
    out = np.zeros((len(g[0]), nv, dim))
    for a in range(nv):
        for j in range(dim):
            if L is None:
                if (a, j) in entry:
                    out[:, a, j] = g[entry[a, j]]
                continue
            acc = None
            for b in range(a, nv):
                if (b, j) not in entry or (L.ndim == 2 and L[b, a] == 0.0):
                    continue
                term = (L[b, a] if L.ndim == 2 else L[:, b, a]) * g[entry[b, j]]
                acc = term if acc is None else acc + term
            if acc is not None:
                out[:, a, j] = acc
    return out


def _full_times(c, B):
    """c B for c (nv, nv) or (e, nv, nv) and B (e, nv, dim)."""
    nv = B.shape[1]
    out = np.zeros_like(B)
    for a in range(nv):
        for b in range(nv):
            cab = c[a, b] if c.ndim == 2 else c[:, a, b, None]
            if c.ndim == 2 and cab == 0.0:
                continue
            out[:, a, :] += cab * B[:, b, :]
    return out


def traction_operator(normals, dim):
    """N (dim*q, nv*q): t_k(q) = sum_a N[k, a](q) sigma_a(q), rows component-major, columns Voigt-major."""
    nx = normals
    if dim == 2:
        table = {(0, 0): nx[:, 0], (0, 2): nx[:, 1], (1, 1): nx[:, 1], (1, 2): nx[:, 0]}
        nv = 3
    else:
        table = {(0, 0): nx[:, 0], (0, 3): nx[:, 1], (0, 5): nx[:, 2],
                 (1, 1): nx[:, 1], (1, 3): nx[:, 0], (1, 4): nx[:, 2],
                 (2, 2): nx[:, 2], (2, 4): nx[:, 1], (2, 5): nx[:, 0]}
        nv = 6
    blocks = [[sp.diags(table[(k, a)]) if (k, a) in table else None for a in range(nv)] for k in range(dim)]
    return sp.bmat(blocks, format="csr")


def stiffness_at(scene, points, labels=None):
    """Material matrix at points: (nv, nv) when uniform over the points, else (q, nv, nv). ``labels``
    (the region index of each point, default :meth:`Scene.region_index`) chooses a side at interfaces."""
    labels = scene.region_index(points) if labels is None else np.asarray(labels)
    used = np.unique(labels)
    names = scene.region_names
    if len(used) == 1:
        c = scene.materials[names[used[0]]].stiffness(points)
        return c
    nv = n_voigt(scene.dim)
    out = np.empty((len(points), nv, nv))
    for k in used:
        mask = labels == k
        out[mask] = scene.materials[names[k]].stiffness(points[mask])
    return out


# ----------------------------------------------------------------------------- model
class EFGMModel:
    """Discretised EFGM model of a scene.

    Attributes: ``nodes`` (n, dim); ``K``, ``f``; ``M``, ``C`` (None for static scenes); ``Kb``, ``Rb``
    (penalty and/or Nitsche terms, zero if none); ``G``, ``g`` (Lagrange constraints G U = g, None if
    none); ``radius`` support sizes; ``quadrature`` (points, weights); ``stats``.
    """

    backend = "efgm"

    def __init__(self, scene, nodes, radius, node_bits, timer):
        self.scene = scene
        self.dim = scene.dim
        self.nodes = nodes
        self.radius = radius
        self.node_bits = node_bits
        self.timer = timer
        e = scene.discretization["efgm"]
        self._sf = dict(basis=e["basis"], weight=e["weight"], support=e["support"],
                        condition_limit=max(e["condition_limit"], 1e12))
        self.K = self.f = self.M = self.C = self.G = self.g = None

    @property
    def n_nodes(self):
        return len(self.nodes)

    @property
    def dofs(self):
        return self.n_nodes * self.dim

    def _labels(self, points, labels=None):
        if self.node_bits is None:
            return {}
        labels = self.scene.region_index(points) if labels is None else np.asarray(labels)
        return {"point_labels": labels, "node_bits": self.node_bits}

    def shape(self, points, derivatives=True, values=True, labels=None):
        """(Phi, grads) at points; see :func:`meshfree.mls.shape_functions`. With visibility, each point
        sees the nodes of its region (``labels``, default :meth:`Scene.region_index`: a side at interfaces)."""
        points = np.asarray(points, dtype=float)
        try:
            return mls.shape_functions(self.nodes, points, self.radius, derivatives=derivatives, values=values,
                                       **self._sf, **self._labels(points, labels))
        except SingularMomentError:
            outside = np.nonzero(~self.scene.domain.contains(points))[0] if points.ndim == 2 else []
            if len(outside):                 # the cause, rather than the support it leads to
                raise ValueError(f"point {points[outside[0]]} lies outside the domain ({len(outside)} of "
                                 f"{len(points)} points)") from None
            raise

    def display_mesh(self):
        """(points, cells) shown in ParaView: the gmsh mesh of a gmsh scene, else a Delaunay triangulation
        (tetrahedralisation) of the nodes, simplices outside the domain dropped (display only)."""
        from .fields import delaunay_display_cells
        dom = self.scene.domain
        if hasattr(dom, "vertices") and hasattr(dom, "cells"):
            return np.asarray(dom.vertices), np.asarray(dom.cells)
        return self.nodes, delaunay_display_cells(dom, self.nodes)

    def interpolation(self, points):
        """CSR (m, n_nodes): displacement at points = Phi @ U.reshape(n_nodes, dim)."""
        return self.shape(points, derivatives=False)[0]

    def gradient(self, points):
        """List of dim CSR (m, n_nodes): d/dx_k of the field at points."""
        return self.shape(points)[1]

    def system(self):
        """(K + K^b, f + R^b) of Eq. 9 (static part)."""
        return (self.K + self.Kb).tocsr(), self.f + self.Rb

    @contextlib.contextmanager
    def system_in_place(self):
        """Context manager giving (K + K^b, f + R^b) as :meth:`system` does, without a copy of K when
        K^b's pattern lies within K's (penalty and Nitsche terms couple nodes whose supports meet on the
        boundary, which K couples too): K^b is added into K's own arrays, and the entries it changed are
        restored bit for bit on exit. At 2e6 DOFs the copy is 2 GB of fresh memory. K's rows are sorted
        in place first (the PETSc hand-over needs that anyway)."""
        pos = _pattern_positions(self.K, self.Kb)
        if pos is None:
            yield self.system()
            return
        saved = self.K.data[pos]                      # fancy indexing: a copy of the changed entries
        self.K.data[pos] += self.Kb.data
        try:
            yield self.K, self.f + self.Rb
        finally:
            self.K.data[pos] = saved

    def load_vector(self, t=0.0):
        """External force vector R (dofs,) at time t (loads may depend on t)."""
        return assemble_loads(self.scene, self, t)


def support_radii(scene, nodes, sample_points, node_bits=None, n_shape=0, values=True, sample_labels=None):
    """Node support sizes for a scene: dilation x local node spacing (the scene spacing for generated
    node sets, the distance to the (2 dim)-th nearest node for explicit ones), grown adaptively by
    :func:`meshfree.mls.adaptive_radii` (the paper's adaptive influence domain). With ``n_shape`` > 0,
    returns (radius, Phi, grads): the shape functions at the first n_shape sample points, or None (see
    :func:`meshfree.mls.adaptive_shape_functions`; Phi None also with ``values=False``). With visibility,
    ``sample_labels`` gives the sample points' regions (default :meth:`Scene.region_index`)."""
    e = scene.discretization["efgm"]
    dim = scene.dim
    if isinstance(scene.discretization["nodes"], np.ndarray):
        spacing = mls.local_spacing(nodes)
    else:
        spacing = np.full(len(nodes), scene.discretization["spacing"])
    if sample_labels is None and node_bits is not None:
        sample_labels = scene.region_index(sample_points)
    labels = {} if node_bits is None else {"point_labels": sample_labels, "node_bits": node_bits}
    if e["min_neighbours"] > len(nodes):
        raise SceneError(f"asks for {e['min_neighbours']} neighbours per point, more than the {len(nodes)} nodes",
                         key="discretization.efgm.min_neighbours", source=scene.source)
    try:
        out = mls.adaptive_shape_functions(nodes, sample_points, e["dilation"] * spacing, n_shape, basis=e["basis"],
                                           weight=e["weight"], support=e["support"], adaptive=e["adaptive"],
                                           min_neighbours=e["min_neighbours"], condition_limit=e["condition_limit"],
                                           growth_factor=e["growth_factor"], max_growth_steps=e["max_growth_steps"],
                                           values=values, **labels)
        return out if n_shape else out[0]
    except SingularMomentError as exc:
        raise SingularMomentError(exc.message, point=exc.point, n_neighbours=exc.n_neighbours,
                                  key="discretization.efgm.dilation", source=scene.source) from None


def node_region_bits(scene, nodes):
    """Bitmask (n,) of the regions each node belongs to; nodes on an interface belong to both sides."""
    eps = 1e-6 * scene.discretization["spacing"]
    bits = np.zeros(len(nodes), dtype=np.int64)
    offsets = [np.zeros(scene.dim)]
    for k in range(scene.dim):
        for s in (-1, 1):
            o = np.zeros(scene.dim)
            o[k] = s * eps
            offsets.append(o)
    for o in offsets:
        p = nodes + o
        inside = scene.domain.contains(p)
        bits[inside] |= np.left_shift(1, scene.region_index(p[inside]))
    return bits


def interface_quadrature(scene):
    """Gauss points on the material interfaces of a scene with ``interface`` coupling: (points, weights,
    normals, sides), sides (q, 2) the region indices of the two sides, normals from sides[:, 0] to
    sides[:, 1]; None without coupling. The interfaces are the mesh facets between cells of two regions
    (each cell's region is that of its centroid)."""
    if scene.discretization["efgm"]["interface"] == "none":
        return None
    dom = scene.domain
    if not hasattr(dom, "interface_quadrature"):           # an analytic rectangle or box with box regions
        return box_interface_quadrature(scene, boundary_order(scene))
    labels = scene.region_index(dom.vertices[dom.cells].mean(axis=1))
    return dom.interface_quadrature(labels, boundary_order(scene))


def interface_terms(scene, model, quadrature):
    """Symmetric Nitsche coupling of the two sides of each material interface (visibility makes the
    approximation discontinuous there), added to K^b:
    - int {sigma(u) n} . [v] - int {sigma(v) n} . [u] + int beta [u] . [v], with [u] = u_a - u_b the jump
    from side a to side b (n points from a to b) and the weighted average {sigma n} = g_a sigma_a n +
    g_b sigma_b n, g_a = E_b / (E_a + E_b), g_b = E_a / (E_a + E_b), beta = interface_beta 2 E_a E_b /
    (E_a + E_b) / h (the harmonic mean of the sides' moduli, E = the material's largest Young's
    modulus). These weights keep the stabilisation needed for coercivity bounded by the softer side
    whatever the contrast (Annavarapu et al. 2012). Consistent: the exact solution satisfies it, so the
    method converges at the smooth rate where a shared continuous MLS approximation cannot bend at the
    interface (its energy error then falls as h^(1/2))."""
    pts, w, normals, sides = quadrature
    dim, e = scene.dim, scene.discretization["efgm"]
    modulus = np.array([scene.materials[name].E_max if name in scene.materials else np.nan
                        for name in scene.region_names])
    N, T, E = [], [], []
    for k in range(2):
        Phi, grads = model.shape(pts, labels=sides[:, k])
        c = stiffness_at(scene, pts, sides[:, k])
        N.append(vector_operator(Phi, dim))
        T.append(traction_operator(normals, dim) @ material_operator(c, np.ones(len(pts))) @ strain_operator(grads))
        E.append(modulus[sides[:, k]])
    ga, gb = E[1] / (E[0] + E[1]), E[0] / (E[0] + E[1])
    beta = e["interface_beta"] * 2.0 * E[0] * E[1] / (E[0] + E[1]) / scene.discretization["spacing"]

    def per_row(v):                                                    # rows are component-major
        return sp.diags(np.tile(v, dim))

    jump = N[0] - N[1]
    average = per_row(ga) @ T[0] + per_row(gb) @ T[1]
    cross = jump.T @ per_row(w) @ average
    return (jump.T @ per_row(w * beta) @ jump - cross - cross.T).tocsr()


def domain_quadrature(scene, nodes):
    """Volume Gauss points and weights of a scene: the cells of a gmsh mesh, else background cells (or the
    conforming scheme) cut at the region boxes' faces whenever :func:`cuts_at_regions`, so that every
    region's measure is integrated exactly and no point lies on a region boundary."""
    q = scene.discretization["efgm"]["quadrature"]
    h = scene.discretization["spacing"]
    if hasattr(scene.domain, "cell_quadrature"):          # gmsh meshes integrate on their cells
        order = 3 if q["order"] == "paper" else q["order"]
        return scene.domain.cell_quadrature(order)
    planes = region_planes(scene) if cuts_at_regions(scene) else None
    if q["scheme"] == "conforming":
        order = 4 if q["order"] == "paper" else q["order"]
        if planes is None:
            return scene.domain.conforming_quadrature(h, order)
        return scene.domain.conforming_quadrature(h, order, planes=planes)
    return background_cells(scene.domain, nodes, q["cells"], q["order"], planes=planes)


def cuts_at_regions(scene):
    """True when the volume cells must be cut at the region boxes' faces: the regions carry their own
    materials (moduli or densities), or the interfaces are coupled. A cell straddling two materials would
    integrate both with one rule, and Gauss points on a face would all take one side (on a plate with the
    interface on a node column, 0.531 of the area went to the left half instead of 0.510)."""
    return scene.discretization["efgm"]["interface"] != "none" or len(scene.materials) > 1


def region_planes(scene):
    """Per axis, the coordinates of the region boxes' faces strictly inside the domain's bounding box
    (sorted): where the region of a point can change on an analytic geometry, whose regions are boxes
    in priority order."""
    lo, hi = scene.domain.bbox
    planes = [set() for _ in range(scene.dim)]
    for r in scene.regions:
        if r["box"] is not None:
            for k in range(scene.dim):
                planes[k].update(float(c) for c in r["box"][k] if lo[k] < c < hi[k])
    return [np.array(sorted(p)) for p in planes]


def box_interface_quadrature(scene, order):
    """Gauss points on the interfaces between the box regions of an analytic rectangle or box, in the
    layout of :func:`interface_quadrature`: on every plane of :func:`region_planes`, the tiles of the
    grid cut at all the planes (and divided to about h) whose two sides lie in different regions (the
    region is constant on each side of a tile, since it changes only at the planes)."""
    dim, h = scene.dim, scene.discretization["spacing"]
    lo, hi = scene.domain.bbox
    planes = region_planes(scene)
    eps = 1e-6 * h
    per_tile = order ** (dim - 1)
    out = [[] for _ in range(4)]
    for k in range(dim):
        others = [a for a in range(dim) if a != k]
        tile_lo, tile_size = grid_cells([piecewise_edges(lo[a], hi[a], h, planes[a]) for a in others])
        for c in planes[k]:
            centre = np.empty((len(tile_lo), dim))
            centre[:, others] = tile_lo + 0.5 * tile_size
            centre[:, k] = c
            below, above = centre.copy(), centre.copy()
            below[:, k] -= eps
            above[:, k] += eps
            la, lb = scene.region_index(below), scene.region_index(above)
            keep = (la != lb) & scene.domain.contains(below) & scene.domain.contains(above)
            if not keep.any():
                continue
            q, weights = cell_gauss(tile_lo[keep], tile_size[keep], order)
            pts = np.empty((len(q), dim))
            pts[:, others] = q
            pts[:, k] = c
            normal = np.zeros((int(keep.sum()), dim))
            normal[:, k] = np.where(la[keep] < lb[keep], 1.0, -1.0)       # from the smaller label's side
            sides = np.sort(np.stack([la[keep], lb[keep]], 1), axis=1)
            found = (pts, weights, np.repeat(normal, per_tile, axis=0), np.repeat(sides, per_tile, axis=0))
            for lst, arr in zip(out, found):
                lst.append(arr)
    if not out[0]:
        return np.zeros((0, dim)), np.zeros(0), np.zeros((0, dim)), np.zeros((0, 2), dtype=np.int64)
    return tuple(np.concatenate(lst) for lst in out)


def check_quadrature_count(scene, n_nodes, n_points):
    """K = sum over the quadrature points of B^T D B w has rank at most n_voigt x n_points, so with fewer
    point-strains than DOFs beyond the rigid-body motions it has zero-energy modes for certain; raises
    NumericalError naming the quadrature keys. (A necessary condition only: one Gauss point per cell
    passes it on the 3D block at h = 0.25 and still leaves 19 such modes, which the solve's
    :func:`check_zero_energy` catches.)"""
    dim = scene.dim
    rank = n_voigt(dim) * n_points
    free = dim * n_nodes - (3 if dim == 2 else 6)
    if rank < free:
        q = scene.discretization["efgm"]["quadrature"]
        raise NumericalError(
            f"{n_points} quadrature points x {n_voigt(dim)} strains = {rank} < {free} DOFs beyond the rigid-body "
            f"motions: K has zero-energy modes (order {q['order']!r}, cells {q['cells']!r}); raise "
            "discretization.efgm.quadrature.order or .cells")


def boundary_order(scene):
    q = scene.discretization["efgm"]["quadrature"]
    if q["boundary_order"]:
        return q["boundary_order"]
    return 4 if q["order"] == "paper" else max(2, q["order"])


def assemble_loads(scene, model, t=0.0):
    """External load vector R (dofs,): body forces over the quadrature, tractions and pressures on boundaries."""
    dim, n = scene.dim, model.n_nodes
    f = np.zeros(model.dofs)
    h = scene.discretization["spacing"]
    for load in scene.loads:
        if load["kind"] == "body_force":
            pts, w = model.quadrature
            if load["region"] is not None:
                keep = scene.region_index(pts) == scene.region_names.index(load["region"])
                pts, w = pts[keep], w[keep]
            Phi = model.interpolation(pts)
            val = load["field"](pts, t)
        else:
            pts, w, normals, _ = scene.domain.boundary_quadrature(load["boundary"], h, boundary_order(scene))
            Phi = model.interpolation(pts)
            val = load["field"](pts, t)
            if load["kind"] == "pressure":
                val = -val[:, :1] * normals          # t = -p n, n the outward unit normal
        f += (Phi.T @ (w[:, None] * val)).reshape(-1)
    return f


# A penalty whose diagonal in the rows it touches exceeds K's by more than 1 / eps (4.5e15) leaves K's share of
# those rows below round-off: the penalty block alone is singular on the boundary nodes' supports (fewer
# independent boundary conditions than DOFs there), so K must fix the rest, and without it the solve returns
# wrong displacements with a residual at round-off. Measured on the Timoshenko cantilever (h = 2, where the
# ratio is 1.17 alpha_factor): tip deflection 0.0095168 for alpha_factor 1e12 to 1e16, 0.00950 at 1e17,
# 0.00955 at 1e18, 0.0080 at 1e20, -0.17 at 1e25, -1.8e4 at 1e30, every residual ~2e-16 (2026-12-22). The
# bound is the round-off one, not fitted to this: it refuses 1e16 there, which still gave 6 digits.
PENALTY_ROUNDOFF_RATIO = 1.0 / np.finfo(float).eps


def check_penalty_scale(P, K, key):
    """NumericalError (naming ``key``, the constraint's alpha or alpha_factor) when the penalty matrix P's
    diagonal exceeds K's by more than PENALTY_ROUNDOFF_RATIO in a row P touches (or is not finite)."""
    d_p = P.diagonal()
    rows = d_p != 0
    if not rows.any():
        return
    d_k = np.abs(K.diagonal()[rows])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = float(np.max(np.where(d_k > 0, np.abs(d_p[rows]) / d_k, np.inf)))
    if not ratio <= PENALTY_ROUNDOFF_RATIO:
        raise NumericalError(f"[{key}] ill-conditioned penalty system: the penalty is {ratio:.2e} times K's diagonal "
                             f"in the constrained rows, beyond 1/eps = {PENALTY_ROUNDOFF_RATIO:.1e}, so K's share of "
                             "them is lost to round-off (wrong displacements at a small residual); lower it "
                             "(default alpha_factor 1e3)")


def assemble_constraints(scene, model):
    """Penalty and Nitsche terms (Kb, Rb) and Lagrange constraints (G, g). A penalty too large for K in
    double precision raises NumericalError (:func:`check_penalty_scale`)."""
    dim, ndof = scene.dim, model.dofs
    h = scene.discretization["spacing"]
    Kb = sp.csr_matrix((ndof, ndof))
    Rb = np.zeros(ndof)
    G_rows, g_vals = [], []
    for i, c in enumerate(scene.constraints):
        method = c["method"] or "penalty"
        if method == "dirichlet":
            raise SceneError("strong Dirichlet conditions need interpolating shape functions; EFGM shape "
                             "functions are not (no Kronecker delta): use penalty, nitsche or lagrange",
                             key=f"constraints[{i}].method", source=scene.source)
        pts, w, normals, seg = scene.domain.boundary_quadrature(c["boundary"], h, boundary_order(scene))
        Phi, grads = model.shape(pts, derivatives=(method == "nitsche"))
        ubar = c["field"](pts, 0.0)                                     # (q, dim)
        mask = np.zeros(dim)
        mask[c["components"]] = 1.0
        Nphi = vector_operator(Phi, dim)                                # (dim q, ndof) component-major
        wP = np.concatenate([w * mask[k] for k in range(dim)])          # weights x component projection
        ubar_cm = ubar.T.reshape(-1)
        if method == "penalty":
            alpha = c["alpha"] if c["alpha"] is not None else c["alpha_factor"] * scene.E_max / h
            P = alpha * (Nphi.T @ sp.diags(wP) @ Nphi)
            check_penalty_scale(P, model.K, f"constraints[{i}].{'alpha' if c['alpha'] is not None else 'alpha_factor'}")
            Kb = Kb + P
            Rb = Rb + alpha * (Nphi.T @ (wP * ubar_cm))
        elif method == "nitsche":
            cmat = stiffness_at(scene, pts)
            B = strain_operator(grads)
            Tr = traction_operator(normals, dim) @ material_operator(cmat, np.ones(len(pts))) @ B
            beta = c["beta"] * scene.E_max / h
            WP = sp.diags(wP)
            cross = Nphi.T @ WP @ Tr
            Kb = Kb - cross - cross.T + beta * (Nphi.T @ WP @ Nphi)
            Rb = Rb - Tr.T @ (wP * ubar_cm) + beta * (Nphi.T @ (wP * ubar_cm))
        else:  # lagrange: piecewise-constant multipliers on boundary pieces of size ~h
            n_seg = int(seg.max()) + 1
            S = sp.csr_matrix((w, (seg, np.arange(len(pts)))), shape=(n_seg, len(pts)))
            for k in c["components"]:
                G_rows.append(S @ Phi @ component_selector(model.n_nodes, dim, k))
                g_vals.append(S @ ubar[:, k])
    G = sp.vstack(G_rows, format="csr") if G_rows else None
    g = np.concatenate(g_vals) if g_vals else None
    return Kb.tocsr(), Rb, G, g


def discretize(scene, **overrides):
    """Build the EFGM model of ``scene`` (see module docstring). Returns :class:`EFGMModel`."""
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


# systems with at least this many unknowns use PETSc/MUMPS for direct solves when available (below it,
# SuperLU is as fast and avoids initialising PETSc/MPI, ~0.5 s once per process). Measured on the EFGM
# cantilever, median of 7: 594 unknowns 3.1 ms MUMPS vs 3.2 ms SuperLU, 1274: 6.3 vs 11.2 ms,
# 4850: 41 vs 102 ms
PETSC_MIN_SIZE = 1000


def solve_linear(A, b, G=None, g=None, method="auto", tol=1e-10, nodes=None, info=None, definite=False,
                 definite_small=False, soft_mode=None):
    """Solve A x = b, or the saddle point [[A, G^T], [G, 0]] [x; lam] = [b; g]. Returns (x, lam).
    With a dict ``info``, fills it with the record of what ran (:func:`solver_info`): the solver that
    produced x, its iterations, whether a CG fell back to the direct solve, the relative residual.

    ``method="direct"``: a sparse direct solve - MUMPS through petsc4py (LDL^T if the matrix is
    symmetric to rounding, else LU) for systems of PETSC_MIN_SIZE unknowns or more when petsc4py with
    MUMPS is installed, otherwise SuperLU (scipy splu). ``method="cg"``: conjugate gradients
    preconditioned by PETSc's smoothed-aggregation AMG (GAMG) with the rigid-body modes of ``nodes``
    (n_nodes, dim) as near-null space; this keeps the iteration count flat under refinement (16 on the
    cantilever from 5e3 to 1.2e6 DOFs) where the direct solve's cost per DOF grows. ``method="auto"``
    (default): "cg" for systems with AMG_MIN_NNZ (3D: AMG_MIN_NNZ_3D) nonzeros or more and no
    multipliers, else "direct"; 3D EFGM systems from AMG_TRY_NNZ_3D nonzeros try "cg" first and give up
    for "direct" when CG projects more than CG_GIVE_UP_ITERATIONS iterations
    (measured: the direct solve's fill grows with the nonzeros per row, so AMG wins first for EFGM -
    11.5 s vs 13.8 s at 3e5 DOFs, 2.5e7 nonzeros - while MUMPS stays faster for P1 at the same DOFs,
    2.0 s vs 3.0 s, 5e6 nonzeros); a CG that does not converge, or stalls (CG_STALL_WINDOW), falls back
    to the direct solve.
    Raises NumericalError if the solution is not finite or the relative residual exceeds 1e-6
    (an ill-conditioned system, e.g. a penalty far too large), and with ``definite=True`` (A should be
    positive definite) if MUMPS's LDL^T finds more negative pivots than there are multipliers: an
    unstable symmetric Nitsche term, which LDL^T with pivoting would otherwise solve without complaint
    (the check needs the MUMPS path, PETSC_MIN_SIZE unknowns or more; CG fails on such a matrix and falls
    back to it). With ``definite_small=True`` too, systems without multipliers that SuperLU solves (below
    PETSC_MIN_SIZE) are checked as well, at the cost of a second factorisation (:func:`superlu_inertia`);
    :func:`solve` asks for it when the scene has Nitsche terms, the one known source of indefiniteness.
    With a dict ``soft_mode``, a direct solve also runs SOFT_MODE_STEPS steps of inverse iteration with
    its factorisation (a seeded random start; on the saddle point, the constrained inverse) and stores
    the unit vector it converges to, A's softest mode, as ``soft_mode["vector"]`` (the first n entries);
    CG solves leave it empty (see :func:`zero_energy_ratio`)."""
    n = A.shape[0]
    # kept in CSR: PETSc takes CSR, and only the SuperLU fallback needs a CSC copy
    if G is not None:
        S = sp.bmat([[A, G.T], [G, None]], format="csr")
        rhs = np.concatenate([b, g])
    else:
        S, rhs = A.tocsr(), b
    give_up = None
    if method == "auto":
        dim = 2 if nodes is None else np.asarray(nodes).shape[1]
        method = "cg" if (G is None and A.nnz >= (AMG_MIN_NNZ if dim < 3 else AMG_MIN_NNZ_3D)) else "direct"
        if method == "direct" and G is None and nodes is not None and A.nnz >= AMG_TRY_NNZ_3D and wide_3d(A, dim):
            method, give_up = "cg", CG_GIVE_UP_ITERATIONS
    if not (np.all(np.isfinite(S.data)) and np.all(np.isfinite(rhs))):
        raise NumericalError("the system has non-finite entries (overflow: a penalty alpha or modulus near the "
                             "float limit?)")
    x = None
    ran = {"requested": method, "solver": None, "iterations": 0, "fallback": False, "fallback_iterations": 0}
    if method == "cg" and G is None:
        petsc = {}
        x = _amg_cg_solve(A, b, nodes, tol, report=petsc, give_up=give_up)
        ran.update(solver=f"cg_{petsc.get('preconditioner', 'gamg')}", iterations=petsc.get("iterations", 0))
        if x is None and nodes is None:
            count = [0]
            callback = lambda xk: count.__setitem__(0, count[0] + 1)
            x, flag = (spla.cg(S, rhs, tol=tol, maxiter=10 * n, callback=callback) if _cg_has_tol()
                       else spla.cg(S, rhs, rtol=tol, maxiter=10 * n, callback=callback))
            ran.update(solver="cg_scipy", iterations=count[0])
            if flag != 0:
                x = None
        ran["fallback"] = x is None
        if x is None:
            ran["fallback_iterations"] = ran["iterations"]
    if x is None:
        factor = {}
        iterate = None
        if soft_mode is not None:
            def iterate(solve):
                soft_mode["vector"] = softest_mode(solve, n, S.shape[0])
        x = _mumps_solve(S, rhs, factor, iterate=iterate) if S.shape[0] >= PETSC_MIN_SIZE else None
        ran.update(solver="mumps", iterations=0)
        # the saddle point of a positive definite A has one negative eigenvalue per multiplier
        expected = 0 if G is None else G.shape[0]
        by = "MUMPS's LDL^T"
        if definite and x is None and definite_small and G is None:
            factor["negative_pivots"], by = superlu_inertia(S), "a symmetric SuperLU factorisation"
        if definite and (factor.get("negative_pivots") or 0) > expected:
            raise NumericalError(f"the system matrix is indefinite ({factor['negative_pivots'] - expected} negative "
                                 f"eigenvalues in {by}): a symmetric Nitsche term with too small a beta "
                                 "(constraints[].beta, discretization.efgm.interface_beta) or a non-positive material")
        if x is None:
            ran["solver"] = "superlu"
            try:
                lu = spla.splu(S.tocsc())
            except RuntimeError as exc:
                raise NumericalError(f"system matrix is singular ({exc}); check constraints and quadrature") from None
            x = lu.solve(rhs)
            if iterate is not None:
                iterate(lu.solve)
    if not np.all(np.isfinite(x)):
        raise NumericalError("solution contains NaN or inf: the system is singular or ill-conditioned")
    with np.errstate(over="ignore", invalid="ignore"):
        res = np.linalg.norm(S @ x - rhs) / max(np.linalg.norm(rhs), 1e-300)
    if not np.isfinite(res):
        raise NumericalError("the residual overflows: the system's entries are near the float limit (a penalty "
                             "alpha or modulus far too large?)")
    if not res <= 1e-6:
        raise NumericalError(f"relative residual {res:.2e} > 1e-6: the system is ill-conditioned")
    if info is not None:
        info.update(solver_info(**ran, relative_residual=res))
    return (x[:n], x[n:]) if G is not None else (x, None)


# Zero-energy modes (an under-integrating quadrature). The softest mode v of the system, found by
# SOFT_MODE_STEPS inverse iterations with the direct solve's factorisation, is judged by the ratio of its
# strain energy v.K v (K the stiffness alone, without constraint terms) to the difference energy
# 1/2 sum_rc |K_rc| (v_r - v_c')^2 (c' the dof of column c's node with row r's component) - a graph
# Laplacian with K's weights, zero on translations, of the order of v.K v for a smooth field, far larger
# for a field that oscillates from node to node with no strain at the quadrature points. Measured
# (2026-12-21, 2 steps from a seeded random start): properly integrated, 6.2e-3 to 6.7e-3 on the 2D
# Timoshenko cantilever at h = 1 to 0.125 (it does not fall with h), 4.2e-3 / 4.4e-3 on the clamped 3D
# block of examples/cantilever_3d.toml at h = 0.25 / 0.16; it falls as ~0.1 (D/L)^2 with a beam's
# slenderness (D = 3: 3.9e-4, D = 1.2: 6.0e-5 at L = 48) and with 1 - 2 nu in plane strain (nu = 0.4999:
# 6.4e-6, 0.499999: 2.5e-7; the 3D block at 0.4999: 3.3e-6). One Gauss point per cell on the 3D block:
# 8.9e-11 at h = 0.25 and 5.1e-12 at h = 0.125, which MUMPS solves with a relative residual ~1e-11 and
# nothing else notices. ZERO_ENERGY_RATIO sits between: a beam of aspect ratio ~1e4 passes. Two steps:
# after one, the block at h = 0.2 with one point per cell still reads 1.6e-9 (4.4e-11 after two, 4.1e-11
# after three); a properly integrated system's ratio only falls towards its converged value with steps.
ZERO_ENERGY_RATIO = 1e-9
SOFT_MODE_STEPS = 2
SOFT_MODE_SEED = 20261221


def softest_mode(solve, n, size, steps=SOFT_MODE_STEPS):
    """Inverse iteration with ``solve(r)`` = S^-1 r, S of order ``size`` (the first n rows the primal
    unknowns, the rest multipliers, whose right-hand side stays zero): the unit primal vector after
    ``steps`` steps from a seeded random start."""
    v = np.random.default_rng(SOFT_MODE_SEED).standard_normal(n)
    r = np.zeros(size)
    for _ in range(steps):
        r[:n] = v / np.linalg.norm(v)
        v = solve(r)[:n]
        if not np.all(np.isfinite(v)) or not np.any(v):
            return None
    return v / np.linalg.norm(v)


def zero_energy_ratio(energy, K, v, dim):
    """The ratio of a vector's strain energy ``energy`` (v.K v) to its difference energy
    1/2 sum_rc |K_rc| (v_r - v_c')^2 over K's entries (c' the dof of column c's node with row r's
    component): of order 1e-3 for the smooth softest mode of a properly integrated cantilever, at
    rounding level for a zero-energy mode of an under-integrated K (see ZERO_ENERGY_RATIO)."""
    # expanded per component j: sum_rc |K_rc| (v_r^2 - 2 v_r V_cj + V_cj^2) over the rows r of component
    # j (V the nodal values, (n_nodes, dim); V_cj the value of column c's node), all terms from one
    # product of |K| with 1 + 2 dim columns (2.5x faster than differences entry by entry; the same to 1e-13)
    K = K.tocsr()
    W = sp.csr_matrix((np.abs(K.data), K.indices, K.indptr), shape=K.shape)
    V = np.asarray(v, dtype=float).reshape(-1, dim)
    X = np.empty((K.shape[0], 1 + 2 * dim))
    X[:, 0] = 1.0
    for j in range(dim):
        X[:, 1 + j] = np.repeat(V[:, j], dim)
        X[:, 1 + dim + j] = np.repeat(V[:, j] ** 2, dim)
    Y = (W @ X).reshape(-1, dim, 1 + 2 * dim)
    spread = 0.5 * sum(float(np.sum(V[:, j] ** 2 * Y[:, j, 0] - 2.0 * V[:, j] * Y[:, j, 1 + j]
                                    + Y[:, j, 1 + dim + j])) for j in range(dim))
    return float(energy) / spread if spread > 0 else np.inf


def superlu_inertia(S):
    """The number of negative eigenvalues of the symmetric sparse matrix S, from a SuperLU factorisation
    in symmetric mode without pivoting: P S P^T = L U with U = D L^T, so diag(U) has the signs of S's
    eigenvalues (Sylvester's law of inertia). None when SuperLU pivoted anyway (a zero pivot; the count
    would not be the inertia) or the factorisation failed. Matches numpy.linalg.eigvalsh on the
    cantilever with unstable Nitsche terms (7, 10, 9 and 13 negative at 350 and 594 DOFs)."""
    try:
        lu = spla.splu(sp.csc_matrix(S), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None
    return int(np.count_nonzero(lu.U.diagonal() < 0))


def solver_info(requested, solver, iterations, fallback, relative_residual, fallback_iterations=0):
    """The ``stats["solver"]`` record of a solve, the same for both backends: the method requested
    ("auto" resolved to "cg" or "direct"), the solver that produced the solution ("mumps", "superlu",
    "cg_gamg", "cg_aggregation" or "cg_scipy"), its iterations (0 for direct solves), whether a CG that
    failed (did not converge, stalled or gave up) fell back to the direct solve and the iterations that CG
    ran first (0 without a fallback), and the relative residual |S x - rhs| / |rhs|."""
    return {"requested": requested, "solver": solver, "iterations": int(iterations), "fallback": bool(fallback),
            "fallback_iterations": int(fallback_iterations), "relative_residual": float(relative_residual)}


AMG_MIN_NNZ = 15_000_000
# 3D EFGM (dilation 2: ~550-650 nonzeros per row): the direct solve's fill grows fast with the size, CG +
# geometric aggregation (meshfree.aggregation) converges in a flat 20-60 iterations on the clamped block of
# examples/cantilever_3d.toml and on the spherical shell of studies/tradeoff. Measured 2026-12-21, MUMPS /
# CG + aggregation, one process: block 1.6e6 nonzeros 0.26 / 0.44 s (44 iterations), 4.0e6 0.80 / 0.88 s
# (48), 8.1e6 3.6 / 2.5 s (51); shell 1.4e6 0.37 / 0.24 s (28), 3.7e6 1.6 / 0.56 s (23), 7.4e6 4.1 / 1.3 s
# (23). (The shell used to need 200-300 iterations under every AMG variant, which kept 3D direct up to
# 1.5e7 nonzeros: its polar quadrature cells were ~sqrt(2 h r) long, a quadrature defect since fixed in
# meshfree.geometry.SphericalShell.) From AMG_TRY_NNZ_3D to AMG_MIN_NNZ_3D nonzeros, 3D EFGM ("auto") tries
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


def _petsc_solve(S, rhs, configure, accept=lambda reason: reason >= 0, report=None, inspect=None):
    """Solve S x = rhs with a PETSc KSP set up by ``configure(ksp, M, PETSc)``; petsc4py is imported
    here, only when needed. Returns None when petsc4py is unavailable, PETSc fails, or ``accept`` rejects
    the converged reason (the caller then falls back). A dict ``report`` gets the KSP's iterations and
    converged reason; ``inspect(ksp)`` runs after the solve, before the KSP is destroyed."""
    try:
        from petsc4py import PETSc
    except ImportError:
        return None
    M = ksp = None
    try:
        M = petsc_aij(S)
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        configure(ksp, M, PETSc)
        x, b = M.createVecs()
        b.setArray(np.ascontiguousarray(rhs, dtype=float))
        ksp.solve(b, x)
        if report is not None:
            report.update(iterations=int(ksp.getIterationNumber()), reason=int(ksp.getConvergedReason()))
        if inspect is not None:
            inspect(ksp)
        if not accept(ksp.getConvergedReason()):
            return None
        return x.getArray().copy()
    except PETSc.Error:
        return None
    finally:
        for obj in (ksp, M):
            if obj is not None:
                obj.destroy()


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
# Wide 3D rows take CG + geometric aggregation (meshfree.aggregation: cubes of 3 node spacings, the
# rigid-body modes' QR per aggregate, PCMG with Galerkin coarse operators) instead of GAMG: it skips
# GAMG's graph step and its cubic aggregates take fewer iterations. Same process, setup + solve to a true
# residual of 1e-10, block of examples/cantilever_3d.toml, both on block copies of K:
# 1.5e4 DOFs 2.1 s (51 iterations) vs 2.4 s (55), 2e5 DOFs 40.1 s (58) vs 47.6 s (66), 3.1e5 DOFs 67.2 s
# (65) vs 82.0 s (80) (python -m studies.performance.aggregation_3d, 2026-12-17); with the coarse operators
# formed here and the finest residual on SBAIJ (_aggregation_levels) 5.6e4 DOFs 8.65 s (56) vs 11.2 s (61),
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
            A = _sorted(Pb.T @ _sorted(A @ Pb))
        else:
            A = sp.csr_matrix(P.T @ (A @ P))
        C = A.tocsr()
        C.sort_indices()
        out.append(C)
    return out


def _aggregation_levels(ksp, M, S, prolongators, PETSc, opts, prefix):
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
    """A ``configure`` for :func:`_petsc_solve`: CG with the PC ``pc_type`` and the PETSc ``options``
    (keys without prefix) under ``prefix``, the rigid-body near-null space of ``nodes`` (if given),
    relative tolerance ``tol`` on the true residual |b - A x| / |b| (PETSc's CG default, the preconditioned
    residual, ran 40 iterations to 9e-8 true residual on the 3D cantilever at 1.5e4 DOFs and reached 6e-7 at
    3.1e5 DOFs, near solve_linear's 1e-6 rejection: the penalty rows dominate the true residual and the
    preconditioner hides them; the true residual to 1e-10 took 56 there and 15 instead of 16 in 2D). The
    matrix is flagged SPD (CG assumes it anyway), which spares GAMG symmetrising its graph. With ``blocks``
    (the scipy CSR matrix of M; GAMG or aggregation), CG and the finest level run on block copies of it
    (:func:`_block_fine_level`, :func:`_aggregation_levels`). CG stops early, unconverged, when it stalls
    (over ``stall_window`` iterations; 0: never), and with ``give_up`` (iterations)
    when it projects more (:func:`give_up_test`). ``pc_type="aggregation"`` is PCMG
    on ``prolongators`` (scipy, finest first; :func:`meshfree.aggregation.hierarchy`) with Galerkin coarse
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
            _aggregation_levels(ksp, M, blocks, prolongators, PETSc, opts, prefix)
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


def _amg_cg_solve(A, b, nodes, tol, report=None, give_up=None, preconditioner=None):
    """CG + multigrid (PETSc) with the rigid-body near-null space; None if unavailable, not converged or
    given up (``give_up``: see :func:`cg_configure`). ``preconditioner`` "gamg" or "aggregation"
    (geometric aggregation of ``nodes``, :mod:`meshfree.aggregation`); default: "aggregation" for wide 3D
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
    return _petsc_solve(A, b, configure, accept=lambda reason: reason > 0, report=report)


def _is_symmetric(S, rtol=1e-13):
    D = (S - S.T).tocsr()
    return D.nnz == 0 or abs(D).max() <= rtol * abs(S).max()


def petsc_aij(S):
    """scipy.sparse matrix -> assembled sequential PETSc AIJ matrix (petsc4py imported by the caller).
    A CSR matrix with PETSc's index type is shared, not copied (at 2e6 DOFs a copy is 2 GB and ~2 s);
    its column indices are sorted in place first if they are not (PETSc needs sorted rows), and PETSc
    keeps a reference to the arrays for the matrix's lifetime. The solvers here do not change the
    operator's values."""
    from petsc4py import PETSc
    A = S if sp.isspmatrix_csr(S) else sp.csr_matrix(S)
    A.sort_indices()
    it = PETSc.IntType
    csr = (A.indptr.astype(it, copy=False), A.indices.astype(it, copy=False),
           np.ascontiguousarray(A.data, dtype=PETSc.ScalarType))
    M = PETSc.Mat().createAIJWithArrays(size=A.shape, csr=csr, comm=PETSc.COMM_SELF)
    M.assemble()
    return M


def _mumps_solve(S, rhs, report=None, iterate=None):
    """Direct solve with MUMPS via petsc4py: LDL^T (with pivoting) if S is symmetric to rounding, else
    LU. Returns None when petsc4py or MUMPS is unavailable or the factorisation fails (the caller then
    uses SuperLU). A dict ``report`` gets ``negative_pivots``, the LDL^T's count of negative pivots
    (MUMPS INFOG(12): the matrix's negative eigenvalues), or None after an LU. ``iterate(solve)``, if
    given, runs after the solve with ``solve(r)`` = S^-1 r by the same factorisation."""
    symmetric = _is_symmetric(S)

    def configure(ksp, M, PETSc):
        ksp.setOperators(M)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky" if symmetric else "lu")
        pc.setFactorSolverType("mumps")

    def inspect(ksp):
        if report is not None:
            report["negative_pivots"] = int(ksp.getPC().getFactorMatrix().getMumpsInfog(12)) if symmetric else None
        if iterate is not None:
            y, r = ksp.getOperators()[0].createVecs()

            def solve(v):
                r.setArray(np.ascontiguousarray(v, dtype=float))
                ksp.solve(r, y)
                return y.getArray().copy()
            iterate(solve)

    return _petsc_solve(S, rhs, configure, inspect=inspect)


def _cg_has_tol():
    import inspect
    return "tol" in inspect.signature(spla.cg).parameters


def has_nitsche(scene):
    """True if the scene's EFGM system has symmetric Nitsche terms (constraints or material interfaces)."""
    return (any(c["method"] == "nitsche" for c in scene.constraints)
            or scene.discretization["efgm"]["interface"] == "nitsche")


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
    quadrature_cells, quadrature_order, quadrature_scheme, quadrature_boundary_order.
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
