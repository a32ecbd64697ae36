"""The stiffness matrix K = sum_q B_q^T C_q B_q w_q (Eq. 11), assembled in blocks of quadrature points on
the worker threads: for piecewise constant isotropic materials from Gram products of the shape-function
gradients (one per material), otherwise through the full strain operator.
"""

import numpy as np
import scipy.sparse as sp

from ..solvers.petsc import sorted_blocks
from .neighbours import run_positions
from .mls import Appender
from .workers import in_order, threads
from .operators import _common_pattern, _same_pattern, voigt_pairs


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
    The blocks' products run in :func:`meshfree.efgm.workers.threads` worker threads (scipy's sparse products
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
        return n0 * dim, sorted_blocks(SL.T @ SR).tocsr()

    jobs = ((None, part, r) for r in ranges)
    parts = (P for _, P in in_order(jobs, threads() if len(ranges) > 1 else 1))
    K = _sum_row_windows(parts, [f * dim for f in first_node], n * dim)
    if not symmetric:
        K = 0.5 * (K + K.T)
    return K.tocsr()


def _row_entries(start, count):
    """Rows of a CSR matrix taken out as a smaller CSR: for rows whose entries begin at ``start`` (their
    indptr values) and number ``count``, the new row pointer (len + 1, int64) and the positions of their
    entries in the old arrays, row by row (:func:`meshfree.efgm.neighbours.run_positions`)."""
    count = np.asarray(count, dtype=np.int64)
    pointer = np.zeros(len(count) + 1, dtype=np.int64)
    np.cumsum(count, out=pointer[1:])
    return pointer, run_positions(np.asarray(start, dtype=np.int64), count)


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
        return sorted_blocks(SL.T @ SR)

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
            out = Appender([acc.indices.dtype, acc.data.dtype], n_rows)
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
