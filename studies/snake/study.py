"""Elastic annulus snake driven by GVF: EFGM vs linear FEM (no remeshing) vs scikit-image.

For every target shape, noise level and deformation magnitude d, the initial snake is an annulus with
radii (r_in - d, r_out + d) around the initial centre; it must shrink its thickness and, for the
non-circular targets, bend or move to reach the true ring.
"""

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree
from tqdm import tqdm

import meshfree
from meshfree import gvf, images, snake
from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import atomic_write_text, results_dir, save_figure, write_csv, write_json

HERE = Path(__file__).resolve().parent
METHODS = ("efgm", "fem_p1")
N_CONTOUR = 360


def backend(method):
    if method == "efgm":
        return meshfree
    import fem_reference
    return fem_reference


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


def snake_scene(cfg, d):
    im, s = cfg["image"], cfg["snake"]
    return meshfree.Scene.from_dict({
        "name": "snake", "dim": 2, "plane": "stress",
        "geometry": {"kind": "annulus", "center": list(im["center"]),
                     "inner_radius": im["inner_radius"] - d, "outer_radius": im["outer_radius"] + d},
        "materials": [{"model": "isotropic", "E": s["E"], "nu": s["nu"]}],
        "discretization": {"spacing": s["spacing"], "fem": {"mesh": "nodes", "degree": 1}}})


def reference_contours(cfg, d):
    im = cfg["image"]
    c = np.array(im["center"])
    th = np.linspace(0, 2 * np.pi, N_CONTOUR, endpoint=False)
    e = np.column_stack([np.cos(th), np.sin(th)])
    return c + (im["inner_radius"] - d) * e, c + (im["outer_radius"] + d) * e


def ring_mask(shape, inner, outer):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    inside_outer = MplPath(outer).contains_points(pts)
    inside_inner = MplPath(inner).contains_points(pts)
    return (inside_outer & ~inside_inner).reshape(shape)


def dice(a, b):
    return float(2 * np.sum(a & b) / max(np.sum(a) + np.sum(b), 1))


def contour_distances(contour, truth):
    d, _ = cKDTree(truth).query(contour)
    return d


def interior_samples(cfg, d):
    im = cfg["image"]
    c = np.array(im["center"])
    r = np.linspace(im["inner_radius"] - d, im["outer_radius"] + d, 9)[1:-1]
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    R, T = np.meshgrid(r, th)
    return c + np.column_stack([(R * np.cos(T)).ravel(), (R * np.sin(T)).ravel()])


def run_snake(cfg, method, d, fx, fy):
    scene = snake_scene(cfg, d)
    model = backend(method).discretize(scene)
    s = cfg["snake"]
    pts, w = [], []
    for b in ("inner", "outer"):
        p, ww, _, _ = scene.domain.boundary_quadrature(b, s["spacing"], s["boundary_order"])
        pts.append(p)
        w.append(ww)
    body = snake.ElasticSnake(model, (np.concatenate(pts), np.concatenate(w)), s["tau"], s["force_scale"])
    run = body.evolve(fx, fy, s["max_iterations"], s["tol"])
    ref_in, ref_out = reference_contours(cfg, d)
    cin, cout = body.positions(run.U, ref_in), body.positions(run.U, ref_out)
    jac = body.jacobian_determinants(run.U, interior_samples(cfg, d))
    quality = {"worst_element_quality": np.nan, "inverted_elements": np.nan}
    if getattr(model, "degree", None) == 1 and hasattr(model, "cell_dofs"):   # a mesh: linear triangles
        tri = np.asarray(model.cell_dofs)
        q0 = snake.triangle_quality(model.nodes, tri)
        q = snake.triangle_quality(model.nodes + run.U.reshape(-1, 2), tri) * np.sign(q0)
        quality = {"worst_element_quality": float(q.min()), "inverted_elements": int(np.sum(q <= 0))}
    return run, cin, cout, jac, quality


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


