"""Elastic annulus snake driven by GVF: EFGM vs linear FEM (no remeshing) vs scikit-image.

For every target shape, noise level (several noise draws) and deformation magnitude d, the initial snake
is an annulus with radii (r_in - d, r_out + d) around the initial centre; it must shrink its thickness
and, for the non-circular targets, bend or move to reach the true ring. Both bodies use the same nodes,
material, force and evolution (Eq. 19-20); only the shape functions differ.

Every run is scored with symmetric measures (meshfree.imaging.metrics): the mean symmetric boundary
distance and the Hausdorff distance of the inner and outer contours to the true ones, and the Dice
overlap of the ring. A run fails when it diverges, folds (det(I + grad u) <= 0 at a sample point), when a
contour self-intersects or the two cross, or when a contour is degenerate: its area or perimeter off the
truth's by more than a stated fraction, or an inner contour that no longer encloses the hole.

Variants: "gvf" (the paper's force alone) and "pressure" (the same plus a pressure in the hole, a balloon
force on the inner boundary, applied to both methods alike). The diagnosis re-runs the Fig. 3 cell with
one factor changed at a time, to find why the inner contour collapses.
"""

import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

import meshfree
from meshfree.imaging import gvf, images, snake
from meshfree.imaging import metrics as sm
from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import results_dir, write_csv, write_json
from studies.snake import cells as cellstats
from studies.snake import figures, report

HERE = Path(__file__).resolve().parent
METHODS = ("efgm", "fem_p1")
N_CONTOUR = 360
TARGETS = ("circle", "shifted", "ellipse", "nonconvex")
VARIANTS = ("gvf", "pressure")


# ============================================================================ geometry and images
def target_geometry(cfg, target):
    """(image, true inner contour (n, 2), true outer contour (n, 2)) of a clean target."""
    im = cfg["image"]
    c = np.array(im["center"])
    ri, ro = im["inner_radius"], im["outer_radius"]
    shape = tuple(im["shape"])
    t = cfg["targets"]
    if target in ("circle", "shifted"):
        cc = c + (np.array(t["shift"]) if target == "shifted" else 0.0)
        img = images.annulus_image(shape, tuple(cc), ri, ro, im["blur_sigma"])
        inner, outer = images.true_contours(tuple(cc), ri, ro, n_points=1440)
    elif target == "ellipse":
        img = images.annulus_image(shape, tuple(c), ri, ro, im["blur_sigma"], ellipse=tuple(t["ellipse"]))
        inner, outer = images.true_contours(tuple(c), ri, ro, ellipse=tuple(t["ellipse"]), n_points=1440)
    else:                                                  # "nonconvex" (TARGETS, checked on load)
        k, a = t["lobes"], t["amplitude"]
        r_in = lambda th: ri * (1 + a * np.cos(k * th))
        r_out = lambda th: ro * (1 + a * np.cos(k * th))
        img = images.ring_image_from_radius_function(shape, tuple(c), r_in, r_out, im["blur_sigma"])
        th = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
        inner = c + r_in(th)[:, None] * np.column_stack([np.cos(th), np.sin(th)])
        outer = c + r_out(th)[:, None] * np.column_stack([np.cos(th), np.sin(th)])
    return img, inner, outer


def noisy_image(cfg, target, noise, draw):
    """(image, clean image, true inner, true outer). The noise of draw k depends only on the seed, the
    target, the noise level and k: the same image for every deformation, method and variant."""
    clean, tin, tout = target_geometry(cfg, target)
    if noise == "clean":
        return clean, clean, tin, tout
    rng = np.random.default_rng([cfg["seed"], zlib.crc32(f"{target} {float(noise):g} dB".encode()), draw])
    return images.add_noise(clean, float(noise), rng), clean, tin, tout


def force_field(cfg, image, mu=None, normalisation="max"):
    """GVF of the edge map, normalised by its largest magnitude ("max", times snake.force_scale in the
    evolution) or to unit length at every pixel ("unit", a diagnosis)."""
    f = gvf.edge_map(image, cfg["gvf"]["edge_sigma"])
    gx, gy = gvf.gvf(f, cfg["gvf"]["mu"] if mu is None else mu)
    if normalisation == "unit":
        return gvf.normalize(gx, gy)
    mag = np.hypot(gx, gy).max()
    return gx / mag, gy / mag


