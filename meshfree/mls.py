"""Moving least squares (MLS) shape functions of the element-free Galerkin method (Section II.A.2).

phi_I(x) = p(x)^T A(x)^-1 w_I(x) p(x_I),  A(x) = sum_I w_I(x) p(x_I) p(x_I)^T,

with the basis shifted to the evaluation point and scaled by the local support size,
p(y) = p((y - x) / s), so the moment matrix stays well conditioned at any coordinate offset or scale.
Because the shift is a fixed linear change of basis, derivatives are taken with the centre frozen and
then evaluated at y = x, where p(0) = e_0 and dp/dx_k = e_{k+1} / s.

All evaluation is batched: neighbours are padded to a fixed width with a mask, array axes are always
(n_points, n_neighbours). Implementation notes (the performance study, ``studies/performance``,
measures each choice):

* neighbour search bins the nodes on a uniform cell grid (cell = a third of the largest support); the
  candidates of a point are contiguous runs of cell-sorted nodes, one per cell of the leading axes,
  cut to the chord of the largest support ball (circles: about 2/3 fewer candidates than the
  enclosing box in 3D), filtered by each node's own support and sorted by node index, all in
  whole-array operations; per-candidate values come from ``ndarray.take`` with intp indices (the
  point of each candidate from a running sum of steps, :func:`_segment_ids`, not a repeat per
  coordinate), the fastest NumPy gather (1.09-1.13x faster shape functions than repeats and int32
  fancy indexing, then 1.04x from the running sum; same bits);
* the small symmetric moment matrices are stored entry-wise, ``A[a][b]`` an (n_points,) array, and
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
* with more than one thread (:func:`threads`), the calling thread finds each block's candidate runs,
  whose count sizes the next block, and worker threads do the rest of each job of blocks; blocks and
  jobs are cut as in one thread, so the entries are the same to the last bit. :func:`in_order` runs such
  jobs; the stiffness assembly (:func:`meshfree.efgm.stiffness_matrix`) runs its blocks with it too.
"""

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import SingularMomentError, SceneError

BASES = ("linear", "quadratic")
WEIGHTS = ("cubic", "quartic")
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
# points whose bound tr(A) tr(A^-1) exceeds SAFETY x condition_limit get the exact SVD check (the
# bound itself carries a rounding error ~ cond x eps)
SAFETY = 1e-2
CELLS_PER_REACH = 3
TINY = np.finfo(float).tiny


# worker threads of the shape-function evaluation (see _evaluate_blocks) and of the stiffness assembly
# (meshfree.efgm.stiffness_matrix): MESHFREE_THREADS, else the cores this process may run on, at most
# MAX_DEFAULT_THREADS (the GIL serialises the Python between NumPy calls, so more threads gain little);
# set_threads / using_threads override both
THREADS_ENV = "MESHFREE_THREADS"
MAX_DEFAULT_THREADS = 4
_threads = None
_pools = {}
_pools_lock = threading.Lock()


def threads():
    """The number of threads the shape-function evaluation and the stiffness assembly use (see
    :data:`THREADS_ENV`)."""
    if _threads is not None:
        return _threads
    text = os.environ.get(THREADS_ENV, "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise SceneError(f"must be a whole number >= 1, got {text!r}", key=THREADS_ENV, source="environment")
        return value
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(MAX_DEFAULT_THREADS, cores))


def set_threads(n):
    """Use ``n`` threads (an int >= 1, or None for the default of :func:`threads`); returns the previous
    setting. Results do not depend on it."""
    global _threads
    if n is not None and (int(n) != n or n < 1):
        raise ValueError(f"set_threads: need a whole number >= 1 or None, got {n!r}")
    previous, _threads = _threads, None if n is None else int(n)
    return previous


@contextlib.contextmanager
def using_threads(n):
    """Context manager: :func:`set_threads` (n) inside, the previous setting restored after."""
    previous = set_threads(n)
    try:
        yield
    finally:
        set_threads(previous)


def _pool(n):
    """A process-wide pool of ``n`` worker threads, made on first use and kept (a forked child, which
    inherits the pools but not their threads, starts afresh: see _forget_pools)."""
    with _pools_lock:
        if n not in _pools:
            _pools[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="meshfree-mls")
        return _pools[n]


