"""Sparse operators on shape-function matrices: the vector (displacement), strain (B, Voigt order),
material (block diagonal C w) and traction (sigma n) operators. Rows are component-major.
"""

import numpy as np
import scipy.sparse as sp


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
