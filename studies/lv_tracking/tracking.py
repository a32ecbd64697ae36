"""Tracking the myocardium through one image sequence: the elastic body with EFGM and with P1, two baselines.

The body is the phantom itself (the tracked models' nodes: ``phantom.mesh_size``), isotropic, E and nu of
``[snake]``, its base held in the base plane (z only, a penalty of ``snake.base_penalty`` E / h, the same
condition as the truth's: the image plane of the base is known; free, the body drifts along the axis). Its endocardial and
epicardial surfaces feel the normalised 3D GVF of the frame, times ``snake.force_scale``, mapped to the
unknowns by F = int Phi^T t dA over the reference surfaces (the 2D study's Eq. 18-20 in 3D). Frame 1 starts
from the phantom's geometry, every later frame from the previous frame's result (the displacement is
measured from frame 1's geometry throughout: linear kinematics, no re-meshing, as in the paper). The surfaces
within ``snake.base_margin`` of the base plane feel no image force (the cut base is an edge of the image
that is no myocardial boundary); they follow the rest elastically.

A run fails at the first frame where the evolution diverges (NaN, a surface point leaving the image) or the
body folds (det(I + grad u) <= 0 at a cell centroid or one of the 8 Gauss points of a cell); the failed frame
and all later ones are counted as failures and not scored. A frame that stops at ``snake.max_iterations``
steps without converging is scored and counted (``evolution.csv``, README).

Baselines, scored the same way: "static", the frame-1 geometry held still (what no tracking scores), and
"threshold", a model-free surface per frame (the image smoothed by a Gaussian, thresholded at
``baseline.level``, its largest connected component, marching cubes).

Scores per frame against the true endo and epi surfaces (meshfree.imaging.metrics), away from the base
(points within ``score.base_margin`` of the base plane are not scored: the base is cut, not imaged): the
paper's positional error (the distance of each tracked boundary node to the true surface: mean and sd),
and the symmetric mean surface distance and Hausdorff distance of the surfaces.
"""

import time

import numpy as np
from scipy import ndimage

import meshfree
from meshfree.errors import NumericalError
from meshfree.imaging import metrics, snake, volume
from studies.lv_tracking import images
from studies.lv_tracking import truth as truth_module

METHODS = ("efgm", "fem_p1")
BASELINES = ("static", "threshold")


def body_scene(cfg, quick):
    s, ph = cfg["snake"], cfg["phantom"]
    raw = truth_module.phantom_raw(cfg, truth_module.pick(ph, "mesh_size", quick), s["E"], s["E"], s["nu"])
    raw["materials"] = [{"model": "isotropic", "E": s["E"], "nu": s["nu"]}]
    raw["loads"] = []
    raw["constraints"] = [{"boundary": "base", "components": [2], "method": "penalty",
                           "alpha_factor": s["base_penalty"]}]
    raw["discretization"] = {"efgm": {"quadrature": {"order": s["efgm_quadrature_order"]}}}
    return meshfree.Scene.from_dict(raw)


class Body:
    """One method's elastic body: the model, its snake, the surface vertices and the centroids."""

    def __init__(self, cfg, scene, method):
        s = cfg["snake"]
        geo = scene.domain
        self.method, self.geometry = method, geo
        self.model = meshfree.backend(method).discretize(scene)
        pts, w = [], []
        for name in ("endo", "epi"):
            p, wq, _, _ = geo.boundary_quadrature(name, None, s["boundary_order"])
            pts.append(p)
            w.append(wq)
        pts, w = np.concatenate(pts), np.concatenate(w)
        w = np.where(pts[:, 2] < geo.base_z - s["base_margin"], w, 0.0)     # no image force next to the cut base
        self.snake = snake.ElasticSnake(self.model, (pts, w), s["tau"], s["force_scale"],
                                        stiffness=(self.model.K + self.model.Kb).tocsr())
        self.triangles = np.concatenate([geo.facets["endo"], geo.facets["epi"]])
        self.surface_nodes = np.unique(self.triangles)
        self.P_vertices = self.model.interpolation(geo.vertices)
        # the fold check: det(I + grad u) at the centroids and the 8 Gauss points of every cell (the same points
        # for both methods; for EFGM between its quadrature points too), gradient matrices built once
        check, _ = geo.cell_quadrature(2)
        self.check_points = np.vstack([geo.vertices[geo.cells].mean(1), check])
        self.G = [g.tocsr() for g in self.model.gradient(self.check_points)]

    def jacobians(self, U):
        """det(I + grad u) (m,) at the check points."""
        u = U.reshape(-1, 3)
        F = np.eye(3) + np.stack([g @ u for g in self.G], axis=2)
        return (F[:, 0, 0] * (F[:, 1, 1] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 1])
                - F[:, 0, 1] * (F[:, 1, 0] * F[:, 2, 2] - F[:, 1, 2] * F[:, 2, 0])
                + F[:, 0, 2] * (F[:, 1, 0] * F[:, 2, 1] - F[:, 1, 1] * F[:, 2, 0]))

    def vertices(self, U):
        return self.geometry.vertices + self.P_vertices @ U.reshape(-1, 3)