def initial_radii(cfg, d, inner_radius=None):
    im = cfg["image"]
    return (im["inner_radius"] - d if inner_radius is None else inner_radius), im["outer_radius"] + d


def snake_scene(cfg, d, inner_radius=None, E=None):
    im, s = cfg["image"], cfg["snake"]
    ri, ro = initial_radii(cfg, d, inner_radius)
    return meshfree.Scene.from_dict({
        "name": "snake", "dim": 2, "plane": "stress",
        "geometry": {"kind": "annulus", "center": list(im["center"]), "inner_radius": ri, "outer_radius": ro},
        "materials": [{"model": "isotropic", "E": s["E"] if E is None else E, "nu": s["nu"]}],
        "discretization": {"spacing": s["spacing"], "fem": {"mesh": "nodes", "degree": 1}}})


def reference_contours(cfg, d, inner_radius=None):
    """Initial inner and outer contours (N_CONTOUR, 2) each."""
    c = np.array(cfg["image"]["center"])
    th = np.linspace(0, 2 * np.pi, N_CONTOUR, endpoint=False)
    e = np.column_stack([np.cos(th), np.sin(th)])
    ri, ro = initial_radii(cfg, d, inner_radius)
    return c + ri * e, c + ro * e


def interior_samples(cfg, d, inner_radius=None):
    """Points (840, 2) at 7 radii strictly between the initial boundaries, 120 angles: where the folds were
    checked for EFGM before (FEM was checked at every element); kept to show what that check missed."""
    c = np.array(cfg["image"]["center"])
    r = np.linspace(*initial_radii(cfg, d, inner_radius), 9)[1:-1]
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    R, T = np.meshgrid(r, th)
    return c + np.column_stack([(R * np.cos(T)).ravel(), (R * np.sin(T)).ravel()])


_FOLD_SAMPLES = {}


def fold_samples(cfg, d, inner_radius=None):
    """Points (m, 2) where det(I + grad u) is checked, the same for both methods: the centroids of the
    linear triangles on the body's nodes (so for P1 the check is exactly 'no inverted element')."""
    key = (json.dumps(cfg["image"], sort_keys=True), json.dumps(cfg["snake"], sort_keys=True), d, inner_radius)
    if key not in _FOLD_SAMPLES:
        model = meshfree.backend("fem_p1").discretize(snake_scene(cfg, d, inner_radius))
        _FOLD_SAMPLES[key] = model.nodes[np.asarray(model.cell_dofs)[:, :3]].mean(axis=1)
    return _FOLD_SAMPLES[key]


# ============================================================================ one run
def run_snake(cfg, method, d, fx, fy, pressure=0.0, inner_radius=None, E=None, tau=None, forces_on=None,
              history_every=0):
    """Evolve one body. pressure: hole pressure on the inner boundary (force units of the normalised GVF);
    inner_radius, E, tau: overrides of the initial hole radius, the stiffness and the time step (diagnosis);
    forces_on: None (both boundaries feel the image force) or "inner" / "outer" (only that one).
    history_every = k > 0: run.history holds (iteration, inner contour) every k steps.
    Returns (run, inner contour, outer contour, det(I + grad u) at fold_samples, element quality and
    'folded_inside' (det <= 0 at interior_samples))."""
    if pressure and forces_on is not None:
        raise ValueError("a hole pressure needs the force weights of both boundaries")
    scene = snake_scene(cfg, d, inner_radius, E)
    model = meshfree.backend(method).discretize(scene)
    s = cfg["snake"]
    pts, w, normals, p = [], [], [], []
    for b in ("inner", "outer"):
        q, ww, nn, _ = scene.domain.boundary_quadrature(b, s["spacing"], s["boundary_order"])
        pts.append(q)
        w.append(ww if forces_on in (None, b) else 0.0 * ww)
        normals.append(nn)
        p.append(np.full(len(q), pressure if b == "inner" else 0.0))
    body = snake.ElasticSnake(model, (np.concatenate(pts), np.concatenate(w)), s["tau"] if tau is None else tau,
                              s["force_scale"], pressure=(np.concatenate(normals), np.concatenate(p)) if pressure else None)
    run = body.evolve(fx, fy, s["max_iterations"], s["tol"], history_every=history_every)
    ref_in, ref_out = reference_contours(cfg, d, inner_radius)
    cin, cout = body.positions(run.U, ref_in), body.positions(run.U, ref_out)
    if history_every:                      # the inner contour along the evolution
        Phi = model.interpolation(ref_in)
        run.history = [(it, ref_in + Phi @ U.reshape(-1, 2)) for it, U in run.history]
    jac = body.jacobian_determinants(run.U, fold_samples(cfg, d, inner_radius))
    quality = {"worst_element_quality": np.nan, "inverted_elements": np.nan,
               "folded_inside": bool(np.any(body.jacobian_determinants(run.U, interior_samples(cfg, d, inner_radius)) <= 0))}
    if getattr(model, "degree", None) == 1 and hasattr(model, "cell_dofs"):   # a mesh: linear triangles
        tri = np.asarray(model.cell_dofs)
        q0 = snake.triangle_quality(model.nodes, tri)
        q = snake.triangle_quality(model.nodes + run.U.reshape(-1, 2), tri) * np.sign(q0)
        quality.update(worst_element_quality=float(q.min()), inverted_elements=int(np.sum(q <= 0)))
    return run, cin, cout, jac, quality


