"""Neighbour search of the MLS shape functions: the nodes whose support covers each evaluation point,
found on a uniform cell grid of the nodes (:class:`NodeGrid`) in whole-array operations, and the padded
neighbour lists they are kept in (:class:`Neighbours`). See :mod:`meshfree.efgm.mls` for the design.
"""

import numpy as np

from ..errors import SceneError
from .moments import TINY, _weight


CELLS_PER_REACH = 3


class Neighbours:
    """Padded neighbour lists of evaluation points.

    index (n_points, n_neighbours) node indices (0 where padded), mask (n_points, n_neighbours) bool,
    count (n_points,). Rows from :func:`meshfree.efgm.mls.find_neighbours` are sorted by node index, padding last.
    """

    def __init__(self, index, mask):
        self.index, self.mask = index, mask
        self.count = mask.sum(axis=1)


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
    increasing, none for empty runs (int64). The candidates of :meth:`NodeGrid.runs`, and the entries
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


class NodeGrid:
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
            g = NodeGrid(self.nodes, self.reach)
            g.sorted_index = g.order.astype(np.intp)
            g.sorted_coords = [c[g.order] for c in self.coords]
            g.sorted_rad = self.rad[g.order]
            g.sorted_rad2 = g.sorted_rad[:, 0] ** 2
            g.sorted_bits = None if self.node_bits is None else self.node_bits[g.order]
            self._grid = g
        return self._grid

    def runs(self, points):
        """The candidate runs of ``points`` (:meth:`NodeGrid.runs`): (total, first, length)."""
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
