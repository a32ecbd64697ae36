"""Moving least squares (MLS) shape functions of the element-free Galerkin method (Section II.A.2).

phi_I(x) = p(x)^T A(x)^-1 w_I(x) p(x_I),  A(x) = sum_I w_I(x) p(x_I) p(x_I)^T,

with the basis shifted to the evaluation point and scaled by the local support size,
p(y) = p((y - x) / s), so the moment matrix stays well conditioned at any coordinate offset or scale.
Because the shift is a fixed linear change of basis, derivatives are taken with the centre frozen and
then evaluated at y = x, where p(0) = e_0 and dp/dx_k = e_{k+1} / s.

All evaluation is batched: neighbours are padded to a fixed width with a mask, array axes are always
(n_points, n_neighbours). Implementation notes (the performance study, ``studies/performance``,
measures each choice):

* the neighbour search (:mod:`.neighbours`) bins the nodes on a uniform cell grid (cell = a third of the
  largest support); the candidates of a point are contiguous runs of cell-sorted nodes, one per cell of the
  leading axes, cut to the chord of the largest support ball (circles: about 2/3 fewer candidates than the
  enclosing box in 3D), filtered by each node's own support and sorted by node index, all in whole-array
  operations; per-candidate values come from ``ndarray.take`` with intp indices (the point of each candidate
  from a running sum of steps, :func:`meshfree.efgm.neighbours._segment_ids`, not a repeat per coordinate),
  the fastest NumPy gather (1.09-1.13x faster shape functions than repeats and int32 fancy indexing, then
  1.04x from the running sum; same bits);
* the small symmetric moment matrices (:mod:`.moments`) are stored entry-wise, ``A[a][b]`` an (n_points,) array, and
  factorised by an unrolled Cholesky over the basis axis (n_basis <= 10), which also gives the cheap
  bound cond_2(A) <= tr(A) tr(A^-1) (at most n_basis^2 times too large); only points whose bound
  exceeds the limit get the exact SVD condition number, so the accept/reject decisions and the
  error messages are those of an SVD of every matrix;
* points are processed in blocks (a loop over blocks of thousands of points, not over points): the
  neighbour search in blocks of ~BLOCK_ENTRIES candidates, the evaluation in jobs of several such
  blocks, whose rows are evaluated in chunks grouped by neighbour count, so a chunk is padded to its
  own widest row (scattered nodes: the widest row is ~1.5-2x the mean; 2D, padded entries 1.08x the
  real ones with jobs, 1.25x with one block per job), and the entries are written straight into CSR
  order; the value and gradient matrices share one sparsity pattern;
* with more than one thread (:func:`meshfree.efgm.workers.threads`), the calling thread finds each block's
  candidate runs, whose count sizes the next block, and worker threads do the rest of each job of blocks;
  blocks and jobs are cut as in one thread, so the entries are the same to the last bit.
  :func:`meshfree.efgm.workers.in_order` runs such jobs; the stiffness assembly
  (:func:`meshfree.efgm.stiffness_matrix`) runs its blocks with it too.
"""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..errors import SceneError, SingularMomentError
from .moments import WEIGHTS  # noqa: F401  (re-exported: the weights a scene may name)
from .moments import (SAFETY, _backward, _basis_list, _cholesky, _combine, _cond_bound, _dot, _forward,
                      _moment_matrix, _svd_condition, n_basis)
from .neighbours import Neighbours, _Support, _radius_array
from .workers import in_order, threads


BASES = ("linear", "quadratic")
SUPPORTS = ("circle", "rectangle")

# points x candidates handled per neighbour-search block (~1 MB temporaries)
BLOCK_ENTRIES = 1 << 17
# candidates per evaluation job: several neighbour-search blocks, so that the rows grouped by neighbour
# count (below) pad less (2D scattered nodes: 1.08x padded entries instead of 1.25x); at most so large
# that a problem makes MIN_JOBS jobs (for the worker threads)
JOB_ENTRIES = 1 << 19
MIN_JOBS = 8
# padded entries per evaluation chunk (rows grouped by neighbour count), and the fewest rows per chunk
EVAL_ENTRIES = 1 << 15
MIN_CHUNK = 512
FIRST_BLOCK = 2048