# ============================================================================ scores and failures
def ring_mask(shape, inner, outer):
    """(rows, cols) bool: pixel centres inside the outer contour and outside the inner one."""
    return sm.polygon_mask(shape, outer) & ~sm.polygon_mask(shape, inner)


def score_contours(cfg, contours, truths):
    """Symmetric distances of contours {boundary: (n, 2)} to their true contours {boundary: (n', 2)}, each
    matched to its own, and the degenerate-result checks of each. Returns (scores of all the contours
    together {mean_dist, hausdorff, mean_dist_to_truth}, one row per boundary, failure reasons)."""
    spacing, fail = cfg["metrics"]["spacing"], cfg["failure"]
    parts, rows, reasons = [], [], []
    for name, c in contours.items():
        t = truths[name]
        s = sm.contour_distances(c, t, spacing)
        area, perimeter = sm.polygon_area(c) / sm.polygon_area(t), sm.polygon_perimeter(c) / sm.polygon_perimeter(t)
        parts.append(s)
        rows.append({"boundary": name, "mean_dist": s.mean, "hausdorff": s.hausdorff, "mean_dist_to_truth": s.mean_to_truth,
                     "mean_dist_from_truth": s.mean_from_truth, "area_ratio": area, "perimeter_ratio": perimeter})
        if area <= 0:
            reasons.append(f"{name} contour turned inside out")
        elif abs(area - 1) > fail["area_fraction"]:
            reasons.append(f"{name} area {area:.2g} x the truth's")
        if abs(perimeter - 1) > fail["perimeter_fraction"]:
            reasons.append(f"{name} perimeter {perimeter:.2g} x the truth's")
    both = sm.combine(parts)
    return {"mean_dist": both.mean, "hausdorff": both.hausdorff, "mean_dist_to_truth": both.mean_to_truth}, rows, reasons


def score_ring(cfg, cin, cout, tin, tout, truth_mask):
    """Scores of a ring (inner and outer contours, each (n, 2)) against the true one: symmetric distances
    (score_contours), Dice of the ring, and the degenerate-result checks, the hole check included.
    Returns (scores, one row per boundary, failure reasons)."""
    if not (np.all(np.isfinite(cin)) and np.all(np.isfinite(cout))):
        return {}, [], ["no contour (non-finite positions)"]
    scores, rows, reasons = score_contours(cfg, {"inner": cin, "outer": cout}, {"inner": tin, "outer": tout})
    scores["dice"] = sm.dice(ring_mask(truth_mask.shape, cin, cout), truth_mask)
    hole = sm.polygon_centroid(tin)
    encloses = bool(sm.points_in_polygon(hole[None], cin)[0]) and bool(np.all(sm.points_in_polygon(cin, cout)))
    scores["hole_enclosed"] = encloses
    if not encloses:
        reasons.append("inner contour does not enclose the hole")
    return scores, rows, reasons


def contour_fold(cin, cout=None):
    """A failure reason when a contour self-intersects or (with two) the contours cross, else None."""
    if cout is None:
        return "self-intersecting contour" if snake.polygon_self_intersects(cin) else None
    if snake.polygon_self_intersects(cin) or snake.polygon_self_intersects(cout) or snake.polygons_cross(cin, cout):
        return "self-intersecting contour"
    return None