def _forget_pools():
    global _pools_lock
    _pools.clear()                  # their threads did not survive the fork: work queued there never ran
    _pools_lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def in_order(jobs, n_threads):
    """Run ``jobs``, an iterable of (tag, fn, args) that the caller may produce lazily, and yield
    (tag, fn(*args)) in the order of the jobs. With ``n_threads`` > 1 the calls run in the shared pool
    of that many worker threads, at most ``n_threads`` + 1 of them submitted and not yet yielded (so the
    next job is drawn from ``jobs`` only as a result is taken); else each runs in the calling thread as
    it comes. The results do not depend on ``n_threads`` as long as each fn is a pure function of its
    arguments. An exception raised by a job is raised here, when its result is taken."""
    if n_threads <= 1:
        for tag, fn, args in jobs:
            yield tag, fn(*args)
        return
    pool, pending = _pool(n_threads), []
    for tag, fn, args in jobs:
        pending.append((tag, pool.submit(fn, *args)))
        if len(pending) > n_threads:
            tag0, work = pending.pop(0)
            yield tag0, work.result()
    while pending:
        tag0, work = pending.pop(0)
        yield tag0, work.result()


def n_basis(dim, basis):
    return dim + 1 if basis == "linear" else (dim + 1) * (dim + 2) // 2


def weight_function(r, kind="cubic"):
    """Weight w(r) and dw/dr for normalised distance r >= 0 (zero for r >= 1)."""
    r = np.asarray(r, dtype=float)
    if kind not in WEIGHTS:
        raise SceneError(f"unknown weight {kind!r}", key="discretization.efgm.weight")
    w, dw = _weight(r, kind)
    nan = np.isnan(r)
    if np.any(nan):
        w, dw = np.where(nan, 0.0, w), np.where(nan, 0.0, dw)
    return w, dw


def _weight(r, kind):
    """Piecewise polynomials without branches: the cubic spline is 4/3 [(1-r)_+^3 - 4 (1/2-r)_+^3]
    (= 2/3 - 4r^2 + 4r^3 for r <= 1/2), the quartic (1-r)_+^3 (1+3r)."""
    q = np.maximum(1.0 - r, 0.0)
    q2 = q * q
    if kind == "cubic":
        h = np.maximum(0.5 - r, 0.0)
        h2 = h * h
        dw = 4.0 * h2
        dw -= q2
        dw *= 4.0                                     # -4 [(1-r)_+^2 - 4 (1/2-r)_+^2]
        h2 *= h
        h2 *= 4.0
        w = q2 * q
        w -= h2
        w *= 4.0 / 3.0
    else:
        rc = np.fmin(r, 1.0)
        w = q2 * q
        w *= 1.0 + 3.0 * rc
        dw = q2 * rc
        dw *= -12.0
    return w, dw


def _basis_values(xi, basis):
    """Basis p(xi) for xi (..., dim) -> (..., n_basis): [1, xi_k, xi_j xi_k (j <= k)]."""
    dim = xi.shape[-1]
    cols = [np.ones(xi.shape[:-1])] + [xi[..., k] for k in range(dim)]
    if basis == "quadratic":
        cols += [xi[..., j] * xi[..., k] for j in range(dim) for k in range(j, dim)]
    return np.stack(cols, axis=-1)


class Neighbours:
    """Padded neighbour lists of evaluation points.

    index (n_points, n_neighbours) node indices (0 where padded), mask (n_points, n_neighbours) bool,
    count (n_points,). Rows from :func:`find_neighbours` are sorted by node index, padding last.
    """

    def __init__(self, index, mask):
        self.index, self.mask = index, mask
        self.count = mask.sum(axis=1)


# ----------------------------------------------------------------------------- neighbour search
def _segment_ids(lengths):
    """np.repeat(np.arange(len(lengths)), lengths) (intp) as a running sum of the steps at the segments'
    first slots, which is ~3x faster than repeat for segments of tens of slots."""
    ends = np.cumsum(lengths)
    ids = np.zeros(int(ends[-1]) if len(ends) else 0, dtype=np.intp)
    if len(ids):
        used = np.flatnonzero(lengths)
        ids[(ends - lengths)[used[1:]]] = np.diff(used)
        ids[0] = used[0]
        np.cumsum(ids, out=ids)
    return ids