class _Blocks:
    """(start, stop) ranges of points; set ``width`` (mean candidates per point) to size later blocks."""

    def __init__(self, n_points):
        self.n_points, self.width = n_points, 0

    def __iter__(self):
        start, size = 0, FIRST_BLOCK
        while start < self.n_points:
            stop = min(self.n_points, start + size)
            yield start, stop
            if self.width:
                size = int(np.clip(BLOCK_ENTRIES / self.width, 256, 1 << 16))
            start = stop


def _canonical(index, mask):
    """True if every row is left-packed and strictly increasing (a canonical CSR row)."""
    packed = np.all(mask[:, 1:] <= mask[:, :-1])
    increasing = np.all((index[:, 1:] > index[:, :-1]) | ~mask[:, 1:])
    return bool(packed and increasing)


def _evaluate(sup, x, index, mask, count, basis, weight, derivatives):
    """Shape functions at the points ``x`` with padded neighbours (index, mask, count): returns
    (phi (m, k), dphi (dim x (m, k)) or None, A, L, inv, ok) - the last four for the condition check."""
    dim = sup.dim
    nbas = n_basis(dim, basis)
    w, dw, diff = sup.weights(x, index, mask, weight, derivatives)
    scale = sup.scale(index, mask, count)
    P = _basis_list(diff, scale, basis)
    A = _moment_matrix(w, P)
    L, inv, ok = _cholesky(A)
    # gamma = A^-1 e_0: the first column of L^-1 is the forward solve of e_0
    gamma = _backward(L, inv, _forward(L, inv, [np.ones(len(x))] + [None] * (nbas - 1)))
    Pg = _combine(P, gamma)
    phi = w * Pg
    dphi = None
    if derivatives:
        dphi = []
        for k in range(dim):
            u = dw[k] * Pg                                  # dA_k gamma = sum_j dw_kj Pg_j p_j
            rhs = [-_dot(u, P[a]) for a in range(nbas)]
            rhs[1 + k] = rhs[1 + k] + 1.0 / scale
            dg = _backward(L, inv, _forward(L, inv, rhs))
            Pdg = _combine(P, dg)
            Pdg *= w
            Pdg += u
            dphi.append(Pdg)
    return phi, dphi, A, L, inv, ok