def body_failures(run, cin, cout, jac):
    """Failure reasons of the evolution itself: divergence, folds, crossing contours."""
    reasons = [run.failure] if run.failure is not None else []
    if np.any(jac <= 0):
        reasons.append(f"folded (det(I + grad u) <= 0 at {int(np.sum(jac <= 0))} of {len(jac)} points)")
    if np.all(np.isfinite(cin)) and np.all(np.isfinite(cout)) and contour_fold(cin, cout):
        reasons.append(contour_fold(cin, cout))
    return reasons


def skimage_outer(cfg, image, d):
    """scikit-image active_contour on the outer boundary, initialised on the initial outer circle."""
    from skimage.filters import gaussian
    from skimage.segmentation import active_contour
    b = cfg["baseline"]
    _, init_out = reference_contours(cfg, d)
    init_rc = init_out[:, ::-1]                       # (row, col)
    kwargs = dict(alpha=b["alpha"], beta=b["beta"], gamma=b["gamma"], w_edge=b["w_edge"], w_line=b["w_line"])
    smooth = gaussian(image, b["smooth_sigma"], preserve_range=True)
    try:
        snake_rc = active_contour(smooth, init_rc, max_num_iter=b["max_num_iter"], **kwargs)
    except TypeError:                                  # scikit-image < 0.19 names it max_iterations
        snake_rc = active_contour(smooth, init_rc, max_iterations=b["max_num_iter"], **kwargs)
    return snake_rc[:, ::-1]


# ============================================================================ tasks
def variant_pressure(cfg, variant):
    return cfg["variants"]["pressure"] if variant == "pressure" else 0.0


def image_task(cfg, target, noise, draw, deformations, variants, keep):
    """Every deformation, method and variant on one image (target, noise level, noise draw k), plus the
    scikit-image baseline (outer boundary only). Returns (rows, rows per boundary, timings, kept contours
    {(variant, d, method): (inner, outer)} and the image when ``keep``, a row on the image: the standard
    deviation of its noise and the GVF's weakest pull back to the true inner edge, restoring_force)."""
    img, clean, tin, tout = noisy_image(cfg, target, noise, draw)
    fx, fy = force_field(cfg, img)
    truth_mask = ring_mask(clean.shape, tin, tout)
    label = {"target": target, "noise_db": str(noise), "seed": draw}
    rows, boundaries, times, kept = [], [], [], {}
    for d in deformations:
        for variant in variants:
            for method in METHODS:
                start = time.perf_counter()
                run, cin, cout, jac, quality = run_snake(cfg, method, d, fx, fy, variant_pressure(cfg, variant))
                seconds = time.perf_counter() - start
                scores, brows, degenerate = score_ring(cfg, cin, cout, tin, tout, truth_mask)
                folds = body_failures(run, cin, cout, jac)
                key = {**label, "deformation": d, "variant": variant, "method": method}
                rows.append({**key, "converged": bool(run.converged), "failed": bool(folds + degenerate),
                             "folded": any(r.startswith("folded") for r in folds), "degenerate": bool(degenerate),
                             "failure": "; ".join(folds + degenerate), "iterations": run.iterations, **scores,
                             "min_jacobian": float(jac.min()), "inverted_fraction": float(np.mean(jac <= 0)), **quality})
                boundaries += [{**key, **r} for r in brows]
                times.append({**key, "seconds": seconds})
                if keep:
                    kept[(variant, d, method)] = (cin, cout)
        start = time.perf_counter()
        out = skimage_outer(cfg, img, d)
        scores, brows, degenerate = score_contours(cfg, {"outer": out}, {"outer": tout})
        reasons = ([contour_fold(out)] if contour_fold(out) else []) + degenerate
        key = {**label, "deformation": d, "variant": "gvf", "method": "skimage_outer"}
        rows.append({**key, "converged": True, "failed": bool(reasons), "folded": False, "folded_inside": False,
                     "degenerate": bool(degenerate),
                     "failure": "; ".join(reasons), "iterations": cfg["baseline"]["max_num_iter"], **scores})
        boundaries += [{**key, **r} for r in brows]
        times.append({**key, "seconds": time.perf_counter() - start})
    if keep:
        kept["image"] = img
    image = {**label, "noise_sd": float(np.std(img - clean)), "inner_edge_pull": restoring_force(cfg, fx, fy, tin)}
    return rows, boundaries, times, kept, image