def _clamp(x, lo, hi):
    """min(max(x, lo), hi) in place on the float array x (np.clip with array bounds is slower)."""
    np.maximum(x, lo, out=x)
    np.minimum(x, hi, out=x)
    return x


def run_positions(first, length):
    """The flat positions of runs of consecutive positions (first, length): run after run, each
    increasing, none for empty runs (int64). The candidates of :meth:`_NodeGrid.runs`, and the entries
    of CSR rows (first = indptr[row], length = row count)."""
    # a running sum of steps: 1 within a run, and at each run's first slot the jump from the
    # previous run's end (cheaper than repeating a per-run offset over short runs)
    ends = np.cumsum(length)
    used = length > 0
    step = np.ones(int(ends[-1]) if len(ends) else 0, dtype=np.int64)
    if not len(step):
        return step
    start, length, first = (ends - length)[used], length[used], first[used]
    step[start[1:]] = first[1:] - (first[:-1] + length[:-1]) + 1
    step[0] = first[0]
    return np.cumsum(step, out=step)


class _NodeGrid:
    """Nodes binned on a uniform grid (C order, last axis fastest) for fixed-reach candidate search.

    The nodes of consecutive cells along the last axis are contiguous in ``order``, so the candidates
    of a point are prod(span of the other axes) runs of cell-sorted nodes.
    """

    def __init__(self, nodes, reach, cells_per_reach=CELLS_PER_REACH):
        n, dim = nodes.shape
        self.lo = nodes.min(axis=0) if n else np.zeros(dim)
        extent = (nodes.max(axis=0) - self.lo) if n else np.zeros(dim)
        cell = np.asarray(reach, dtype=float) / cells_per_reach
        shape = np.floor(extent / cell).astype(np.int64) + 1
        while np.prod(shape.astype(float)) > max(4 * n, 4096):      # sparse nodes, small supports
            cell = cell * 2
            shape = np.floor(extent / cell).astype(np.int64) + 1
        self.cell, self.shape = cell, shape
        coords = np.clip(np.floor((nodes - self.lo) / cell).astype(np.int64), 0, shape - 1)
        cid = np.ravel_multi_index(coords.T, shape) if n else np.zeros(0, dtype=np.int64)
        self.order = np.argsort(cid, kind="stable")
        self.start = np.zeros(int(np.prod(shape)) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cid, minlength=int(np.prod(shape))), out=self.start[1:])

    def runs(self, points, reach, ball=None):
        """The candidates of each point, every node within ``reach`` per axis, as runs of consecutive
        cells along the last axis, one run per cell of the leading axes: the number of candidates of
        each point (m,), and each run's first cell-sorted node position and length (flat, row-major).
        With ``ball`` (a radius; circle supports), runs whose cells lie farther than ``ball`` from the
        point are emptied and each run is cut to the ball's chord."""
        m, dim = points.shape
        slack = reach * (1 + 1e-9)
        lo = np.floor((points - slack - self.lo) / self.cell)
        hi = np.floor((points + slack - self.lo) / self.cell)
        empty = np.any((hi < 0) | (lo > self.shape - 1), axis=1)
        top = (self.shape - 1).astype(float)
        lo = _clamp(lo, 0.0, top).astype(np.int64)
        hi = _clamp(hi, 0.0, top).astype(np.int64)
        span = np.where(empty[:, None], 0, hi - lo + 1).max(axis=0) if m else np.zeros(dim, dtype=np.int64)
        strides = np.cumprod(np.concatenate([self.shape[1:], [1]])[::-1])[::-1]
        # per leading axis d: cell coordinates (m, span_d), broadcast over the run grid (m, span_0, ...):
        # in range, offset into the grid, squared gap to the point
        ok, base, g2 = ~empty.reshape((m,) + (1,) * (dim - 1)), 0, 0.0
        r2 = None if ball is None else (ball * (1 + 1e-9)) ** 2
        for d in range(dim - 1):
            c = lo[:, d, None] + np.arange(span[d])
            expand = (slice(None),) + tuple(slice(None) if e == d else None for e in range(dim - 1))
            ok = ok & (c <= hi[:, d, None])[expand]
            base = base + (np.minimum(c, self.shape[d] - 1) * strides[d])[expand]
            if r2 is not None:
                a = self.lo[d] + c * self.cell[d]
                x = points[:, d, None]
                gap = np.maximum(np.maximum(a - x, x - a - self.cell[d]), 0.0)
                g2 = g2 + (gap * gap)[expand]
        ok, base = ok.reshape(m, -1), base.reshape(m, -1)
        if r2 is None:
            first_cell, last_cell = lo[:, -1:], hi[:, -1:]
        else:                                       # cut each run to the chord of the ball
            g2 = g2.reshape(m, -1)
            ok &= g2 < r2
            chord = np.sqrt(np.maximum(r2 - g2, 0.0))
            chord *= 1.0 / self.cell[-1]
            xl = (points[:, -1:] - self.lo[-1]) / self.cell[-1]
            first_cell = _clamp(np.floor(xl - chord), lo[:, -1:], hi[:, -1:]).astype(np.int64)
            last_cell = _clamp(np.floor(xl + chord), lo[:, -1:], hi[:, -1:]).astype(np.int64)
        first = self.start.take(base + first_cell)
        length = self.start.take(base + last_cell + 1)
        length -= first
        np.maximum(length, 0, out=length)           # an empty cut run (first cell past the last)
        length *= ok
        return length.sum(axis=1), first.ravel(), length.ravel()


