"""Experiment, not part of the library or of ``make bench``: a compiled per-point MLS kernel (numba), to
measure whether the former loop-ratio target (>= 40x over the per-point loop) is a limit of NumPy or of
the problem. Linear basis, cubic weight, circular supports of one radius, one thread - the bench's shape
cases. The kernel finds each point's neighbours on the same cell grid as meshfree.efgm.mls (cell = radius / 3,
runs along the last axis cut to the ball's chord), sorts them by node (insertion sort of the short row),
accumulates the moment matrix while it evaluates the weights, factorises it (Cholesky) and solves for the
values and gradients, writing CSR rows in one pass; fastmath, no bounds checks. Two kernels: a
straightforward one (the moment matrix and its factor in small arrays; 2D and 3D) and, for 3D, one that keeps
the moment matrix, its factor and the right-hand sides in scalars (registers) instead. The fastest of them
(registers in 3D) also runs on both cores ("2 threads": two halves of the points, the same entries to the
last bit, checked), the target machine's 2 cores, against the loop in one thread.

Needs numba, which the project does not install (Debian: ``apt-get install python3-numba``, 0.56.4 works
with Debian's numpy 1.24). Run: ``.venv/bin/python -m studies.performance.experiments.compiled_kernel``.
It times the library, this kernel and the bench's loop baseline interleaved in one process (medians of 5)
and checks that the kernel's values and gradients equal the library's to 1e-10.
"""
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

try:
    import numba as nb
except ImportError:                                      # pragma: no cover - optional experiment
    sys.exit("compiled_kernel: needs numba (apt-get install python3-numba); the library does not use it")

from meshfree.efgm import mls, neighbours, workers
from studies.performance.shape import loop_shape_functions, shape_case

FM = dict(cache=True, fastmath=True, boundscheck=False, nogil=True)     # nogil: two threads run it at once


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
                    if n == out.shape[0]:
                        raise ValueError("compiled_kernel: more neighbours than the row buffer")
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
                        if n == out.shape[0]:
                            raise ValueError("compiled_kernel: more neighbours than the row buffer")
                        out[n] = p
                        n += 1
    return n


@nb.njit(**FM)
def _neighbours(x, snodes, order, start, lo, cell, shape, r2, buf, room):
    """The neighbours of x as node numbers in buf[:k], ascending (insertion sort of the short row); k.
    ``room``: the entries left in the output (bounds are not checked in these kernels, so here)."""
    k = _search(x, snodes, start, lo, cell, shape, r2, buf)
    if k > room:
        raise ValueError("compiled_kernel: more entries than cap_per_point x points")
    for a in range(k):
        buf[a] = order[buf[a]]
    for a in range(1, k):
        v = buf[a]
        b = a - 1
        while b >= 0 and buf[b] > v:
            buf[b + 1] = buf[b]
            b -= 1
        buf[b + 1] = v
    return k


@nb.njit(**FM)
def _kernel(points, nodesT, snodes, order, start, lo, cell, shape, radius, width, cols, vals, indptr, pos, end):
    """CSR rows of ``points`` written to cols / vals from position ``pos`` on (at most up to ``end``);
    indptr[i + 1] the end of row i; returns the end of the last row."""
    m, dim = points.shape
    nbs = dim + 1
    r2 = radius * radius
    inv_r = 1.0 / radius
    buf = np.empty(width, np.int64)
    P = np.empty((nbs, width))
    w = np.empty(width)
    dw = np.empty((dim, width))
    A = np.zeros((nbs, nbs))
    L = np.zeros((nbs, nbs))
    g = np.empty(nbs)
    rhs = np.empty(nbs)
    Pg = np.empty(width)
    for i in range(m):
        x = points[i]
        k = _neighbours(x, snodes, order, start, lo, cell, shape, r2, buf, end - pos)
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
    return pos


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


@nb.njit(**FM)
def _chol4(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33):
    """Cholesky factor of a symmetric 4x4 matrix as scalars: the off-diagonal entries and the reciprocal
    diagonal."""
    i0 = 1.0 / np.sqrt(a00)
    l10, l20, l30 = a01 * i0, a02 * i0, a03 * i0
    i1 = 1.0 / np.sqrt(a11 - l10 * l10)
    l21, l31 = (a12 - l20 * l10) * i1, (a13 - l30 * l10) * i1
    i2 = 1.0 / np.sqrt(a22 - l20 * l20 - l21 * l21)
    l32 = (a23 - l30 * l20 - l31 * l21) * i2
    i3 = 1.0 / np.sqrt(a33 - l30 * l30 - l31 * l31 - l32 * l32)
    return l10, l20, l30, l21, l31, l32, i0, i1, i2, i3