def baseline_rows(cfg, targets, deformations):
    """The initial annulus scored as a result ('no motion'): what a snake that does not move gets."""
    rows = []
    for target in targets:
        clean, tin, tout = target_geometry(cfg, target)
        mask = ring_mask(clean.shape, tin, tout)
        for d in deformations:
            cin, cout = reference_contours(cfg, d)
            scores, brows, reasons = score_ring(cfg, cin, cout, tin, tout, mask)
            rows.append({"target": target, "deformation": d, "baseline": "no motion", **scores,
                         **{f"{r['boundary']}_{k}": r[k] for r in brows for k in ("area_ratio", "perimeter_ratio")},
                         "degenerate": "; ".join(reasons)})
    return rows


# ============================================================================ diagnosis of the collapse
def diagnosis_configs(cfg):
    """(name, factor, keyword overrides of run_snake or force_field) for the Fig. 3 cell: one factor changed
    at a time from the study's set-up."""
    g = cfg["diagnosis"]
    out = [("as in the study", "none", {})]
    out += [(f"time step tau = {t:g}", "step size", {"tau": t}) for t in g["tau"]]
    out += [(f"GVF mu = {m:g} (wider diffusion)", "GVF capture range", {"mu": m}) for m in g["mu"]]
    out += [("GVF of unit length (direction only)", "force normalisation", {"normalisation": "unit"})]
    out += [("image force on the outer boundary only", "which boundary", {"forces_on": "outer"}),
            ("image force on the inner boundary only", "which boundary", {"forces_on": "inner"})]
    out += [(f"stiffness E x {f:g}", "elastic resistance", {"E": cfg["snake"]["E"] * f}) for f in g["E_factor"]]
    out += [(f"initial hole radius {r:g} px", "initialisation", {"inner_radius": r}) for r in g["initial_inner_radius"]]
    out += [(f"hole pressure {p:g}", "pressure (balloon)", {"pressure": p}) for p in g["pressure"]]
    return out


def field_row(cfg, fx, fy, tin, d):
    """The image force where the hole must open: its mean outward radial component on the initial inner and
    outer contours, the net (vector mean) force on the initial inner contour, and the weakest force in the
    middle of the true hole (farther from its edge than half the largest such distance) and how far that
    point lies from the hole's centroid."""
    hole = sm.polygon_centroid(tin)
    ref_in, ref_out = reference_contours(cfg, d)
    c = np.array(cfg["image"]["center"])
    out = {}
    for name, ref in (("inner", ref_in), ("outer", ref_out)):
        f = gvf.sample(fx, fy, ref)
        e = (ref - c) / np.linalg.norm(ref - c, axis=1)[:, None]
        out[f"{name}_outward_force"] = float(np.mean(np.sum(f * e, axis=1)))
    out["inner_net_force"] = float(np.linalg.norm(gvf.sample(fx, fy, ref_in).mean(axis=0)))
    rows, cols = fx.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    pix = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    pix = pix[sm.points_in_polygon(pix, tin)]
    depth = sm.point_contour_distance(pix, tin)
    middle = pix[depth > 0.5 * depth.max()]
    mag = np.linalg.norm(gvf.sample(fx, fy, middle), axis=1)
    k = int(np.argmin(mag))
    out["hole_weakest_force"] = float(mag[k])
    out["hole_weakest_force_offset"] = float(np.linalg.norm(middle[k] - hole))
    return out


def restoring_force(cfg, fx, fy, tin, reach=6.0):
    """The weakest pull back towards the true inner edge from the ring side: for each point of the true inner
    contour, the largest inward component of the force within ``reach`` px outside the edge; the minimum
    over the contour. A hole pressure above it pushes the inner contour past the edge."""
    hole = sm.polygon_centroid(tin)
    t = np.roll(tin, -1, axis=0) - np.roll(tin, 1, axis=0)
    n = np.column_stack([t[:, 1], -t[:, 0]]) / np.linalg.norm(t, axis=1)[:, None]
    n *= np.sign(np.sum(n * (tin - hole), axis=1))[:, None]            # away from the hole, into the ring
    steps = np.arange(0.0, reach + 1e-9, 0.25)
    pull = np.full(len(tin), -np.inf)
    for s in steps:
        pull = np.maximum(pull, -np.sum(gvf.sample(fx, fy, tin + s * n) * n, axis=1))
    return float(pull.min())