class _Support:
    """Node data for repeated neighbour searches and weight evaluations with fixed supports."""

    def __init__(self, nodes, rad, support, node_bits=None):
        self.nodes, self.rad, self.support = nodes, rad, support
        self.n, self.dim = nodes.shape
        self.coords = [np.ascontiguousarray(nodes[:, d]) for d in range(self.dim)]
        self.node_bits = node_bits
        self.reach = np.full(self.dim, rad.max()) if support == "circle" else rad.max(axis=0)
        self.uniform = bool(rad.min() == rad.max())
        self.node_scale = rad.max(axis=1)                           # support size used for the basis scaling
        self.rad_axes = [np.ascontiguousarray(rad[:, d]) for d in range(rad.shape[1])]   # gather sources
        self._grid = None

    @property
    def grid(self):
        if self._grid is None:
            g = _NodeGrid(self.nodes, self.reach)
            g.sorted_index = g.order.astype(np.intp)
            g.sorted_coords = [c[g.order] for c in self.coords]
            g.sorted_rad = self.rad[g.order]
            g.sorted_rad2 = g.sorted_rad[:, 0] ** 2
            g.sorted_bits = None if self.node_bits is None else self.node_bits[g.order]
            self._grid = g
        return self._grid

    def runs(self, points):
        """The candidate runs of ``points`` (:meth:`_NodeGrid.runs`): (total, first, length)."""
        return self.grid.runs(points, self.reach, self.reach[0] if self.support == "circle" else None)

    def neighbours(self, points, labels=None, runs=None):
        """index (m, width) node indices sorted per row (padding last, 0), mask, count, and the mean
        number of candidates per point (to size the next block); ``runs`` the points' candidate runs if
        already found (:meth:`runs`)."""
        count, key, mean = self.flat_neighbours(points, labels, runs)
        width = max(int(count.max()) if len(count) else 0, 1)
        mask = np.arange(width) < count[:, None]
        index = np.zeros((len(count), width), dtype=np.intp)      # intp: the gathers by it are the fastest
        index[mask] = key
        return index, mask, count, mean

    def flat_neighbours(self, points, labels=None, runs=None):
        """The neighbours without padding: count (m,), the nodes row by row, each row ascending (the CSR
        columns), and the mean number of candidates per point (see :meth:`neighbours`)."""
        g = self.grid
        m = len(points)
        total, first, length = self.runs(points) if runs is None else runs
        pos = run_positions(first, length)
        row = _segment_ids(total)                                     # the point of each candidate
        if self.support == "circle":
            d2 = 0.0
            for d in range(self.dim):
                diff = points[:, d].take(row)
                diff -= g.sorted_coords[d].take(pos)
                diff *= diff
                d2 = d2 + diff
            keep = d2 < (self.rad[0, 0] ** 2 if self.uniform else g.sorted_rad2.take(pos))
        else:
            keep = np.ones(len(pos), dtype=bool)
            for d in range(self.dim):
                keep &= np.abs(points[:, d].take(row) - g.sorted_coords[d].take(pos)) < g.sorted_rad[pos, d]
        if labels is not None:
            keep &= ((g.sorted_bits.take(pos) >> np.take(labels, row)) & 1).astype(bool)
        kept = np.flatnonzero(keep)
        row = row.take(kept)
        count = np.bincount(row, minlength=m)
        # rows are contiguous runs of the flat candidates: with the key row * n + node, one stable sort
        # of the flat keys sorts the nodes within each row (timsort merges the cell-sorted runs), which
        # is cheaper than sorting a padded (m, width) array row by row
        base = row.astype(np.int64)
        base *= self.n
        key = g.sorted_index.take(pos.take(kept))
        key += base
        key.sort(kind="stable")
        key -= base
        return count, key, len(pos) / max(m, 1)

    def weights(self, points, index, mask, weight, derivatives):
        """Weights w (m, k), their x-derivatives [dim x (m, k)] (or None), x - x_I [dim x (m, k)]."""
        dim = self.dim
        diff = []
        for d in range(dim):
            xd = _gather(self.coords[d], index)
            diff.append(np.subtract(points[:, d, None], xd, out=xd))
        maskf = mask.astype(float)
        if self.support == "circle":
            rad = self.rad[0, 0] if self.uniform else _gather(self.rad_axes[0], index)
            d2 = diff[0] * diff[0]
            for d in range(1, dim):
                d2 = d2 + diff[d] * diff[d]
            dist = np.sqrt(d2)
            w, dw = _weight(dist / rad, weight)
            w *= maskf
            if not derivatives:
                return w, None, diff
            # dw/dr = 0 at r = 0 (both weights), so a node at the point gets 0 / tiny = 0
            factor = np.maximum(dist, TINY)
            factor *= rad
            np.divide(dw, factor, out=factor)
            factor *= maskf
            return w, [factor * diff[d] for d in range(dim)], diff
        rad = [_gather(self.rad_axes[d], index) for d in range(dim)]
        wk, dwk = zip(*(_weight(np.abs(diff[d]) / rad[d], weight) for d in range(dim)))
        w = maskf
        for d in range(dim):
            w = w * wk[d]
        if not derivatives:
            return w, None, diff
        dws = []
        for d in range(dim):
            g = dwk[d] * np.sign(diff[d]) / rad[d] * maskf
            for e in range(dim):
                if e != d:
                    g = g * wk[e]
            dws.append(g)
        return w, dws, diff

    def scale(self, index, mask, count):
        """Local support size s (m,) scaling the basis: the largest support among the neighbours."""
        if self.uniform:
            return np.where(count > 0, self.node_scale[0], 1.0)
        s = np.where(mask, _gather(self.node_scale, index), 0.0).max(axis=1)
        return np.where(s > 0, s, 1.0)