@nb.njit(**FM)
def _solve4(L, b0, b1, b2, b3):
    l10, l20, l30, l21, l31, l32, i0, i1, i2, i3 = L
    y0 = b0 * i0
    y1 = (b1 - l10 * y0) * i1
    y2 = (b2 - l20 * y0 - l21 * y1) * i2
    y3 = (b3 - l30 * y0 - l31 * y1 - l32 * y2) * i3
    x3 = y3 * i3
    x2 = (y2 - l32 * x3) * i2
    x1 = (y1 - l21 * x2 - l31 * x3) * i1
    x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3) * i0
    return x0, x1, x2, x3


@nb.njit(**FM)
def _kernel_3d(points, nodesT, snodes, order, start, lo, cell, shape, radius, width, cols, vals, indptr, pos, end):
    """The 3D kernel with the moment matrix, the factor and the right-hand sides in scalars (registers)
    instead of small arrays, and the basis stored per coordinate (outputs as in :func:`_kernel`)."""
    m = points.shape[0]
    r2 = radius * radius
    inv_r = 1.0 / radius
    buf = np.empty(width, np.int64)
    p1, p2, p3 = np.empty(width), np.empty(width), np.empty(width)
    w, f, Pg = np.empty(width), np.empty(width), np.empty(width)
    for i in range(m):
        x = points[i]
        k = _neighbours(x, snodes, order, start, lo, cell, shape, r2, buf, end - pos)
        a00 = a01 = a02 = a03 = a11 = a12 = a13 = a22 = a23 = a33 = 0.0
        x0, x1, x2 = x[0], x[1], x[2]
        for a in range(k):
            node = buf[a]
            q1 = (nodesT[0, node] - x0) * inv_r
            q2 = (nodesT[1, node] - x1) * inv_r
            q3 = (nodesT[2, node] - x2) * inv_r
            rr = np.sqrt(q1 * q1 + q2 * q2 + q3 * q3)
            qq = max(1.0 - rr, 0.0)
            h = max(0.5 - rr, 0.0)
            wa = 4.0 / 3.0 * (qq * qq * qq - 4.0 * h * h * h)
            f[a] = 4.0 * (qq * qq - 4.0 * h * h) * inv_r / max(rr, 1e-300)      # dw/dx_d = f q_d
            p1[a], p2[a], p3[a], w[a] = q1, q2, q3, wa
            a00 += wa
            a01 += wa * q1
            a02 += wa * q2
            a03 += wa * q3
            a11 += wa * q1 * q1
            a12 += wa * q1 * q2
            a13 += wa * q1 * q3
            a22 += wa * q2 * q2
            a23 += wa * q2 * q3
            a33 += wa * q3 * q3
        L = _chol4(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33)
        g0, g1, g2, g3 = _solve4(L, 1.0, 0.0, 0.0, 0.0)
        r0 = r1 = r2_ = r3 = s0 = s1 = s2 = s3 = t0 = t1 = t2 = t3 = 0.0
        for a in range(k):
            pg = g0 + g1 * p1[a] + g2 * p2[a] + g3 * p3[a]
            Pg[a] = pg
            cols[pos + a] = buf[a]
            vals[0, pos + a] = w[a] * pg
            fp = f[a] * pg                                  # -(dA_d gamma) = -sum dw_d Pg p
            u = fp * p1[a]
            r0 -= u
            r1 -= u * p1[a]
            r2_ -= u * p2[a]
            r3 -= u * p3[a]
            u = fp * p2[a]
            s0 -= u
            s1 -= u * p1[a]
            s2 -= u * p2[a]
            s3 -= u * p3[a]
            u = fp * p3[a]
            t0 -= u
            t1 -= u * p1[a]
            t2 -= u * p2[a]
            t3 -= u * p3[a]
        d0 = _solve4(L, r0, r1 + inv_r, r2_, r3)
        d1 = _solve4(L, s0, s1, s2 + inv_r, s3)
        d2 = _solve4(L, t0, t1, t2, t3 + inv_r)
        for a in range(k):
            fp = f[a] * Pg[a]
            wa = w[a]
            vals[1, pos + a] = fp * p1[a] + wa * (d0[0] + d0[1] * p1[a] + d0[2] * p2[a] + d0[3] * p3[a])
            vals[2, pos + a] = fp * p2[a] + wa * (d1[0] + d1[1] * p1[a] + d1[2] * p2[a] + d1[3] * p3[a])
            vals[3, pos + a] = fp * p3[a] + wa * (d2[0] + d2[1] * p1[a] + d2[2] * p2[a] + d2[3] * p3[a])
        pos += k
        indptr[i + 1] = pos
    return pos


@nb.njit(**FM)
def _move_down(cols, vals, src, dst, n):
    """Entries src .. src + n moved to dst .. dst + n (dst <= src: a forward copy is safe)."""
    for a in range(n):
        cols[dst + a] = cols[src + a]
        for j in range(vals.shape[0]):
            vals[j, dst + a] = vals[j, src + a]