def diagnosis_task(cfg, draw, trace):
    """Every diagnosis configuration and method on draw k of the Fig. 3 cell; with ``trace``, the inner
    contour's equivalent radius and centroid offset along the evolution ('as in the study' and the
    variant's pressure)."""
    g = cfg["diagnosis"]
    target, noise, d = g["target"], g["noise_db"], g["deformation"]
    img, clean, tin, tout = noisy_image(cfg, target, noise, draw)
    truth_mask = ring_mask(clean.shape, tin, tout)
    hole = sm.polygon_centroid(tin)
    base = force_field(cfg, img)
    rows, traces = [], []
    field = {"seed": draw, **field_row(cfg, *base, tin, d)}
    for name, factor, kw in diagnosis_configs(cfg):
        field_kw = {k: kw.pop(k) for k in ("mu", "normalisation") if k in kw}
        fx, fy = force_field(cfg, img, **field_kw) if field_kw else base
        traced = trace and (name == "as in the study" or kw.get("pressure") == cfg["variants"]["pressure"])
        for method in METHODS:
            run, cin, cout, jac, quality = run_snake(cfg, method, d, fx, fy, history_every=g["trace_every"] if traced
                                                     else 0, **kw)
            scores, brows, degenerate = score_ring(cfg, cin, cout, tin, tout, truth_mask)
            inner = next(r for r in brows if r["boundary"] == "inner")
            folds = body_failures(run, cin, cout, jac)
            reasons = folds + degenerate
            area = abs(sm.polygon_area(cin))
            rows.append({"configuration": name, "factor": factor, "seed": draw, "method": method,
                         "converged": bool(run.converged), "iterations": run.iterations, "failed": bool(reasons),
                         "folded": any(r.startswith("folded") for r in folds), "degenerate": bool(degenerate),
                         "failure": "; ".join(reasons), **scores,
                         "inner_mean_dist": inner["mean_dist"], "inner_area_ratio": inner["area_ratio"],
                         "inner_equivalent_radius": float(np.sqrt(area / np.pi)),
                         "inner_centroid_offset": float(np.linalg.norm(cin.mean(axis=0) - hole))})
            if traced:
                for it, c in run.history:
                    traces.append({"configuration": name, "method": method, "seed": draw, "iteration": it,
                                   "inner_equivalent_radius": float(np.sqrt(abs(sm.polygon_area(c)) / np.pi)),
                                   "inner_centroid_offset": float(np.linalg.norm(c.mean(axis=0) - hole))})
    return rows, traces, field


# ============================================================================ main
def figure_fig3(cfg, runs, kept, case, variants, out):
    """The Fig. 3 analogue: the initial annulus and each variant's result for both methods, first noise draw,
    each panel captioned with its scores and failure reasons."""
    import textwrap
    target, noise, d = case
    sel = runs[(runs.target == target) & (runs.noise_db == noise) & (runs.seed == 0) & (runs.deformation == d)]

    def caption(r):
        text = f"MSD {r.mean_dist:.3g} px, Hausdorff {r.hausdorff:.3g} px, Dice {r.dice:.3f}"
        if r.get("failed", False):
            text += "\n" + textwrap.fill(textwrap.shorten("FAILED: " + r.failure, 150), 70)
        return text
    clean, tin, tout = target_geometry(cfg, target)
    init = reference_contours(cfg, d)
    start, _, _ = score_ring(cfg, *init, tin, tout, ring_mask(clean.shape, tin, tout))
    rows = [("initialisation", {m: (init, caption(pd.Series({**start, "failed": False}))) for m in METHODS})]
    for v in variants:
        if (v, d, METHODS[0]) in kept:
            rows.append((f"result, {figures.VARIANT_STYLE[v][2]}",
                         {m: (kept[(v, d, m)], caption(sel[(sel.variant == v) & (sel.method == m)].iloc[0]))
                          for m in METHODS}))
    figures.fig3(kept["image"], rows, f"Fig. 3 analogue: {target} target, {noise} dB, deformation {d:g} px "
                 "(first noise draw)", out)


def plain(cfg):
    """The configuration as plain dicts and lists (for the worker processes)."""
    return json.loads(json.dumps(cfg))


def pick(cfg, table, key, quick):
    return cfg[table][f"quick_{key}" if quick else key]


# values the kind check of the configuration cannot judge (studies.config.check_rules)
RULES = {"targets.names": TARGETS, "image.blur_sigma": "nonnegative", "gvf.mu": "positive", "seeds": "count",
         "variants.names": VARIANTS, "variants.pressure": "positive", "failure.*": "positive",
         "metrics.spacing": "positive", "claim.confidence": "fraction", "diagnosis.target": TARGETS,
         "diagnosis.tau": "positive", "diagnosis.mu": "positive", "diagnosis.E_factor": "positive",
         "diagnosis.initial_inner_radius": "positive", "diagnosis.pressure": "positive",
         "diagnosis.trace_every": "count",
         "diagnosis.seeds": "count"}


