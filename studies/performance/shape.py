"""Shape functions per point: the library's vectorised MLS evaluation against a per-point loop with the
same formulas (the baseline), the neighbour search alone (the library's, and SciPy's k-d tree only
counting) and the evaluation with the library's default threads, timed interleaved."""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from meshfree.efgm import mls, moments, workers


def unit_ball(dim):
    return np.pi if dim == 2 else 4.0 / 3.0 * np.pi


# ----------------------------------------------------------------------------- shape functions
def loop_shape_functions(nodes, points, radius):
    """Per-point reference implementation (the baseline): for every point, find its neighbours with
    the k-d tree, build the moment matrix A and B = [w_I p(x_I)], solve, then the gradients. Linear
    basis, cubic weight, circular supports of one radius - the same MLS formulas as meshfree.efgm.mls."""
    tree = cKDTree(nodes)
    dim = nodes.shape[1]
    e0 = np.zeros(dim + 1)
    e0[0] = 1.0
    rows, cols, vals = [], [], [[] for _ in range(dim + 1)]
    for i, x in enumerate(points):
        idx = np.array(sorted(tree.query_ball_point(x, radius)), dtype=np.int64)
        d = x - nodes[idx]
        dist = np.sqrt(np.sum(d * d, axis=1))
        keep = dist < radius
        idx, d, dist = idx[keep], d[keep], dist[keep]
        w, dw_dr = moments.weight_function(dist / radius)
        dw = (np.where(dist > 0, dw_dr / np.where(dist > 0, dist * radius, 1.0), 0.0))[:, None] * d
        P = np.hstack([np.ones((len(idx), 1)), (nodes[idx] - x) / radius])
        B = (w[:, None] * P).T                                   # (n_basis, k)
        A = B @ P
        gamma = np.linalg.solve(A, e0)
        Pg = P @ gamma
        rows.append(np.full(len(idx), i))
        cols.append(idx)
        vals[0].append(w * Pg)
        for k in range(dim):
            dA = (dw[:, k, None] * P).T @ P
            rhs = -dA @ gamma
            rhs[1 + k] += 1.0 / radius
            dg = np.linalg.solve(A, rhs)
            vals[1 + k].append(dw[:, k] * Pg + w * (P @ dg))
    r, c = np.concatenate(rows), np.concatenate(cols)
    shape = (len(points), len(nodes))
    mats = [sp.csr_matrix((np.concatenate(v), (r, c)), shape=shape) for v in vals]
    return mats[0], mats[1:]


def shape_case(case, n_points, rng):
    dim, n = case["dim"], case["nodes"]
    if case["layout"] == "grid":
        side = int(round(n ** (1.0 / dim)))
        ax = np.linspace(0.0, 1.0, side)
        nodes = np.stack(np.meshgrid(*([ax] * dim), indexing="ij"), -1).reshape(-1, dim)
    else:
        nodes = rng.random((n, dim))
    radius = (case["neighbours"] / (len(nodes) * unit_ball(dim))) ** (1.0 / dim)
    margin = 1.05 * radius                                   # every point has a full support
    points = margin + (1 - 2 * margin) * rng.random((n_points, dim))
    return nodes, points, radius


def bench_shape(cfg, bench, n_points, n_loop, rng, threads=1):
    out = {}
    for case in cfg["shape"]["cases"]:
        nodes, points, radius = shape_case(case, n_points, rng)
        name = f"shape_{case['name']}"
        sub = points[:n_loop]

        def threaded():
            with workers.using_threads(threads):
                return mls.shape_functions(nodes, points, radius)

        # the neighbour search on its own: SciPy's compiled k-d tree only counting each point's neighbours
        # (no lists; the least any implementation built on it pays), and the library's search (padded lists)
        fs = {"efgm": lambda: mls.shape_functions(nodes, points, radius),
              "loop": lambda: loop_shape_functions(nodes, sub, radius),
              "kdtree_count": lambda: cKDTree(nodes).query_ball_point(points, radius, return_length=True),
              "search": lambda: mls.find_neighbours(nodes, points, radius)}
        if threads > 1:
            fs["threads"] = threaded
        timed = bench.time_interleaved(fs)
        sec, rep, (Phi, grads) = timed["efgm"]
        n, dim = nodes.shape
        bench.add(name, "efgm", n, n_points, Phi.nnz, "shape_functions", sec, rep)
        lsec, lrep, (lPhi, lgrads) = timed["loop"]
        bench.add(name, "loop", n, n_loop, lPhi.nnz, "shape_functions", lsec, lrep)
        Psub, gsub = mls.shape_functions(nodes, sub, radius)
        diff = max(abs(Psub - lPhi).max(), *(abs(a - b).max() * radius for a, b in zip(gsub, lgrads)))
        ksec, krep, kcount = timed["kdtree_count"]
        bench.add(name, "kdtree_count", n, n_points, int(kcount.sum()), "neighbour_search", ksec, krep)
        ssec, srep, found = timed["search"]
        bench.add(name, "efgm", n, n_points, int(found.mask.sum()), "neighbour_search", ssec, srep)
        out[case["name"]] = {"us_per_point": 1e6 * sec / n_points, "loop_us_per_point": 1e6 * lsec / n_loop,
                             "speedup_vs_loop": (lsec / n_loop) / (sec / n_points),
                             "mean_neighbours": Phi.nnz / n_points, "points": n_points, "nodes": n,
                             "loop_points": n_loop,
                             "max_abs_difference_vs_loop": float(diff),
                             "search_us_per_point": 1e6 * ssec / n_points,
                             "kdtree_count_us_per_point": 1e6 * ksec / n_points,
                             "kdtree_mean_neighbours": float(kcount.mean()),
                             "loop_over_kdtree_count": (lsec / n_loop) / (ksec / n_points)}
        if threads > 1:                      # the library's default on this machine: both cores
            tsec, trep, (tPhi, tgrads) = timed["threads"]
            bench.add(name, f"efgm_{threads}_threads", n, n_points, tPhi.nnz, "shape_functions", tsec, trep)
            same = all(np.array_equal(a.data, b.data) for a, b in zip([tPhi] + tgrads, [Phi] + grads))
            out[case["name"]].update(threads=threads, us_per_point_threads=1e6 * tsec / n_points,
                                     threads_speedup=sec / tsec, threads_bit_identical=bool(same))
    return out