def _gather(values, index):
    """values[index]; ndarray.take is the fastest gather for intp indices but casts any other index
    type first (slower than plain indexing then)."""
    return values.take(index) if index.dtype == np.intp else values[index]


# ----------------------------------------------------------------------------- small dense algebra
def _basis_list(diff, scale, basis):
    """Shifted, scaled basis at the neighbours as a list of (m, k) arrays; None stands for the constant 1."""
    xi = [(-d) / scale[:, None] for d in diff]                           # (x_I - x) / s
    P = [None] + xi
    if basis == "quadratic":
        P += [xi[j] * xi[k] for j in range(len(xi)) for k in range(j, len(xi))]
    return P


def _dot(u, p):
    """sum_k u[m, k] p[m, k] (p None: the constant 1)."""
    return u.sum(axis=1) if p is None else np.einsum("mk,mk->m", u, p)


def _combine(P, c):
    """sum_a P_a c_a[:, None] (m, k) for coefficients c (list of (m,))."""
    out = P[1] * c[1][:, None]
    for a in range(2, len(P)):
        out += P[a] * c[a][:, None]
    out += c[0][:, None]
    return out


def _times(u, p):
    return u if p is None else u * p


def _moment_matrix(w, P):
    """Entry-wise symmetric moment matrix A[a][b] (m,) = sum_k w P_a P_b."""
    nb = len(P)
    wP = [_times(w, p) for p in P]
    A = [[None] * nb for _ in range(nb)]
    for a in range(nb):
        for b in range(a, nb):
            A[a][b] = A[b][a] = _dot(wP[a], P[b])
    return A