def evaluate(cfg, quick):
    im = cfg["image"]
    shape = tuple(im["shape"])
    targets = cfg["targets"]["quick_names" if quick else "names"]
    noises = im["quick_noise_db" if quick else "noise_db"]
    deformations = cfg["sweep"]["quick_deformation" if quick else "deformation"]
    rows, times, keep = [], [], {}
    cases = [(t, n, d) for t in targets for n in noises for d in deformations]
    for ci, (target, noise, d) in enumerate(tqdm(cases, desc="snake", disable=None)):
        clean, tin, tout = target_geometry(cfg, target)
        rng = np.random.default_rng(cfg["seed"] + ci)
        img = clean if noise == "clean" else images.add_noise(clean, float(noise), rng)
        f = gvf.edge_map(img, cfg["gvf"]["edge_sigma"])
        gx, gy = gvf.gvf(f, cfg["gvf"]["mu"])
        mag = np.hypot(gx, gy).max()
        fx, fy = gx / mag, gy / mag
        truth_mask = clean > 0.5
        for method in METHODS:
            start = time.perf_counter()
            run, cin, cout, jac, quality = run_snake(cfg, method, d, fx, fy)
            seconds = time.perf_counter() - start
            failure = run.failure
            inverted = float(np.mean(jac <= 0))
            si = snake.polygon_self_intersects(cin) or snake.polygon_self_intersects(cout) \
                or snake.polygons_cross(cin, cout)
            if failure is None and quality["inverted_elements"] > 0:
                failure = f"{quality['inverted_elements']} inverted elements"
            if failure is None and inverted > 0:
                failure = "inverted region (det(I + grad u) <= 0)"
            if failure is None and si:
                failure = "self-intersecting contour"
            row = {"target": target, "noise_db": noise, "deformation": d, "method": method,
                   "converged": bool(run.converged), "failed": failure is not None, "failure": failure or "",
                   "iterations": run.iterations, "min_jacobian": float(jac.min()), "inverted_fraction": inverted,
                   **quality}
            if failure is None or "inverted" in failure or failure.startswith("self"):
                dist = np.concatenate([contour_distances(cin, tin), contour_distances(cout, tout)])
                row.update(mean_dist=float(dist.mean()), sd_dist=float(dist.std()), max_dist=float(dist.max()),
                           dice=dice(ring_mask(shape, cin, cout), truth_mask) if not si else np.nan)
            rows.append(row)
            times.append({"target": target, "noise_db": noise, "deformation": d, "method": method,
                          "seconds": seconds})
            keep[(target, noise, d, method)] = (cin, cout)
        start = time.perf_counter()
        out = skimage_outer(cfg, img, d)
        dist = contour_distances(out, tout)
        rows.append({"target": target, "noise_db": noise, "deformation": d, "method": "skimage_outer",
                     "converged": True, "failed": False, "failure": "", "iterations": cfg["baseline"]["max_num_iter"],
                     "min_jacobian": np.nan, "inverted_fraction": np.nan, "mean_dist": float(dist.mean()),
                     "sd_dist": float(dist.std()), "max_dist": float(dist.max()), "dice": np.nan})
        times.append({"target": target, "noise_db": noise, "deformation": d, "method": "skimage_outer",
                      "seconds": time.perf_counter() - start})
        keep[(target, noise, d, "image")] = img
    return pd.DataFrame(rows), pd.DataFrame(times), keep