def _chunks(count):
    """Rows of a block grouped by neighbour count (ascending), in pieces of about EVAL_ENTRIES padded
    entries, so each piece is padded to its own largest count rather than the block's."""
    m = len(count)
    per = max(int(EVAL_ENTRIES // max(float(count.mean()) if m else 1.0, 1.0)), MIN_CHUNK)
    if m <= per:
        return [None]
    order = np.argsort(count, kind="stable")
    return [order[i:i + per] for i in range(0, m, per)]


def _check_moments(A, L, inv, ok, count, need, nbas, condition_limit):
    """The rows of a block that fail the support check, and their condition numbers: fewer than ``need``
    neighbours, a failed Cholesky factorisation, or a scaled moment matrix whose condition number exceeds
    ``condition_limit`` (cond = inf with fewer neighbours than the nbas basis terms). The cheap bound of
    :func:`_cond_bound` picks the rows whose exact (SVD) condition number is computed."""
    with np.errstate(all="ignore"):
        bound = _cond_bound(A, L, inv)
    check = np.nonzero(~ok | ~(bound <= SAFETY * condition_limit) | (count < need))[0]
    if not len(check):
        return check, np.zeros(0)
    cond = _svd_condition(A, check)
    cond[count[check] < nbas] = np.inf
    fail = ~np.isfinite(cond) | (cond > condition_limit) | (count[check] < need) | ~ok[check]
    return check[fail], cond[fail]


def _block_job(sup, x, labels, runs, neighbours, *args):
    """One job of :func:`_evaluate_blocks`: the neighbours of its points (from the candidate ``runs`` of
    each of its neighbour-search blocks, a list of (start, stop, runs) with rows local to the job, or
    the given ``neighbours`` (index, mask, count)), then :func:`_evaluate_block` over all its points. A
    pure function of its arguments, so jobs may run in worker threads (:func:`threads`). Returns
    (index, mask, count, cols, entries, failing rows, their condition numbers); index and mask are None
    unless given."""
    if neighbours is None:
        parts = [sup.flat_neighbours(x[a:b], None if labels is None else labels[a:b], r) for a, b, r in runs]
        count = np.concatenate([p[0] for p in parts])
        cols = np.concatenate([p[1] for p in parts])
        index = mask = None
    else:
        index, mask, count = neighbours
        cols = index[mask]
    return (index, mask, count) + _evaluate_block(sup, x, count, cols, *args)


def _evaluate_block(sup, x, count, cols, basis, weight, derivatives, condition_limit, need, nbas,
                    n_values, values):
    """The entries [phi, dphi_dx, ...] of points ``x`` with ``count`` neighbours each, the nodes ``cols``
    row by row (CSR order; see :func:`_evaluate_blocks`), and the failing rows (local) with their
    condition numbers. Rows are evaluated in chunks grouped by count (:func:`_chunks`), each padded to
    its own widest row; padded slots repeat the first entry's node and are masked out."""
    entries = [np.empty(len(cols)) for _ in range(n_values)]
    row_start = np.cumsum(count) - count
    source = cols if len(cols) else np.zeros(1, dtype=np.intp)
    bad, bad_cond = [], []
    for rows in _chunks(count):
        ct = count if rows is None else count[rows]
        width = max(int(ct.max()) if len(ct) else 0, 1)
        mk = np.arange(width) < ct[:, None]
        offsets = (row_start if rows is None else row_start[rows])[:, None] + np.arange(width)
        offsets[~mk] = 0
        ix = source.take(offsets)
        xi = x if rows is None else x[rows]
        phi, dphi, A, L, inv, ok = _evaluate(sup, xi, ix, mk, ct, basis, weight, derivatives)
        fail, cond = _check_moments(A, L, inv, ok, ct, need, nbas, condition_limit)
        if len(fail):
            bad.append(fail if rows is None else rows[fail])
            bad_cond.append(cond)
        out = ([phi] if values else []) + (dphi or [])
        sel = np.flatnonzero(mk)
        if rows is None:                                    # the rows in order: the entries are contiguous
            for v, o in zip(entries, out):
                v[:] = o.ravel().take(sel)
        else:
            dest = offsets.ravel().take(sel)
            for v, o in zip(entries, out):
                v[dest] = o.ravel().take(sel)
    return cols, entries, bad, bad_cond


def _evaluate_blocks(nodes, points, rad, basis, weight, support, derivatives, condition_limit,
                     neighbours, point_labels, node_bits, need=None, failures=None, values=True):
    """Generator over point blocks: yields (start, stop, index, mask, count, cols, entries) - the
    neighbours (count (m,); the padded index and mask (m, k) only if ``neighbours`` were given, else
    None) and the entries in CSR order: cols the node of each entry (row by row, ascending), entries
    [phi, dphi_dx, ...] of the same length ([dphi_dx, ...] with ``values=False``: the shape function
    values are not kept). A block is one job: several neighbour-search blocks (~BLOCK_ENTRIES
    candidates each) evaluated together (~JOB_ENTRIES candidates), so that its rows grouped by count
    pad little. Raises SingularMomentError after the
    last block if any point failed (the message counts all failing points, as a whole-array check
    would). A point fails with fewer than ``need`` (default: n_basis) neighbours; with a list
    ``failures``, the failing points are appended to it as (rows, condition numbers, counts) instead.
    With more than one thread (:func:`threads`), the calling thread finds each block's candidate runs
    (:meth:`NodeGrid.runs`), whose mean count per point sizes the next block, and that many worker
    threads do the rest of each job (the candidates' distances, the sorted neighbour lists, the shape
    functions; NumPy releases the GIL inside its array operations); the blocks and jobs (sized from the
    first block alone), and so every entry to the last bit, are the same for any number of threads."""
    dim = nodes.shape[1]
    nbas = n_basis(dim, basis)
    need = nbas if need is None else need
    sup = _Support(nodes, rad, support, node_bits)
    if neighbours is None:
        sup.grid                                            # built once, before any worker reads it
    bad_rows, bad_cond, bad_count = [], [], []
    blocks = _Blocks(len(points))
    n_values = int(values) + dim * bool(derivatives)
    n_threads = threads() if len(points) > FIRST_BLOCK else 1

    def job(group):
        start, stop = group[0][0], group[-1][1]
        x = points[start:stop]
        labels = runs = given = None
        if neighbours is None:
            labels = None if point_labels is None else point_labels[start:stop]
            runs = [(a - start, b - start, r) for a, b, r in group]
        else:
            given = (neighbours.index[start:stop], neighbours.mask[start:stop], neighbours.count[start:stop])
        return (start, stop), _block_job, (sup, x, labels, runs, given, basis, weight, derivatives,
                                           condition_limit, need, nbas, n_values, values)

    def jobs():
        group, size, target = [], 0.0, None
        for start, stop in blocks:
            runs = None
            if neighbours is None:
                runs = sup.runs(points[start:stop])
                blocks.width = float(runs[0].sum()) / max(stop - start, 1)      # mean candidates per point
            else:
                blocks.width = neighbours.index.shape[1]
            if target is None:              # from the first block alone, so the same for any thread count
                target = float(np.clip(blocks.width * len(points) / MIN_JOBS, BLOCK_ENTRIES, JOB_ENTRIES))
            group.append((start, stop, runs))
            size += blocks.width * (stop - start)
            if size >= target or stop == len(points):
                yield job(group)
                group, size = [], 0.0

    for (start, stop), (index, mask, count, cols, entries, bad, cond) in in_order(jobs(), n_threads):
        for rows, c in zip(bad, cond):
            bad_rows.append(start + rows)
            bad_cond.append(c)
            bad_count.append(count[rows])
        yield start, stop, index, mask, count, cols, entries
    if failures is not None:
        if bad_rows:
            failures.append((np.concatenate(bad_rows), np.concatenate(bad_cond), np.concatenate(bad_count)))
        return
    if bad_rows:
        rows = np.concatenate(bad_rows)
        first = int(np.argmin(rows))
        cond, counts = np.concatenate(bad_cond), np.concatenate(bad_count)
        i = int(rows[first])
        raise SingularMomentError(
            f"moment matrix singular or ill-conditioned (cond={cond[first]:.3g}) at point {i} "
            f"{np.array2string(points[i], precision=6)} with {int(counts[first])} neighbours "
            f"(basis needs {nbas}; {len(rows)} such points): enlarge the support (dilation) or enable adaptive",
            point=points[i], n_neighbours=int(counts[first]))


def _csr(data, indices, indptr, shape, canonical):
    M = sp.csr_matrix((data, indices, indptr), shape=shape)
    if canonical:
        M.has_sorted_indices = True
        M.has_canonical_format = True
    return M


def _check_inputs(basis, support):
    if basis not in BASES:
        raise SceneError(f"unknown basis {basis!r}", key="discretization.efgm.basis")
    if support not in SUPPORTS:
        raise SceneError(f"unknown support {support!r}", key="discretization.efgm.support")


def shape_blocks(nodes, points, radius, basis="linear", weight="cubic", support="circle", *,
                 derivatives=True, condition_limit=1e12, neighbours=None, point_labels=None, node_bits=None,
                 values=True):
    """Block form of :func:`shape_functions`: an iterator over point blocks yielding (start, stop,
    index, mask, count, cols, entries) - the neighbours (index and mask None unless ``neighbours`` were
    given) and the CSR-ordered entries, without the shape function values if ``values=False`` (see
    :func:`_evaluate_blocks`)."""
    _check_inputs(basis, support)
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    rad = _radius_array(radius, len(nodes), nodes.shape[1], support)
    return _evaluate_blocks(nodes, points, rad, basis, weight, support, derivatives, condition_limit,
                            neighbours, point_labels, node_bits, values=values)


def shape_functions(nodes, points, radius, basis="linear", weight="cubic", support="circle", *,
                    derivatives=True, condition_limit=1e12, neighbours=None, point_labels=None,
                    node_bits=None, values=True):
    """MLS shape functions and gradients at ``points``.

    nodes (n_nodes, dim), points (n_points, dim); radius scalar or (n_nodes,) (circle) or
    (n_nodes, dim) (rectangle, half-widths). Returns ``(Phi, [dPhi_dx, dPhi_dy(, dPhi_dz)])`` as
    scipy.sparse CSR of shape (n_points, n_nodes) (the list is None when derivatives=False); the
    matrices share their index arrays, so do not change one's sparsity pattern in place. With
    ``values=False`` Phi is None: only the gradients are computed and stored.
    Raises SingularMomentError naming the first point whose moment matrix has fewer neighbours than
    basis terms or a condition number above ``condition_limit``.
    """
    if not (values or derivatives):
        raise ValueError("shape_functions: values=False needs derivatives=True (nothing to compute)")
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    blocks = shape_blocks(nodes, points, radius, basis, weight, support, derivatives=derivatives,
                          condition_limit=condition_limit, neighbours=neighbours,
                          point_labels=point_labels, node_bits=node_bits, values=values)
    return _shape_csr(blocks, len(points), len(nodes), nodes.shape[1], derivatives, neighbours is not None,
                      values=values)


class Appender:
    """Arrays filled block by block up to a length known only at the end. The capacity is estimated from
    the entries per row seen so far and grows by half when short; capacity never written is only
    reserved address space, not memory. So each entry is written once, where appending the blocks and
    concatenating them at the end writes it twice: at 1e6 nodes that concatenation took ~4 s, most of it
    faulting in fresh pages."""

    def __init__(self, dtypes, n_rows):
        self.dtypes, self.n_rows = dtypes, n_rows
        self.arrays, self.size = [np.empty(0, dtype=d) for d in dtypes], 0

    def append(self, parts, rows_done):
        n = len(parts[0])
        end = self.size + n
        if end > len(self.arrays[0]):
            estimate = int(1.25 * end / max(rows_done, 1) * self.n_rows) + 1024
            capacity = max(estimate, int(1.5 * len(self.arrays[0])), end)
            grown = [np.empty(capacity, dtype=d) for d in self.dtypes]
            for g, a in zip(grown, self.arrays):
                g[:self.size] = a[:self.size]
            self.arrays = grown
        for a, part in zip(self.arrays, parts):
            a[self.size:end] = part
        self.size = end

    def result(self):
        return [a[:self.size] for a in self.arrays]


def _shape_csr(blocks, n_points, n_nodes, dim, derivatives, check_canonical, values=True):
    """(Phi, grads) CSR from the blocks of :func:`_evaluate_blocks` (see :func:`shape_functions`); Phi is
    None if the blocks carry no values (``values=False``)."""
    n_values = int(values) + dim * bool(derivatives)
    itype = np.int32 if n_nodes < 2 ** 31 else np.int64
    out = Appender([itype] + [np.float64] * n_values, n_points)
    indptr = np.zeros(n_points + 1, dtype=np.int64)
    canonical = True
    for start, stop, index, mask, count, cols, vals in blocks:
        np.cumsum(count, out=indptr[start + 1:stop + 1])
        indptr[start + 1:stop + 1] += out.size
        out.append([cols] + list(vals), stop)
        if check_canonical:
            canonical = canonical and _canonical(index, mask)
    indices, *data = out.result()
    if out.size < 2 ** 31:
        indptr = indptr.astype(indices.dtype)
    shape = (n_points, n_nodes)
    Phi = _csr(data[0], indices, indptr, shape, canonical) if values else None
    if not derivatives:
        return Phi, None
    # one sparsity pattern, shared (not copied: at 1e6 nodes each copy is ~0.5 GB of fresh memory)
    return Phi, [_csr(d, indices, indptr, shape, canonical) for d in data[int(values):]]


def moment_condition(nodes, points, radius, basis="linear", weight="cubic", support="circle",
                     neighbours=None, **nbkw):
    """Condition number (n_points,) of the scaled moment matrix at each point (inf if singular)."""
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    rad = _radius_array(radius, len(nodes), dim, support)
    nb = neighbours or find_neighbours(nodes, points, rad, support, **nbkw)
    sup = _Support(nodes, rad, support)
    w, _, diff = sup.weights(points, nb.index, nb.mask, weight, False)
    A = _moment_matrix(w, _basis_list(diff, sup.scale(nb.index, nb.mask, nb.count), basis))
    cond = _svd_condition(A, np.arange(len(points)))
    cond[nb.count < n_basis(dim, basis)] = np.inf
    return cond, nb


def _failing_points(sup, points, basis, weight, need, condition_limit, point_labels):
    """Points (indices) whose moment matrix is ill-conditioned (cond > limit, or singular: cond = inf)
    or that have fewer than ``need`` neighbours, with their exact condition numbers and counts."""
    nbas = n_basis(sup.dim, basis)
    rows, conds, counts = [], [], []
    blocks = _Blocks(len(points))
    for start, stop in blocks:
        x = points[start:stop]
        labels = None if point_labels is None else point_labels[start:stop]
        index, mask, count, blocks.width = sup.neighbours(x, labels)
        w, _, diff = sup.weights(x, index, mask, weight, False)
        A = _moment_matrix(w, _basis_list(diff, sup.scale(index, mask, count), basis))
        L, inv, ok = _cholesky(A)
        fail, cond = _check_moments(A, L, inv, ok, count, need, nbas, condition_limit)
        if len(fail):
            rows.append(start + fail)
            conds.append(cond)
            counts.append(count[fail])
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=np.int64)
    return np.concatenate(rows), np.concatenate(conds), np.concatenate(counts)


def local_spacing(nodes):
    """Local node spacing (n_nodes,): distance to the (2 dim)-th nearest other node (h on a regular grid)."""
    nodes = np.asarray(nodes, dtype=float)
    k = min(2 * nodes.shape[1] + 1, len(nodes))
    dist, _ = cKDTree(nodes).query(nodes, k=k)
    return dist[:, -1]


def adaptive_radii(nodes, points, radius, basis="linear", weight="cubic", support="circle", *, adaptive=True,
                   min_neighbours=0, condition_limit=1e10, growth_factor=1.2, max_growth_steps=12,
                   point_labels=None, node_bits=None):
    """Grow node supports until the moment matrix is invertible and well conditioned at every point.

    radius: initial (n_nodes,) sizes. Each round, the supports of the 2 x n_basis nodes nearest to every
    failing point (fewer than max(n_basis, min_neighbours) neighbours or cond > condition_limit) grow by
    ``growth_factor``. Returns (n_nodes,) for circles or (n_nodes, dim) for rectangles. Raises
    SingularMomentError naming the first failing point when ``adaptive`` is False or the growth is
    exhausted.
    """
    return adaptive_shape_functions(nodes, points, radius, 0, basis, weight, support, adaptive=adaptive,
                                    min_neighbours=min_neighbours, condition_limit=condition_limit,
                                    growth_factor=growth_factor, max_growth_steps=max_growth_steps,
                                    point_labels=point_labels, node_bits=node_bits)[0]


def adaptive_shape_functions(nodes, points, radius, n_shape, basis="linear", weight="cubic", support="circle", *,
                             adaptive=True, min_neighbours=0, condition_limit=1e10, growth_factor=1.2,
                             max_growth_steps=12, point_labels=None, node_bits=None, values=True):
    """:func:`adaptive_radii` that also returns the shape functions and gradients at the first ``n_shape``
    points: (radius, Phi, grads). The first check evaluates them in full (one pass over those points
    instead of a check and then the evaluation); if any point fails, the growth rounds check moment
    matrices only and (Phi, grads) are (None, None), to be evaluated with the returned radius. With
    ``values=False`` only the gradients are kept (Phi is None): a static stiffness needs no more, and at
    1e6 nodes the values are ~0.9 GB."""
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    radius = np.array(radius, dtype=float)
    if radius.ndim == 0:
        radius = np.full(len(nodes), float(radius))
    if support == "rectangle" and radius.ndim == 1:
        radius = np.repeat(radius[:, None], dim, axis=1)
    need = max(n_basis(dim, basis), min_neighbours)
    tree = None
    for step in range(max_growth_steps + 1):
        rad = _radius_array(radius, len(nodes), dim, support)
        sup = _Support(nodes, rad, support, node_bits)
        shapes, full = (None, None), step == 0 and n_shape > 0
        start = n_shape if full else 0
        rows, cond, count = _failing_points(sup, points[start:], basis, weight, need, condition_limit,
                                            None if point_labels is None else point_labels[start:])
        rows = rows + start
        if full:
            failures = []
            blocks = _evaluate_blocks(nodes, points[:n_shape], rad, basis, weight, support, True, condition_limit,
                                      None, None if point_labels is None else point_labels[:n_shape], node_bits,
                                      need=need, failures=failures, values=values)
            shapes = _shape_csr(blocks, n_shape, len(nodes), dim, True, False, values=values)
            if failures:                       # its rows (< n_shape) come before the others: still ascending
                shapes = (None, None)
                rows, cond, count = (np.concatenate([f, r]) for f, r in zip(failures[0], (rows, cond, count)))
        if not len(rows):
            return (radius,) + tuple(shapes)
        i = int(rows[0])
        if not adaptive or step == max_growth_steps:
            why = "adaptive growth exhausted" if adaptive else "adaptive = false"
            raise SingularMomentError(
                f"support too small: moment matrix singular or cond={cond[0]:.3g} > condition_limit at point "
                f"{i} {np.array2string(points[i], precision=6)} with {int(count[0])} neighbours "
                f"(needs {need}; {why}); increase dilation", point=points[i], n_neighbours=int(count[0]))
        bad = np.zeros(len(points), dtype=bool)
        bad[rows] = True
        tree = cKDTree(nodes) if tree is None else tree
        k = min(len(nodes), 2 * need)
        if point_labels is None:
            _, near = tree.query(points[bad], k=k)
            grow = np.unique(near)
        else:  # grow the nearest nodes the failing points can see
            _, near = tree.query(points[bad], k=min(len(nodes), 4 * k))
            near = np.atleast_2d(near)
            visible = ((node_bits[near] >> point_labels[bad][:, None]) & 1).astype(bool)
            rank = np.cumsum(visible, axis=1)
            grow = np.unique(near[visible & (rank <= k)])
            if grow.size == 0:
                grow = np.unique(near)
        radius[grow] = radius[grow] * growth_factor
    return radius


def find_neighbours(nodes, points, radius, support="circle", *, point_labels=None, node_bits=None):
    """Nodes whose support covers each point: circle |x - x_I| < d_I or, for rectangles, every
    |x_k - x_Ik| < d_Ik. With ``point_labels`` (n_points,) and ``node_bits`` (n_nodes,) integer bitmasks,
    only nodes visible to the point's material are kept (node_bits >> label & 1) - the paper's visibility.
    """
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    rad = _radius_array(radius, len(nodes), nodes.shape[1], support)
    sup = _Support(nodes, rad, support, node_bits)
    parts = []
    blocks = _Blocks(len(points))
    for start, stop in blocks:
        labels = None if point_labels is None else point_labels[start:stop]
        index, mask, _, blocks.width = sup.neighbours(points[start:stop], labels)
        parts.append((index, mask))
    width = max([p[0].shape[1] for p in parts], default=1)
    index = np.zeros((len(points), width), dtype=np.int64)
    mask = np.zeros((len(points), width), dtype=bool)
    row = 0
    for ix, mk in parts:
        index[row:row + len(ix), :ix.shape[1]] = ix
        mask[row:row + len(ix), :ix.shape[1]] = mk
        row += len(ix)
    return Neighbours(index, mask)