def _cholesky(A):
    """Unrolled Cholesky A = L L^T over the small basis axis. Returns L (lower, entry-wise), the
    reciprocal diagonal and ok (m,) (False where a pivot is not positive; those rows use pivot 1)."""
    nb = len(A)
    L = [[None] * nb for _ in range(nb)]
    inv = [None] * nb
    ok = np.ones(A[0][0].shape, dtype=bool)
    for j in range(nb):
        d = A[j][j]
        for p in range(j):
            d = d - L[j][p] * L[j][p]
        good = d > 0
        ok &= good
        L[j][j] = np.sqrt(np.where(good, d, 1.0))
        inv[j] = 1.0 / L[j][j]
        for i in range(j + 1, nb):
            s = A[i][j]
            for p in range(j):
                s = s - L[i][p] * L[j][p]
            L[i][j] = s * inv[j]
    return L, inv, ok


def _forward(L, inv, b):
    """Solve L y = b (b a list of (m,) arrays or None for zero)."""
    y = []
    for i in range(len(L)):
        s = b[i] if b[i] is not None else 0.0
        for p in range(i):
            s = s - L[i][p] * y[p]
        y.append(s * inv[i])
    return y


def _backward(L, inv, y):
    """Solve L^T x = y."""
    nb = len(L)
    x = [None] * nb
    for i in reversed(range(nb)):
        s = y[i]
        for p in range(i + 1, nb):
            s = s - L[p][i] * x[p]
        x[i] = s * inv[i]
    return x


def _cond_bound(A, L, inv):
    """Upper bound tr(A) tr(A^-1) >= cond_2(A) (tr(A^-1) = |L^-1|_F^2), at most n_basis^2 cond_2."""
    nb = len(A)
    trace = A[0][0]
    for a in range(1, nb):
        trace = trace + A[a][a]
    frob = 0.0
    for j in range(nb):                       # column j of L^-1: forward solve with e_j, zero above j
        y = {j: inv[j]}
        frob = frob + inv[j] * inv[j]
        for i in range(j + 1, nb):
            s = L[i][j] * y[j]
            for p in range(j + 1, i):
                s = s + L[i][p] * y[p]
            y[i] = -s * inv[i]
            frob = frob + y[i] * y[i]
    return trace * frob


def _stack(A, rows):
    nb = len(A)
    return np.stack([np.stack([A[a][b][rows] for b in range(nb)], -1) for a in range(nb)], -2)


def _svd_condition(A, rows):
    """Exact 2-norm condition numbers of the moment matrices at ``rows`` (inf if singular)."""
    if not len(rows):
        return np.zeros(0)
    with np.errstate(all="ignore"):
        s = np.linalg.svd(_stack(A, rows), compute_uv=False)
        return np.where(s[:, -1] > 0, s[:, 0] / np.where(s[:, -1] > 0, s[:, -1], 1), np.inf)


# ----------------------------------------------------------------------------- evaluation in blocks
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
    (:meth:`_NodeGrid.runs`), whose mean count per point sizes the next block, and that many worker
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


def _radius_array(radius, n, dim, support):
    """Support sizes as (n_nodes, 1) for circles or (n_nodes, dim) for rectangles."""
    r = np.asarray(radius, dtype=float)
    width = 1 if support == "circle" else dim
    if r.ndim == 0:
        r = np.full((n, width), float(r))
    elif r.ndim == 1 and r.shape[0] == n:
        r = np.repeat(r[:, None], width, axis=1)
    elif r.shape != (n, width):
        raise SceneError(f"radius must be a scalar, ({n},) or ({n}, {width}) for {support} supports; "
                         f"got shape {r.shape}", key="radius")
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise SceneError("support radii must be positive and finite", key="radius")
    return r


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