def figure_fig3(cfg, keep, case, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    target, noise, d = case
    img = keep[(target, noise, d, "image")]
    ref_in, ref_out = reference_contours(cfg, d)
    fig, axes = plt.subplots(2, 2, figsize=(8, 8))
    for col, method in enumerate(("fem_p1", "efgm")):
        cin, cout = keep[(target, noise, d, method)]
        for row, (a, b, title) in enumerate(((ref_in, ref_out, "initialisation"), (cin, cout, "result"))):
            ax = axes[row, col]
            ax.imshow(img, cmap="gray")
            for c in (a, b):
                cc = np.vstack([c, c[:1]])
                ax.plot(cc[:, 0], cc[:, 1], color="tab:orange" if method == "efgm" else "tab:red", lw=1.5)
            ax.set_title(f"{'EFGM' if method == 'efgm' else 'linear FEM'}: {title}", fontsize=9)
            ax.axis("off")
    fig.suptitle(f"Fig. 3 analogue: {target} target, {noise} dB, deformation {d:g} px", fontsize=10)
    save_figure(fig, out)


def figure_sweep(df, noise, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    targets = list(dict.fromkeys(df.target))
    fig, axes = plt.subplots(1, len(targets), figsize=(3.2 * len(targets), 3.2), sharey=True, squeeze=False)
    for ax, target in zip(axes[0], targets):
        for method, style in (("efgm", "o-"), ("fem_p1", "s--"), ("skimage_outer", "^:")):
            d = df[(df.target == target) & (df.noise_db.astype(str) == str(noise)) & (df.method == method)]
            ax.plot(d.deformation, d.mean_dist, style, label=method)
            bad = d[d.failed]
            ax.plot(bad.deformation, bad.mean_dist.fillna(0), "x", color="k", ms=9)
        ax.set_title(f"{target} ({noise} dB)", fontsize=9)
        ax.set_xlabel("deformation d (px)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("mean distance to true contour (px)")
    axes[0, 0].legend(fontsize=7)
    save_figure(fig, out)


def write_readme(df, out, quick, noise_ref):
    sub = df[df.noise_db.astype(str) == str(noise_ref)]

    def agg(method):
        d = sub[sub.method == method]
        return float(d.mean_dist.mean()), int(d.failed.sum()), len(d)

    e, f, s = agg("efgm"), agg("fem_p1"), agg("skimage_outer")
    better_error, fewer_failures = e[0] < f[0], e[1] < f[1]
    verdict = ("holds" if better_error and fewer_failures else
               "partly holds" if better_error or fewer_failures else "does not hold")
    lines = [
        "# Annulus snake segmentation (paper Fig. 3) — generated by `python -m studies.snake`"
        + (" --quick" if quick else ""),
        "",
        f"**At {noise_ref} dB, mean contour distance over all targets and deformations: EFGM {e[0]:.3g} px "
        f"({e[1]}/{e[2]} runs failed), linear FEM {f[0]:.3g} px ({f[1]}/{f[2]} failed), scikit-image "
        f"active_contour (outer boundary only) {s[0]:.3g} px.**",
        "",
        "The paper's claim (meshfree handles the large deformation better than linear FEM without remeshing) "
        + f"{verdict} here: EFGM/FEM ratio of mean distances {e[0] / max(f[0], 1e-300):.3g}, failed runs "
        f"{e[1]} vs {f[1]} of {e[2]}. Both bodies use the same nodes, "
        "the same material, the same GVF force and the same evolution (Eq. 19-20); only the shape functions "
        "differ. Element quality is 4 sqrt(3) A / (sum of squared edges) of the deformed triangles (1 = equilateral, "
        "<= 0 = inverted). A run is marked failed when it diverges, when det(I + grad u) <= 0 somewhere inside the body "
        "(an inverted region), or when a contour self-intersects or the two contours cross; its distances are "
        "still reported.",
        "",
        "| target | noise (dB) | d (px) | method | mean | sd | max | Dice | iterations | worst element quality (FEM) | failure |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in df.iterrows():
        lines.append(f"| {r.target} | {r.noise_db} | {r.deformation:g} | {r.method} | {r.mean_dist:.3g} | "
                     f"{r.sd_dist:.3g} | {r.max_dist:.3g} | {r.dice:.3g} | {r.iterations} | {r.worst_element_quality:.3g} | "
                     f"{r.failure} |")
    lines += ["", "Files: `results.csv`, `fig3.png`, `error_vs_deformation.png`, `timings.csv` (wall time per run), "
              "`provenance.json`. Parameters: `config.toml`."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_json([{"study": "snake", "claim": "Meshfree (EFGM) handles the large deformation of an annulus snake better "
                 "than linear FEM without remeshing (Fig. 3)", "paper": "qualitative (figure)",
                 "ours": f"{noise_ref} dB: mean distance EFGM {e[0]:.3g} px ({e[1]}/{e[2]} failed) vs FEM {f[0]:.3g} px "
                         f"({f[1]}/{f[2]} failed)",
                 "verdict": verdict}], out / "claims.json")


TARGETS = ("circle", "shifted", "ellipse", "nonconvex")
# values the kind check of the configuration cannot judge (studies.config.check_rules)
RULES = {"targets.names": TARGETS, "image.blur_sigma": "nonnegative", "gvf.mu": "positive"}


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.snake")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml")
    configuration.check_rules(cfg, RULES)
    out = results_dir("snake", args.quick)
    df, times, keep = evaluate(cfg, args.quick)
    df["noise_db"] = df["noise_db"].astype(str)
    num = df[["mean_dist", "sd_dist", "max_dist"]].to_numpy(dtype=float)
    if not np.all(np.isfinite(num)):
        print("error: a snake run has no distance (diverged without a contour)", file=sys.stderr)
    write_csv(df, out / "results.csv")
    write_csv(times, out / "timings.csv")
    noises = cfg["image"]["quick_noise_db" if args.quick else "noise_db"]
    targets = cfg["targets"]["quick_names" if args.quick else "names"]
    defs = cfg["sweep"]["quick_deformation" if args.quick else "deformation"]
    noise_ref = 5.0 if 5.0 in noises else noises[-1]
    figure_fig3(cfg, keep, (targets[-1], noise_ref, defs[-1]), out / "fig3")
    figure_sweep(df, noise_ref, out / "error_vs_deformation")
    write_json(provenance(seed=cfg["seed"], parameters=cfg, timestamp=False), out / "provenance.json")
    write_readme(df, out, args.quick, noise_ref)
    return 0
