"""What an EFGM solve will cost, before it runs (``mfbench check``): sizes and a memory estimate.

The FEM backend's estimate is ``fem_reference.estimate``. EFGM: the nodes and the volume quadrature are built (both cheap), and the neighbours of a sample of points
are counted in a k-d tree with the initial support radius (dilation x spacing; adaptive growth can only add
to it): from them the shape-function storage (values and gradients at every quadrature point, CSR), the
nonzeros of K (nodes whose supports overlap: within two radii) and their memory. The direct solve's fill
is not estimated (memory_mb counts K three times: K, K + K^b and the solver's copy).
"""

import numpy as np

# a scene with more quadrature points per node than this gets a warning: the paper's default 3D cells put
# 235 points per node on a 726-node box, where the conforming scheme gives the same answer to 0.07 % with
# about 20
POINTS_PER_NODE_WARNING = 60
SAMPLE = 2000


def _neighbour_counts(nodes, points, radius, seed=0):
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(seed)
    sample = points if len(points) <= SAMPLE else points[rng.choice(len(points), SAMPLE, replace=False)]
    tree = cKDTree(nodes)
    return np.array([len(n) for n in tree.query_ball_point(sample, radius)], dtype=float)


def efgm_estimate(scene):
    """Sizes and memory (MB) of the EFGM discretisation of ``scene``, without assembling it."""
    from .efgm.quadrature import domain_quadrature
    nodes = scene.node_positions()
    qpts, _ = domain_quadrature(scene, nodes)
    e = scene.discretization["efgm"]
    r = e["dilation"] * scene.discretization["spacing"]
    dim = scene.dim
    per_point = float(np.mean(_neighbour_counts(nodes, qpts, r)))
    per_node = float(np.mean(_neighbour_counts(nodes, nodes, 2 * r)))
    nnz = int(len(nodes) * per_node * dim * dim)
    shape_mb = len(qpts) * per_point * (1 + dim) * 12 / 2 ** 20        # CSR: 8-byte values + 4-byte columns
    k_mb = nnz * 12 / 2 ** 20
    return {"backend": "efgm", "n_nodes": int(len(nodes)), "dofs": int(len(nodes) * dim),
            "n_quadrature": int(len(qpts)), "points_per_node": len(qpts) / max(len(nodes), 1),
            "neighbours_per_point": per_point, "nnz": nnz, "memory_mb": shape_mb + 3 * k_mb,
            "scheme": e["quadrature"]["scheme"]}


def warnings(estimate):
    """One-line warnings about an estimate."""
    out = []
    if estimate["backend"] == "efgm" and estimate["points_per_node"] > POINTS_PER_NODE_WARNING:
        out.append(f"{estimate['n_quadrature']} quadrature points on {estimate['n_nodes']} nodes "
                   f"({estimate['points_per_node']:.0f} per node): the cost is in the quadrature; "
                   "discretization.efgm.quadrature.scheme = \"conforming\" or fewer cells is usually as accurate")
    return out