def shape_functions_compiled(nodes, points, radius, registers=False, cap_per_point=120, threads=1):
    """(Phi, [dPhi/dx_k]) as CSR, like meshfree.efgm.mls.shape_functions for these cases; ``registers``: the
    3D kernel with its small algebra in scalars; ``threads``: the points split into that many contiguous
    parts, each run by the kernel in its own thread (it releases the GIL) into its own region of one
    output, the regions then moved down to close the gaps (the same entries to the last bit)."""
    n, dim = nodes.shape
    m = len(points)
    g = neighbours.NodeGrid(nodes, np.full(dim, radius))
    kernel = _kernel_3d if registers else _kernel
    args = (np.ascontiguousarray(nodes.T), np.ascontiguousarray(nodes[g.order].T), g.order.astype(np.int64),
            g.start, g.lo, g.cell, g.shape, radius, 1024)
    # outputs allocated by NumPy (large arrays get its transparent-huge-page advice, as the library's do);
    # part j writes from cut_j * cap_per_point on, then the parts are moved down to close the gaps
    cols = np.empty(cap_per_point * m, np.int32)
    vals = np.empty((dim + 1, cap_per_point * m))
    indptr = np.zeros(m + 1, np.int32)
    cuts = np.linspace(0, m, threads + 1).astype(int)

    def part(j):
        a, b = cuts[j], cuts[j + 1]
        return kernel(np.ascontiguousarray(points[a:b]), *args, cols, vals, indptr[a:], cap_per_point * a,
                      cap_per_point * b)

    if threads == 1:
        ends = [part(0)]
    else:
        with ThreadPoolExecutor(threads) as pool:
            ends = list(pool.map(part, range(threads)))
    size = ends[0]
    for j in range(1, threads):
        a, b, src = cuts[j], cuts[j + 1], cap_per_point * cuts[j]
        _move_down(cols, vals, src, size, ends[j] - src)
        indptr[a + 1:b + 1] -= src - size
        size += ends[j] - src
    mats = []
    for j in range(dim + 1):                                  # rows written sorted: canonical CSR
        M = sp.csr_matrix((vals[j, :size], cols[:size], indptr), shape=(m, n))
        M.has_sorted_indices = M.has_canonical_format = True
        mats.append(M)
    return mats[0], mats[1:]


def main():
    workers.set_threads(1)
    rng = np.random.default_rng(0)
    cases = [dict(name="2d_scattered", dim=2, nodes=10000, neighbours=20, layout="scattered"),
             dict(name="2d_grid", dim=2, nodes=10000, neighbours=20, layout="grid"),
             dict(name="3d_scattered", dim=3, nodes=20000, neighbours=60, layout="scattered"),
             dict(name="3d_grid", dim=3, nodes=19683, neighbours=60, layout="grid")]
    for case in cases:
        nodes, pts, r = shape_case(case, 100000, rng)
        sub = pts[:1000]
        fs = {"library": lambda: mls.shape_functions(nodes, pts, r),
              "compiled": lambda: shape_functions_compiled(nodes, pts, r),
              "loop": lambda: loop_shape_functions(nodes, sub, r)}
        if case["dim"] == 3:
            fs["registers"] = lambda: shape_functions_compiled(nodes, pts, r, registers=True)
        # both cores (the target machine): the fastest kernel on two halves of the points, two threads
        fs["2 threads"] = lambda: shape_functions_compiled(nodes, pts, r, registers=case["dim"] == 3, threads=2)
        P0, G0 = fs["library"]()
        got = {k: fs[k]() for k in fs if k not in ("library", "loop")}
        for k, (P1, G1) in got.items():
            err = max(abs(P0 - P1).max(), *(abs(a - b).max() * r for a, b in zip(G0, G1)))
            if not err < 1e-10:
                sys.exit(f"compiled_kernel: {case['name']} ({k}): differs from meshfree.efgm.mls by {err:.3g}")
        one, two = got["registers" if case["dim"] == 3 else "compiled"], got["2 threads"]
        if not all(np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
                   and np.array_equal(a.data, b.data) for a, b in zip([one[0]] + one[1], [two[0]] + two[1])):
            sys.exit(f"compiled_kernel: {case['name']}: two threads differ from one")
        t = {k: [] for k in fs}
        for rep in range(5):
            for k in (list(fs) if rep % 2 == 0 else list(fs)[::-1]):
                t0 = time.perf_counter()
                fs[k]()
                t[k].append(time.perf_counter() - t0)
        us = {k: 1e6 * np.median(v) / (len(sub) if k == "loop" else len(pts)) for k, v in t.items()}
        print(f"{case['name']:<14} us per point (loop / it): " + ", ".join(
            f"{k} {v:.2f}" + ("" if k == "loop" else f" ({us['loop'] / v:.1f}x)") for k, v in us.items()), flush=True)


if __name__ == "__main__":
    main()
