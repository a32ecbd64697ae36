"""Scenes, ground truth and the state-space filter model of the Kalman study, backend-agnostic.

Everything here goes through the scene contract: ``backend.discretize(scene)`` gives M, C, K, K^b,
R^b and ``interpolation(points)``, for EFGM and FEM alike.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import meshfree
from studies.output import read_npz, write_npz
from meshfree.tracking import statespace

EDGES = ("left", "right")


def plate_size(cfg):
    p = cfg["plate"]
    return [(p["nx"] - 1) * p["spacing"], (p["ny"] - 1) * p["spacing"]]


def plate_nodes(cfg):
    """The 66 nodes (n, 2), x fastest."""
    p = cfg["plate"]
    Lx, Ly = plate_size(cfg)
    x, y = np.meshgrid(np.linspace(0, Lx, p["nx"]), np.linspace(0, Ly, p["ny"]))
    return np.column_stack([x.ravel(), y.ravel()])


def edge_node_index(cfg, nodes):
    """Indices of the left-edge then right-edge nodes, each sorted by y (12 for the paper)."""
    Lx, _ = plate_size(cfg)
    tol = 1e-9 * Lx
    out = []
    for x0 in (0.0, Lx):
        idx = np.nonzero(np.abs(nodes[:, 0] - x0) < tol)[0]
        out.append(idx[np.argsort(nodes[idx, 1])])
    return np.concatenate(out)


def materials(cfg, anisotropic):
    m = cfg["material"]
    if not anisotropic:
        return [{"region": "left", "model": "isotropic", "E": m["isotropic_E"], "nu": m["nu"], "density": m["density"]},
                {"model": "isotropic", "E": m["isotropic_E"], "nu": m["nu"], "density": m["density"]}]
    common = {"model": "transversely_isotropic", "E_fiber": m["E_fiber"], "E_cross": m["E_cross"], "nu": m["nu"],
              "density": m["density"]}
    return [dict(common, region="left", fiber_angle=m["left_fiber_angle"]),
            dict(common, fiber_angle=m["right_fiber_angle"])]


# A set-up of the compared models: EFGM support dilation, interface treatment ("none": shape functions
# shared across the interface; "nitsche": visibility + Nitsche coupling) and interface position ("column":
# on the middle node column, the paper's; "between": half a spacing to the right, between two columns).
# FEM reads only the position. PAPER is the paper's set-up.
PAPER = {"dilation": 2.0, "interface": "none", "position": "column"}
POSITIONS = ("column", "between")
FORMULATIONS = ("paper", "consistent")


def interface_x(cfg, position="column"):
    """The x of the material interface: the middle node column, or half a spacing to its right."""
    Lx, _ = plate_size(cfg)
    if position not in POSITIONS:
        raise ValueError(f"interface position must be one of {', '.join(POSITIONS)}, got {position!r}")
    return Lx / 2 + (0.5 * cfg["plate"]["spacing"] if position == "between" else 0.0)


def base_scene(cfg, anisotropic, name, position="column"):
    Lx, Ly = plate_size(cfg)
    return {
        "name": name, "dim": 2, "plane": cfg["material"]["plane"],
        "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [Lx, Ly]},
        "regions": [{"name": "left", "box": [[0.0, interface_x(cfg, position)], [0.0, Ly]]}],
        "materials": materials(cfg, anisotropic),
        "dynamics": {"rayleigh": list(cfg["dynamics"]["rayleigh"])},
        "discretization": {"spacing": cfg["plate"]["spacing"]},
    }


# the configuration keys each scene key comes from (for errors in a scene built from the configuration)
SCENE_KEY_SOURCES = {"geometry": "plate.nx, plate.ny, plate.spacing", "discretization": "plate, truth",
                     "regions": "plate", "materials": "material", "plane": "material.plane",
                     "dynamics": "dynamics.rayleigh", "constraints": "filter.alpha"}


MATERIAL_KEY_SOURCES = {"nu": "material.nu", "E": "material.isotropic_E", "E_f": "material.E_fiber",
                        "E_fiber": "material.E_fiber", "E_cf": "material.E_cross", "E_cross": "material.E_cross",
                        "density": "material.density", "fiber_angle": "material.left_fiber_angle, "
                        "material.right_fiber_angle"}


def config_scene(cfg, raw):
    """meshfree.Scene of ``raw``, a scene built from the configuration ``cfg``; a SceneError becomes a
    ConfigError naming the configuration file and the keys the offending scene key comes from."""
    from studies.config import ConfigError
    try:
        return meshfree.Scene.from_dict(raw)
    except meshfree.SceneError as exc:
        key = str(exc.key or "")
        top, last = key.split(".")[0].split("[")[0], key.rsplit(".", 1)[-1]
        keys = MATERIAL_KEY_SOURCES.get(last) if top == "materials" else None
        keys = keys or SCENE_KEY_SOURCES.get(top, "its values")
        raise ConfigError(f"{getattr(cfg, 'source', 'configuration')}: key {keys}: {exc.message} "
                          f"(in the scene it builds: [{exc.key}])") from None


def hat(ys, j):
    """Piecewise-linear hat function of node j along an edge with node ordinates ys (callable(points, t))."""
    def f(points, t=0.0):
        e = np.zeros(len(ys))
        e[j] = 1.0
        return np.interp(points[:, 1], ys, e)
    return f


def model_scene(cfg, anisotropic, values=None, variant=None):
    """The compared model on the 66 nodes: penalty alpha on the measured (left, right) edges.

    values: {edge: [fx, fy]} prescribed displacement fields (default zero) - only R^b depends on them.
    variant: the set-up (:data:`PAPER` by default; keys dilation, interface, position).
    """
    v = dict(PAPER, **(variant or {}))
    raw = base_scene(cfg, anisotropic, "kalman_model", v["position"])
    raw["discretization"]["nodes"] = plate_nodes(cfg).tolist()
    raw["discretization"]["fem"] = {"mesh": "nodes", "degree": 1}
    raw["discretization"]["efgm"] = {"dilation": float(v["dilation"]), "visibility": v["interface"] != "none",
                                     "interface": v["interface"]}
    raw["constraints"] = [{"boundary": e, "method": "penalty", "alpha": cfg["filter"]["alpha"],
                           "value": (values or {}).get(e, 0.0)} for e in EDGES]
    return config_scene(cfg, raw)


def truth_scene(cfg, position="column"):
    """Fine P2 anisotropic model with unit outward tractions on the left and right edges (free body)."""
    raw = base_scene(cfg, True, "kalman_truth", position)
    raw["discretization"] = {"spacing": cfg["plate"]["spacing"] / cfg["truth"]["refinement"],
                             "fem": {"degree": cfg["truth"]["degree"], "mesh": "gmsh"}}
    raw["loads"] = [{"kind": "traction", "boundary": "left", "value": [-1.0, 0.0]},
                    {"kind": "traction", "boundary": "right", "value": [1.0, 0.0]}]
    return config_scene(cfg, raw)


def load_profile(cfg, t):
    """p(t) = traction * (1 - cos(2 pi t / period)) / 2."""
    L = cfg["loading"]
    return L["traction"] * 0.5 * (1.0 - np.cos(2 * np.pi * np.asarray(t) / L["period"]))


def frame_times(cfg):
    L = cfg["loading"]
    return np.arange(L["frames"]) * L["period"] / L["frames"]


def _key(obj):
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def newmark(M, C, K, f_of_t, times, substeps, beta=0.25, gamma=0.5):
    """Displacements (len(times), n) of M u'' + C u' + K u = f(t) from rest, Newmark average acceleration
    with ``substeps`` steps per frame interval (an integrator independent of the compared models' ZOH)."""
    dt = (times[1] - times[0]) / substeps
    n = M.shape[0]
    u = np.zeros(n)
    v = np.zeros(n)
    lu = spla.splu((M + gamma * dt * C + beta * dt * dt * K).tocsc())
    f0 = f_of_t(times[0])
    a = spla.splu(M.tocsc()).solve(f0 - K @ u - C @ v)
    out = [u.copy()]
    t = times[0]
    for _ in range(len(times) - 1):
        for _ in range(substeps):
            t += dt
            up = u + dt * v + (0.5 - beta) * dt * dt * a
            vp = v + (1 - gamma) * dt * a
            a = lu.solve(f_of_t(t) - C @ vp - K @ up)
            u = up + beta * dt * dt * a
            v = vp + gamma * dt * a
        out.append(u.copy())
    U = np.array(out)
    if not np.all(np.isfinite(U)):
        raise meshfree.NumericalError("ground-truth integration produced NaN/inf")
    return U


def ground_truth(cfg, cache_dir, dense_points, position="column"):
    """Truth displacements at the 66 nodes (frames, 66, 2) and at dense points (frames, m, 2), cached
    on disk keyed by every input that determines them. A cache entry that cannot be read (truncated,
    garbage, wrong shapes, non-finite) is computed again and replaced; entries are written to a unique
    temporary file in the cache folder and moved into place, so concurrent runs never see a partial one."""
    key = _key({k: cfg[k] for k in ("plate", "material", "loading", "dynamics", "truth")} |
               {"dense": np.asarray(dense_points).round(12).tolist(), "version": 1}
               | ({} if position == "column" else {"position": position}))
    path = Path(cache_dir) / f"kalman_truth_{key}.npz"
    cached = _read_truth(path, (len(frame_times(cfg)), len(plate_nodes(cfg)), len(dense_points)))
    if cached is not None:
        return cached
    fem = meshfree.backend("fem")
    model = fem.discretize(truth_scene(cfg, position))
    times = frame_times(cfg)
    f_unit = model.f
    U = newmark(model.M, model.C, model.K, lambda t: load_profile(cfg, t) * f_unit, times, cfg["truth"]["substeps"])
    nodes = plate_nodes(cfg)
    Pn = model.interpolation(nodes)
    Pd = model.interpolation(dense_points)
    at_nodes = np.stack([Pn @ u.reshape(-1, 2) for u in U])
    at_dense = np.stack([Pd @ u.reshape(-1, 2) for u in U])
    stats = {"dofs": int(model.dofs) if hasattr(model, "dofs") else int(model.K.shape[0]),
             "n_nodes": int(len(model.nodes))}
    _write_truth(path, at_nodes, at_dense, stats)
    return at_nodes, at_dense, stats


def _read_truth(path, shape):
    """The cached (nodes, dense, stats) at ``path``, or None when it is absent or unusable; ``shape``:
    (frames, nodes, dense points) expected."""
    frames, n_nodes, n_dense = shape
    out = read_npz(path, {"nodes": (frames, n_nodes, 2), "dense": (frames, n_dense, 2)})
    return None if out is None else (out["nodes"], out["dense"], out["stats"])


def _write_truth(path, at_nodes, at_dense, stats):
    """Write a cache entry atomically (studies.output.write_npz)."""
    write_npz(path, {"nodes": at_nodes, "dense": at_dense, "stats": stats})


class FilterModel:
    """State-space model of one method (backend) and material choice.

    A, B, Q of x = [V; V'] (Eq. 21-25) with K + K^b, H (24, 2n) mapping the state to the measured
    edge-node displacements, L (n_dofs, 24) mapping measured edge values to R^b, and Phi_nodes
    (66, n_nodes) giving the displacement at the 66 nodes (EFGM unknowns are not nodal values).
    """

    def __init__(self, cfg, method, anisotropic, rb_operator=None, variant=None):
        be = meshfree.backend(method)
        self.variant = dict(PAPER, **(variant or {}))
        model = be.discretize(model_scene(cfg, anisotropic, variant=self.variant))
        nodes = plate_nodes(cfg)
        edge = edge_node_index(cfg, nodes)
        self.dim = 2
        self.model = model
        n = model.K.shape[0]
        Kt = (model.K + model.Kb).tocsr()
        # W = q I enters Q_d linearly, so Q_d is computed once for q = 1 and scaled per run
        self.system = statespace.discretize(model.M, model.C, Kt, float(frame_times(cfg)[1]), process_noise=1.0)
        Phi_e = model.interpolation(nodes[edge])
        Hu = sp.kron(Phi_e, sp.identity(2)).toarray()
        self.H = np.hstack([Hu, np.zeros_like(Hu)])
        self.Phi_nodes = model.interpolation(nodes)
        self.L = (rb_operator if rb_operator is not None
                  else self.rb_operator(cfg, method, anisotropic, n, self.variant))
        self.G = self.system.B @ self.L              # measured edge values -> state, over one frame
        self.n = n

    @staticmethod
    def rb_operator(cfg, method, anisotropic, n, variant=None):
        """Columns: R^b for a unit hat-shaped prescribed displacement at each measured edge node and
        component (the penalty right-hand side is linear in the prescribed field)."""
        be = meshfree.backend(method)
        nodes = plate_nodes(cfg)
        edge = edge_node_index(cfg, nodes)
        per_edge = len(edge) // 2
        cols = []
        for e_idx, e in enumerate(EDGES):
            ys = nodes[edge[e_idx * per_edge:(e_idx + 1) * per_edge], 1]
            for j in range(per_edge):
                for c in range(2):
                    value = [hat(ys, j), 0.0] if c == 0 else [0.0, hat(ys, j)]
                    cols.append(be.discretize(model_scene(cfg, anisotropic, {e: value}, variant)).Rb)
        return np.column_stack(cols)

    def _args(self, y, cfg, sigma2, q, formulation="paper"):
        """(y, A, H, Q, R, x0, P0, u) and the keyword arguments of the filter for ``formulation``:

        * "paper": the noisy edge values y_t drive the model as a known input u_t = G y_t (G = B L: R^b of
          the values, held over the frame) and are also the measurements; the process noise is q Q_1 only.
        * "consistent": the same model with the noise model that the data have. The input should be G z_t,
          z_t the true edge values; it is G y_t = G z_t + G v_t, so the transition carries -G v_t besides
          the model's own noise: Q = q Q_1 + G R G^T, and that noise is correlated with the measurement
          noise of the same frame, S = E[w_t v_t^T] = -G R (kalman_filter's S)."""
        A, B, Q1 = self.system
        u = None
        if cfg["filter"]["input"] == "measurements":
            u = (self.G @ y[:-1].T).T
        R = sigma2 * np.eye(y.shape[1])
        x0 = np.zeros(2 * self.n)
        P0 = cfg["filter"]["initial_variance"] * np.eye(2 * self.n)
        Q, extra = q * Q1, {}
        if formulation == "consistent" and u is not None:
            GR = self.G @ R
            Q = Q + GR @ self.G.T
            extra = {"S": -GR}
        elif formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {', '.join(FORMULATIONS)}, got {formulation!r}")
        return (y, A, self.H, 0.5 * (Q + Q.T), R, x0, P0, u), extra

    def log_likelihood(self, y, cfg, sigma2, q, formulation="paper"):
        """Innovation log-likelihood of measurements y under process-noise level q."""
        from meshfree.tracking.kalman import kalman_filter
        args, extra = self._args(y, cfg, sigma2, q, formulation)
        return kalman_filter(*args, **extra, return_loglik=True)[2]

    def calibrate(self, y, cfg, sigma2, formulation="paper", grid=None):
        """Process-noise level q maximising the likelihood of calibration sequences over cfg's grid:
        ``y`` one sequence (frames, m) or several (k, frames, m), whose log-likelihoods are summed."""
        grid = cfg["filter"]["calibration_grid"] if grid is None else grid
        ys = [y] if np.ndim(y) == 2 else list(y)
        ll = [sum(self.log_likelihood(yk, cfg, sigma2, q, formulation) for yk in ys) for q in grid]
        return float(grid[int(np.argmax(ll))]), ll

    def noise_free(self, z):
        """The model driven by the exact edge values z (frames, m) with no filter: displacements at the
        66 nodes (frames, 66, 2), the error of the representation itself."""
        A = self.system.A
        x = np.zeros(2 * self.n)
        states = [x]
        for t in range(len(z) - 1):
            x = A @ x + self.G @ z[t]
            states.append(x)
        return self._to_nodes(np.array(states))

    def _to_nodes(self, X):
        """States (frames, 2 n) -> displacements at the 66 nodes (frames, 66, 2)."""
        return np.stack([self.Phi_nodes @ x[:self.n].reshape(-1, 2) for x in X])

    def filter(self, y, cfg, sigma2, q, formulation="paper"):
        """Filtered nodal displacements (frames, 66, 2) for measurements y (frames, 24): one filter pass."""
        from meshfree.tracking.kalman import kalman_filter
        args, extra = self._args(y, cfg, sigma2, q, formulation)
        return self._to_nodes(kalman_filter(*args, **extra)[0])

    def run(self, y, cfg, sigma2, q, formulation="paper"):
        """Filtered and RTS-smoothed nodal displacements (frames, 66, 2) for measurements y (frames, 24),
        from one forward pass."""
        from meshfree.tracking.kalman import filter_and_smooth
        args, extra = self._args(y, cfg, sigma2, q, formulation)
        xf, _, xs, _, _ = filter_and_smooth(*args, **extra)
        return self._to_nodes(xf), self._to_nodes(xs)