def edge_force(cfg, image, grid, previous=None):
    """(normalised GVF, GVF) (3, nx, ny, nz) of an image: edge map of the smoothed image, steady 3D GVF; its
    CG solves start from ``previous`` (the previous frame's GVF) when given."""
    g = cfg["gvf"]
    f = volume.edge_map(image, grid.spacing, g["edge_sigma"])
    w = volume.gvf(f, grid.spacing, g["mu"], tol=g["tol"], x0=previous)
    return volume.normalize(w), w


def inside_image(grid):
    lo = np.array(grid.origin)
    hi = lo + (np.array(grid.shape) - 1) * np.array(grid.spacing)
    return lambda x: bool(np.all((x >= lo) & (x <= hi)))


def threshold_surface(cfg, image, grid):
    """(vertices, triangles) of the model-free surface, or None when nothing passes the threshold."""
    from skimage import measure
    b = cfg["baseline"]
    sm = ndimage.gaussian_filter(image, [b["smooth_sigma"] / h for h in grid.spacing], mode="nearest")
    mask = sm > b["level"]
    labels, n = ndimage.label(mask)
    if n == 0:
        return None
    sizes = ndimage.sum(mask, labels, index=np.arange(1, n + 1))
    keep = labels == (1 + int(np.argmax(sizes)))
    field = np.where(keep, sm, np.minimum(sm, b["level"] - 1e-6))
    padded = np.pad(field, 1, mode="constant", constant_values=float(field.min()))     # closed surfaces
    verts, faces, _, _ = measure.marching_cubes(padded, b["level"], spacing=grid.spacing)
    return verts + np.array(grid.origin) - np.array(grid.spacing), faces


def score(cfg, vertices, triangles, truth_vertices, truth_triangles, z_max, nodes=None):
    """Scores (dict) of a surface against the truth's. Only points below z_max are scored, each against the
    whole other surface: the area samples (sub-triangles of edge at most score.sample_spacing) of both
    surfaces for the symmetric mean distance and Hausdorff, and ``nodes`` (default: every vertex) for the
    paper's positional error."""
    sp = cfg["score"]["sample_spacing"]
    xa, wa = metrics.surface_samples(vertices, triangles, sp)
    xb, wb = metrics.surface_samples(truth_vertices, truth_triangles, sp)
    ka, kb = xa[:, 2] < z_max, xb[:, 2] < z_max
    idx = np.unique(triangles) if nodes is None else nodes
    idx = idx[vertices[idx, 2] < z_max]
    if not (len(idx) and ka.any() and kb.any()):
        raise NumericalError(f"nothing to score below z = {z_max:g} mm (score.base_margin too large?)")
    d = metrics.point_surface_distance(np.vstack([xa[ka], vertices[idx]]), truth_vertices, truth_triangles)
    d_ab, node_d = d[:int(ka.sum())], d[int(ka.sum()):]
    d_ba = metrics.point_surface_distance(xb[kb], vertices, triangles)
    sa, sb = float(np.dot(wa[ka], d_ab)), float(np.dot(wb[kb], d_ba))
    la, lb = float(wa[ka].sum()), float(wb[kb].sum())
    vox = cfg["image"]["spacing"][0]
    return {"node_error_mean": float(node_d.mean()), "node_error_sd": float(node_d.std()),
            "node_error_voxels": float(node_d.mean()) / vox,
            "msd": (sa + sb) / (la + lb), "hausdorff": float(max(d_ab.max(), d_ba.max(), node_d.max())),
            "msd_voxels": (sa + sb) / (la + lb) / vox, "to_truth": sa / la, "from_truth": sb / lb,
            "n_points": int(len(idx))}


def static_rows(cfg, quick, truth, snrs):
    """The frame-1 shape held still, scored per frame (it does not depend on the noise: one row per SNR and
    frame, seed 0)."""
    geo = body_scene(cfg, quick).domain
    tri = np.concatenate([geo.facets["endo"], geo.facets["epi"]])
    nodes = np.unique(tri)
    z_max = truth.geometry.base_z - cfg["score"]["base_margin"]
    rows = []
    for k in range(truth.frames):
        tv, tt = truth.surface(k)
        sc = score(cfg, geo.vertices, tri, tv, tt, z_max, nodes)
        rows += [{"frame": k + 1, "time_ms": float(truth.times[k]), "snr_db": snr, "seed": 0, "method": "static",
                  "failed": False, **sc} for snr in snrs]
    return rows


