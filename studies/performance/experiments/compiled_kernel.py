"""Experiment, not part of the library or of ``make bench``: a compiled per-point MLS kernel (numba), to
measure whether the loop-ratio target of issue 4 (>= 40x over the per-point loop) is a limit of NumPy or of
the problem. Linear basis, cubic weight, circular supports of one radius, one thread - the bench's shape
cases. The kernel finds each point's neighbours on the same cell grid as meshfree.mls (cell = radius / 3,
runs along the last axis cut to the ball's chord), sorts them by node (insertion sort of the short row),
accumulates the moment matrix while it evaluates the weights, factorises it (Cholesky) and solves for the
values and gradients, writing CSR rows in one pass; fastmath, no bounds checks.

Needs numba, which the project does not install (Debian: ``apt-get install python3-numba``, 0.56.4 works
with Debian's numpy 1.24). Run: ``.venv/bin/python -m studies.performance.experiments.compiled_kernel``.
It times the library, this kernel and the bench's loop baseline interleaved in one process (medians of 5)
and checks that the kernel's values and gradients equal the library's to 1e-10.
"""
import sys
import time

import numpy as np

try:
    import numba as nb
except ImportError:                                      # pragma: no cover - optional experiment
    sys.exit("compiled_kernel: needs numba (apt-get install python3-numba); the library does not use it")

from meshfree import mls
from studies.performance.study import loop_shape_functions, shape_case

FM = dict(cache=True, fastmath=True, boundscheck=False)


@nb.njit(**FM)
def _search(x, snodes, start, lo, cell, shape, r2, out):
    dim = x.shape[0]
    reach = np.sqrt(r2)
    n = 0
    if dim == 2:
        i0 = max(int(np.floor((x[0] - reach - lo[0]) / cell[0])), 0)
        i1 = min(int(np.floor((x[0] + reach - lo[0]) / cell[0])), shape[0] - 1)
        for i in range(i0, i1 + 1):
            a0 = lo[0] + i * cell[0]
            gap = max(a0 - x[0], x[0] - a0 - cell[0], 0.0)
            ch = np.sqrt(max(r2 - gap * gap, 0.0))
            j0 = max(int(np.floor((x[1] - ch - lo[1]) / cell[1])), 0)
            j1 = min(int(np.floor((x[1] + ch - lo[1]) / cell[1])), shape[1] - 1)
            if j1 < j0:
                continue
            for p in range(start[i * shape[1] + j0], start[i * shape[1] + j1 + 1]):
                dx = x[0] - snodes[0, p]
                dy = x[1] - snodes[1, p]
                if dx * dx + dy * dy < r2:
                    out[n] = p
                    n += 1
    else:
        i0 = max(int(np.floor((x[0] - reach - lo[0]) / cell[0])), 0)
        i1 = min(int(np.floor((x[0] + reach - lo[0]) / cell[0])), shape[0] - 1)
        j0 = max(int(np.floor((x[1] - reach - lo[1]) / cell[1])), 0)
        j1 = min(int(np.floor((x[1] + reach - lo[1]) / cell[1])), shape[1] - 1)
        for i in range(i0, i1 + 1):
            a0 = lo[0] + i * cell[0]
            g0 = max(a0 - x[0], x[0] - a0 - cell[0], 0.0)
            for j in range(j0, j1 + 1):
                a1 = lo[1] + j * cell[1]
                g1 = max(a1 - x[1], x[1] - a1 - cell[1], 0.0)
                rest = r2 - g0 * g0 - g1 * g1
                if rest <= 0.0:
                    continue
                ch = np.sqrt(rest)
                k0 = max(int(np.floor((x[2] - ch - lo[2]) / cell[2])), 0)
                k1 = min(int(np.floor((x[2] + ch - lo[2]) / cell[2])), shape[2] - 1)
                if k1 < k0:
                    continue
                base = (i * shape[1] + j) * shape[2]
                for p in range(start[base + k0], start[base + k1 + 1]):
                    dx = x[0] - snodes[0, p]
                    dy = x[1] - snodes[1, p]
                    dz = x[2] - snodes[2, p]
                    if dx * dx + dy * dy + dz * dz < r2:
                        out[n] = p
                        n += 1
    return n