@configuration.command
def main(argv=None):
    args, cfg = configuration.study_start("python -m studies.snake", HERE / "config.toml", RULES, argv)
    start = time.perf_counter()
    out = results_dir("snake", args.quick)
    q = args.quick
    targets, noises = pick(cfg, "targets", "names", q), pick(cfg, "image", "noise_db", q)
    defs, variants, draws = pick(cfg, "sweep", "deformation", q), pick(cfg, "variants", "names", q), \
        cfg["quick_seeds" if q else "seeds"]
    claim, diag = cfg["claim"], cfg["diagnosis"]
    fig3 = (targets[-1], str(claim["noise_db"]) if claim["noise_db"] in noises else str(noises[-1]), defs[-1])
    c = plain(cfg)
    # the diagnosis first: its tasks (every configuration at the largest deformation) are the longest
    tasks = [(diagnosis_task, (c, k, k == 0))
             for k in range(1 if diag["noise_db"] == "clean" else diag["quick_seeds" if q else "seeds"])]
    n_diag = len(tasks)
    for target in targets:
        for noise in noises:
            vs = [v for v in variants if v == "gvf" or noise in cfg["variants"]["noise_db"]]
            for k in range(1 if noise == "clean" else draws):
                tasks.append((image_task, (c, target, noise, k, defs, vs, (target, str(noise), k) == fig3[:2] + (0,))))
    results = configuration.run_in_pool(tasks, args.jobs, "snake")
    diag_res, image_res = results[:n_diag], results[n_diag:]
    runs = pd.DataFrame([r for res in image_res for r in res[0]])
    boundaries = pd.DataFrame([r for res in image_res for r in res[1]])
    times = pd.DataFrame([r for res in image_res for r in res[2]])
    kept = next(res[3] for res in image_res if res[3])
    image_rows = pd.DataFrame([res[4] for res in image_res])
    diagnosis = pd.DataFrame([r for res in diag_res for r in res[0]])
    traces = pd.DataFrame([r for res in diag_res for r in res[1]])
    field = pd.DataFrame([res[2] for res in diag_res])
    baselines = pd.DataFrame(baseline_rows(cfg, targets, defs))
    body = runs[runs.method.isin(METHODS)]
    if not np.all(np.isfinite(body[["mean_dist", "hausdorff", "dice"]].to_numpy(dtype=float))):
        print("error: a snake run has no score (diverged without a contour)", file=sys.stderr)
        return 1
    cells = cellstats.cell_table(runs, claim["confidence"])
    paired = cellstats.paired_table(runs, claim["confidence"])
    verdicts = {v: cellstats.verdict(paired, runs, claim, v) for v in variants}
    write_csv(runs, out / "results.csv")
    write_csv(boundaries, out / "boundaries.csv")
    write_csv(image_rows, out / "images.csv")
    write_csv(cells, out / "cells.csv")
    write_csv(paired, out / "paired.csv")
    write_csv(baselines, out / "baselines.csv")
    write_csv(diagnosis, out / "diagnosis.csv")
    write_csv(traces, out / "diagnosis_trace.csv")
    write_csv(field, out / "diagnosis_field.csv")
    write_csv(times, out / "timings.csv")
    figure_fig3(cfg, runs, kept, fig3, variants, out / "fig3")
    figures.sweep(cells, paired, baselines, fig3[1], out / "error_vs_deformation")
    _, dtin, _ = target_geometry(cfg, diag["target"])
    figures.collapse(traces, diagnosis, float(np.sqrt(sm.polygon_area(dtin) / np.pi)),
                     f"Inner contour at the Fig. 3 cell ({diag['target']}, {diag['noise_db']} dB, d = "
                     f"{diag['deformation']:g} px): one factor changed at a time", out / "collapse")
    write_json(provenance(seed=cfg["seed"], parameters=cfg, timestamp=False), out / "provenance.json")
    report.write(out, cfg, q, runs, cells, paired, baselines, diagnosis, traces, field, image_rows, verdicts, fig3)
    write_json({"seconds": time.perf_counter() - start}, out / "runtime.json")
    return 0