def noise_rng(cfg, snr_db, seed):
    """The noise generator of the sequence (snr_db, seed)."""
    return np.random.default_rng([int(cfg["seed"]), int(round(1000 * snr_db)) % 2 ** 32, int(seed)])


def track(cfg, quick, truth, clean, grid, snr_db, seed):
    """Track one noisy sequence (snr_db, seed) with both methods, frame by frame: yields (k, image, bodies,
    states) per frame k (0-based), ``states[method]`` = (displacement U, iterations, converged, None) or
    (None, None, None, reason) at the first failed frame and after it (module docstring), and the
    tracking seconds so far in ``bodies[method].seconds``."""
    rng = noise_rng(cfg, snr_db, seed)
    scene = body_scene(cfg, quick)
    bodies = {m: Body(cfg, scene, m) for m in METHODS}
    s = cfg["snake"]
    within = inside_image(grid)
    U = {m: np.zeros(bodies[m].model.K.shape[0]) for m in METHODS}
    failed = {m: None for m in METHODS}
    for b in bodies.values():
        b.seconds = 0.0
    raw = None
    for k in range(truth.frames):
        image, _ = images.noisy(cfg, clean[k], snr_db, rng)
        w, raw = edge_force(cfg, image, grid, raw)
        states = {}
        for m in METHODS:
            b = bodies[m]
            if failed[m] is not None:
                states[m] = (None, None, None, failed[m])
                continue
            start = time.perf_counter()
            run = b.snake.evolve_in(lambda x: volume.sample(w, x, grid), s["max_iterations"], s["tol"], U[m],
                                    within=within)
            b.seconds += time.perf_counter() - start
            reason = run.failure
            if reason is None:
                det = b.jacobians(run.U)
                if np.min(det) <= 0:
                    reason = (f"folded: det(I + grad u) = {np.min(det):.3g} at {int(np.sum(det <= 0))} of "
                              f"{len(det)} check points")
            if reason is not None:
                failed[m] = reason
                states[m] = (None, None, None, reason)
                continue
            U[m] = run.U
            states[m] = (run.U, run.iterations, run.converged, None)
        yield k, image, bodies, states


def run_sequence(cfg, quick, truth, clean, grid, snr_db, seed, keep=False):
    """Track one noisy sequence (snr_db, seed) with both methods and score both baselines.

    Returns (rows, failures, kept): one row per (frame, method) with the scores, one row per method with the
    failure record (frame 0: no failure), and (when ``keep``) the noisy images and the tracked vertices per
    frame ("efgm_vertices", "fem_p1_vertices": up to the first failed frame) and each body's surface triangles
    ("bodies") for the figures."""
    z_max = truth.geometry.base_z - cfg["score"]["base_margin"]
    failed = {m: None for m in METHODS}
    rows = []
    kept = {"efgm_vertices": [], "fem_p1_vertices": [], "images": []}
    bodies = {}
    for k, image, bodies, states in track(cfg, quick, truth, clean, grid, snr_db, seed):
        tv, tt = truth.surface(k)
        common = {"frame": k + 1, "time_ms": float(truth.times[k]), "snr_db": snr_db, "seed": seed}
        for m in METHODS:
            b = bodies[m]
            U, iterations, converged, reason = states[m]
            if reason is not None:
                if failed[m] is None:
                    failed[m] = {"method": m, "snr_db": snr_db, "seed": seed, "frame": k + 1, "reason": reason}
                rows.append({**common, "method": m, "failed": True})
                continue
            verts = b.vertices(U)
            rows.append({**common, "method": m, "failed": False, "iterations": iterations, "converged": converged,
                         **score(cfg, verts, b.triangles, tv, tt, z_max, b.surface_nodes)})
            if keep:
                kept[f"{m}_vertices"].append(verts)
        surf = threshold_surface(cfg, image, grid)
        if surf is None:
            rows.append({**common, "method": "threshold", "failed": True})
        else:
            rows.append({**common, "method": "threshold", "failed": False, **score(cfg, *surf, tv, tt, z_max)})
        if keep:
            kept["images"].append(image)
    kept["bodies"] = {m: bodies[m].triangles for m in METHODS}
    failures = [{**(failed[m] or {"method": m, "snr_db": snr_db, "seed": seed, "frame": 0, "reason": ""}),
                 "tracking_seconds": bodies[m].seconds} for m in METHODS]
    return rows, failures, (kept if keep else None)