@nb.njit(**FM)
def _kernel(points, nodesT, snodes, order, start, lo, cell, shape, radius, width, cap):
    m, dim = points.shape
    nbs = dim + 1
    r2 = radius * radius
    inv_r = 1.0 / radius
    cols = np.empty(cap, np.int64)
    vals = np.empty((dim + 1, cap))
    indptr = np.zeros(m + 1, np.int64)
    buf = np.empty(width, np.int64)
    P = np.empty((nbs, width))
    w = np.empty(width)
    dw = np.empty((dim, width))
    A = np.zeros((nbs, nbs))
    L = np.zeros((nbs, nbs))
    g = np.empty(nbs)
    rhs = np.empty(nbs)
    Pg = np.empty(width)
    pos = 0
    for i in range(m):
        x = points[i]
        k = _search(x, snodes, start, lo, cell, shape, r2, buf)
        for a in range(k):
            buf[a] = order[buf[a]]
        for a in range(1, k):
            v = buf[a]
            b = a - 1
            while b >= 0 and buf[b] > v:
                buf[b + 1] = buf[b]
                b -= 1
            buf[b + 1] = v
        for p in range(nbs):
            for q in range(nbs):
                A[p, q] = 0.0
        for a in range(k):
            node = buf[a]
            d2 = 0.0
            for d in range(dim):
                diff = x[d] - nodesT[d, node]
                d2 += diff * diff
                P[1 + d, a] = -diff * inv_r
            dist = np.sqrt(d2)
            rr = dist * inv_r
            qq = max(1.0 - rr, 0.0)
            h = max(0.5 - rr, 0.0)
            wa = 4.0 / 3.0 * (qq * qq * qq - 4.0 * h * h * h)
            f = -4.0 * (qq * qq - 4.0 * h * h) * inv_r / max(dist, 1e-300)
            w[a] = wa
            for d in range(dim):
                dw[d, a] = -f * P[1 + d, a] * radius
            A[0, 0] += wa
            for p in range(1, nbs):
                wp = wa * P[p, a]
                A[0, p] += wp
                for q in range(p, nbs):
                    A[p, q] += wp * P[q, a]
        for p in range(nbs):
            for q in range(p + 1, nbs):
                A[q, p] = A[p, q]
        for j in range(nbs):
            s = A[j, j]
            for p in range(j):
                s -= L[j, p] * L[j, p]
            L[j, j] = np.sqrt(s)
            for r in range(j + 1, nbs):
                s = A[r, j]
                for p in range(j):
                    s -= L[r, p] * L[j, p]
                L[r, j] = s / L[j, j]
        for r in range(nbs):
            rhs[r] = 0.0
        rhs[0] = 1.0
        _solve(L, rhs, g, nbs)
        for a in range(k):
            s = g[0]
            for p in range(1, nbs):
                s += P[p, a] * g[p]
            Pg[a] = s
            cols[pos + a] = buf[a]
            vals[0, pos + a] = w[a] * s
        for d in range(dim):
            for p in range(nbs):
                rhs[p] = 0.0
            for a in range(k):
                u = dw[d, a] * Pg[a]
                rhs[0] -= u
                for p in range(1, nbs):
                    rhs[p] -= u * P[p, a]
            rhs[1 + d] += inv_r
            _solve(L, rhs, g, nbs)
            for a in range(k):
                s = g[0]
                for p in range(1, nbs):
                    s += P[p, a] * g[p]
                vals[1 + d, pos + a] = dw[d, a] * Pg[a] + w[a] * s
        pos += k
        indptr[i + 1] = pos
    return indptr, cols[:pos], vals[:, :pos]


@nb.njit(**FM)
def _solve(L, b, x, n):
    for r in range(n):
        s = b[r]
        for p in range(r):
            s -= L[r, p] * x[p]
        x[r] = s / L[r, r]
    for r in range(n - 1, -1, -1):
        s = x[r]
        for p in range(r + 1, n):
            s -= L[p, r] * x[p]
        x[r] = s / L[r, r]


def shape_functions_numba(nodes, points, radius, cap_per_point=120):
    n, dim = nodes.shape
    g = mls._NodeGrid(nodes, np.full(dim, radius))
    snodes = np.ascontiguousarray(nodes[g.order].T)
    nodesT = np.ascontiguousarray(nodes.T)
    indptr, cols, vals = _kernel(points, nodesT, snodes, g.order.astype(np.int64), g.start, g.lo, g.cell, g.shape,
                                 radius, 1024, cap_per_point * len(points))
    shape = (len(points), n)
    cols = cols.astype(np.int32)
    indptr = indptr.astype(np.int32)
    mats = [mls._csr(vals[j], cols, indptr, shape, True) for j in range(dim + 1)]
    return mats[0], mats[1:]


def main():
    mls.set_threads(1)
    rng = np.random.default_rng(0)
    cases = [dict(name="2d_scattered", dim=2, nodes=10000, neighbours=20, layout="scattered"),
             dict(name="2d_grid", dim=2, nodes=10000, neighbours=20, layout="grid"),
             dict(name="3d_scattered", dim=3, nodes=20000, neighbours=60, layout="scattered"),
             dict(name="3d_grid", dim=3, nodes=19683, neighbours=60, layout="grid")]
    for case in cases:
        nodes, pts, r = shape_case(case, 100000, rng)
        sub = pts[:1000]
        P0, G0 = mls.shape_functions(nodes, pts, r)
        P1, G1 = shape_functions_numba(nodes, pts, r)
        err = max(abs(P0 - P1).max(), *(abs(a - b).max() * r for a, b in zip(G0, G1)))
        if not err < 1e-10:
            sys.exit(f"compiled_kernel: {case['name']}: differs from meshfree.mls by {err:.3g}")
        fs = {"numpy": lambda: mls.shape_functions(nodes, pts, r),
              "numba": lambda: shape_functions_numba(nodes, pts, r),
              "loop": lambda: loop_shape_functions(nodes, sub, r)}
        t = {k: [] for k in fs}
        for rep in range(5):
            for k in (list(fs) if rep % 2 == 0 else list(fs)[::-1]):
                t0 = time.perf_counter()
                fs[k]()
                t[k].append(time.perf_counter() - t0)
        us = {k: 1e6 * np.median(v) / (len(sub) if k == "loop" else len(pts)) for k, v in t.items()}
        print(f"{case['name']:<14} us per point: library {us['numpy']:6.2f}, compiled {us['numba']:6.2f}, "
              f"loop {us['loop']:6.1f}; loop / library {us['loop'] / us['numpy']:5.1f}x, "
              f"loop / compiled {us['loop'] / us['numba']:5.1f}x; max difference {err:.1e}", flush=True)


if __name__ == "__main__":
    main()
