"""Fibre fitting: EFGM (with and without visibility) vs linear triangles over the same nodes, and vs
linear triangles given the same material information as EFGM with visibility.

Nodes on an nx x ny grid carry the true fibre angle of their material; each method maps the nodal
doubled-angle vectors to a dense grid through its interpolation matrix (``Model.interpolation`` of
the backend, the same call the solvers use) and the axial angular error to the truth is measured over
the whole plate and within a band around the interface. Methods:

* ``efgm``: MLS shape functions with visibility (nodes and evaluation points labelled by the interface;
  a point uses only the nodes of its own material);
* ``efgm_no_visibility``: the same without the labels;
* ``fem_p1``: P1 over a triangulation of all the nodes (the FEM backend's), no material information;
* ``fem_p1_per_material``: P1 with the same information as ``efgm``: one triangulation per material of
  that material's nodes, each point interpolated (outside that mesh: linearly extrapolated from the
  nearest triangle) on the mesh of its own material.

The claims are graded by :mod:`studies.verdicts` on the fields where the comparison can fail (``[claim]``
fields): on a piecewise-constant field both ``efgm`` and ``fem_p1_per_material`` are exact by
construction.
"""

import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

import meshfree
from meshfree import fibers
from meshfree.scene.expressions import Expression
from meshfree.provenance import provenance
from studies import config as configuration
from studies import verdicts
from studies.output import results_dir, save_figure, write_csv, write_json, atomic_write_text

HERE = Path(__file__).resolve().parent
METHODS = ("efgm", "efgm_no_visibility", "fem_p1", "fem_p1_per_material")


RULES = {"domain.size": "positive", "sweep.node_grids": ["nonempty", "count"], "evaluation.grid": "count",
         "evaluation.band": "positive", "representation.names": ["nonempty", ("doubled", "raw")],
         "efgm.dilation": "positive", "efgm.basis": ("linear", "quadratic"), "claim.tie_margin": "nonnegative",
         "claim.fields": "nonempty"}


def load_config(path=HERE / "config.toml"):
    cfg = configuration.load(path, HERE / "config.toml", optional=("seed", "interfaces.**", "fields.**"))
    configuration.check_rules(cfg, RULES)
    for key in ("node_grids", "quick_node_grids"):
        if key in cfg["sweep"] and not cfg["sweep"][key]:
            raise configuration.ConfigError(f"{cfg.source}: key sweep.{key} must not be empty")
        for i, grid in enumerate(cfg["sweep"].get(key, [])):
            if len(grid) != 2 or min(grid) < 2:
                raise configuration.ConfigError(f"{cfg.source}: key sweep.{key}[{i}] must be [nx, ny] with at least "
                                                f"2 nodes each, got {grid!r}")
    for key in ("grid", "quick_grid"):
        if key in cfg["evaluation"] and (len(cfg["evaluation"][key]) != 2 or min(cfg["evaluation"][key]) < 2):
            raise configuration.ConfigError(f"{cfg.source}: key evaluation.{key} must be [nx, ny] with at least 2 "
                                            f"points each, got {cfg['evaluation'][key]!r}")
    if "doubled" not in cfg["representation"]["names"]:
        raise configuration.ConfigError(f"{cfg.source}: key representation.names must hold 'doubled' (the claims "
                                        "are judged on the doubled-angle fit)")
    for i, field in enumerate(cfg["claim"]["fields"]):
        if field not in cfg["fields"]:
            raise configuration.ConfigError(f"{cfg.source}: key claim.fields[{i}]: {field!r} is not a field of "
                                            f"[fields] ({', '.join(sorted(cfg['fields']))})")
    for where, table in [("interfaces", cfg["interfaces"])] + [(f"fields.{k}", v) for k, v in cfg["fields"].items()]:
        for key, text in table.items():
            try:
                Expression(text)                            # parsed and checked; evaluated later
            except meshfree.SceneError as exc:
                raise configuration.ConfigError(f"{cfg.source}: key {where}.{key}: {exc.message}") from None
    return cfg


def fem_scene(cfg, nodes):
    """The plate with the given nodes, for the FEM backend's triangulation of exactly those nodes."""
    Lx, Ly = cfg["domain"]["size"]
    return meshfree.Scene.from_dict({
        "name": "fiber_fitting", "dim": 2,
        "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [Lx, Ly]},
        "materials": [{"model": "isotropic", "E": 1.0, "nu": 0.3}],
        "discretization": {"spacing": Lx / (len(np.unique(nodes[:, 0])) - 1), "nodes": nodes.tolist(),
                           "fem": {"mesh": "nodes", "degree": 1}}})


def material_label(cfg, interface, points):
    """0 left of the interface curve x = g(y) (inclusive), 1 right of it."""
    g = Expression(cfg["interfaces"][interface])(points)
    return (points[:, 0] > g).astype(int)


def true_angles(cfg, interface, field, points):
    f = cfg["fields"][field]
    left = Expression(f["left"])(points)
    right = Expression(f["right"])(points)
    return np.where(material_label(cfg, interface, points) == 0, left, right)


def node_grid(cfg, nx, ny):
    Lx, Ly = cfg["domain"]["size"]
    x, y = np.meshgrid(np.linspace(0, Lx, nx), np.linspace(0, Ly, ny), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel()])


def eval_grid(cfg, quick):
    Lx, Ly = cfg["domain"]["size"]
    nx, ny = cfg["evaluation"]["quick_grid" if quick else "grid"]
    x = (np.arange(nx) + 0.5) * Lx / nx
    y = (np.arange(ny) + 0.5) * Ly / ny
    X, Y = np.meshgrid(x, y, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


def per_material_p1(nodes, node_labels, points, point_labels):
    """P1 interpolation matrix (m, n_nodes), sparse, with one triangulation per material: the Delaunay
    triangulation of that material's nodes, on which the points of that material are interpolated; a point
    outside its material's triangulation is extrapolated linearly from the triangle it lies least outside
    of (largest smallest barycentric coordinate). Every material needs three nodes not on one line."""
    import scipy.sparse as sp
    from scipy.spatial import Delaunay
    rows, cols, vals = [], [], []
    for k in np.unique(point_labels):
        idx = np.nonzero(node_labels == k)[0]
        at = np.nonzero(point_labels == k)[0]
        if len(idx) < 3:
            raise ValueError(f"material {k} has {len(idx)} nodes; a triangulation needs 3")
        tri = Delaunay(nodes[idx])
        x = points[at]
        simplex = tri.find_simplex(x)
        outside = np.nonzero(simplex < 0)[0]
        if len(outside):                     # barycentric coordinates in every triangle: the least-outside one
            T = tri.transform                                               # (n_simplices, 3, 2)
            d = x[outside, None, :] - T[None, :, 2, :]                      # (n_out, n_simplices, 2)
            b = np.einsum("sij,psj->psi", T[:, :2, :], d)
            bary = np.concatenate([b, 1.0 - b.sum(2, keepdims=True)], 2)    # (n_out, n_simplices, 3)
            simplex[outside] = np.argmax(bary.min(2), axis=1)
        T = tri.transform[simplex]                                          # (n_points, 3, 2)
        b = np.einsum("pij,pj->pi", T[:, :2, :], x - T[:, 2, :])
        bary = np.column_stack([b, 1.0 - b.sum(1)])                         # (n_points, 3)
        rows.append(np.repeat(at, 3))
        cols.append(idx[tri.simplices[simplex]].ravel())
        vals.append(bary.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(points), len(nodes)))


def interpolation(method, cfg, interface, nodes, points):
    """(Phi (m, n_model_nodes), model_nodes) for a method: the FEM backend's P1 interpolation over a
    triangulation of exactly these nodes, P1 per material (:func:`per_material_p1`), or EFGM (MLS) shape
    functions with or without visibility."""
    if method == "fem_p1":
        import fem_reference
        model = fem_reference.discretize(fem_scene(cfg, nodes))
        return model.interpolation(points), np.asarray(model.nodes)
    if method == "fem_p1_per_material":
        return per_material_p1(nodes, material_label(cfg, interface, nodes), points,
                               material_label(cfg, interface, points)), nodes
    labels = {}
    if method == "efgm":
        labels = {"node_labels": material_label(cfg, interface, nodes),
                  "point_labels": material_label(cfg, interface, points)}
    Phi = fibers.efgm_fibre_interpolation(nodes, points, dilation=cfg["efgm"]["dilation"],
                                          basis=cfg["efgm"]["basis"], **labels)
    return Phi, nodes


def fit(Phi, nodal_angles, representation):
    if representation == "doubled":
        return fibers.fit_orientations(Phi, nodal_angles)
    return Phi @ nodal_angles


def run_case(cfg, interface, field, method, representation, nx, ny, points, truth):
    nodes = node_grid(cfg, nx, ny)
    Phi, model_nodes = interpolation(method, cfg, interface, nodes, points)
    fitted = fit(Phi, true_angles(cfg, interface, field, model_nodes), representation)
    err = fibers.axial_difference(fitted, truth)
    undetermined = ~np.isfinite(err)
    err = np.where(undetermined, 90.0, err)      # a vanishing doubled-angle vector: no orientation at all
    return fitted, err, undetermined


def summarise(err, mask):
    e = err[mask]
    return {"mean_deg": float(np.mean(e)), "sd_deg": float(np.std(e)), "max_deg": float(np.max(e))}


def figure_fig2(cfg, interface, points, shape, fits, truth, nodes, node_angles, out, representation):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import Delaunay
    Lx, Ly = cfg["domain"]["size"]
    ys = np.linspace(0, Ly, 100)
    xs = Expression(cfg["interfaces"][interface])(np.column_stack([np.zeros_like(ys), ys]))
    stride = max(1, shape[0] // 20)
    X = points[:, 0].reshape(shape)[::stride, ::stride]
    Y = points[:, 1].reshape(shape)[::stride, ::stride]

    def fibres(ax, angles, color):
        a = np.deg2rad(angles.reshape(shape)[::stride, ::stride])
        ax.quiver(X, Y, np.cos(a), np.sin(a), color=color, pivot="middle", headwidth=0, headlength=0,
                  headaxislength=0, scale=30, width=0.004)

    fig, axes = plt.subplots(2, 3, figsize=(15, 5.6))
    n = len(nodes)
    labels = material_label(cfg, interface, nodes)
    panels = [("ground truth (interface in blue)", truth, None),
              (f"{n} nodes with their fibres", None, None),
              (f"EFGM (visibility), {n} nodes", fits["efgm"], None),
              (f"linear FEM over the same {n} nodes", fits["fem_p1"], [np.arange(n)]),
              (f"linear FEM per material, same {n} nodes", fits["fem_p1_per_material"],
               [np.nonzero(labels == k)[0] for k in np.unique(labels)]),
              (f"EFGM without visibility, {n} nodes", fits["efgm_no_visibility"], None)]
    for ax, (title, ang, meshes) in zip(axes.ravel(), panels):
        ax.set_xlim(0, Lx)
        ax.set_ylim(0, Ly)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.plot(xs, ys, color="tab:blue", lw=1.5)
        if ang is not None:
            fibres(ax, ang, "k")
        else:
            a = np.deg2rad(node_angles)
            ax.quiver(nodes[:, 0], nodes[:, 1], np.cos(a), np.sin(a), color="c", pivot="middle", headwidth=0,
                      headlength=0, headaxislength=0, scale=8, width=0.01)
        ax.plot(nodes[:, 0], nodes[:, 1], "o", color="gold", mec="k", ms=6)
        for idx in meshes or []:
            tri = Delaunay(nodes[idx])
            ax.triplot(nodes[idx, 0], nodes[idx, 1], tri.simplices, color="r", lw=0.8)
    fig.suptitle(f"Fig. 2 analogue: {interface} interface, fits of the {representation} angle", fontsize=10)
    save_figure(fig, out)


def figure_sweep(df, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    combos = sorted({(i, f) for i, f in zip(df.interface, df.field)})
    fig, axes = plt.subplots(1, len(combos), figsize=(4 * len(combos), 3.8), sharey=True, squeeze=False)
    for ax, (interface, field) in zip(axes[0], combos):
        for method, style in zip(METHODS, ("o-", "s--", "^-", "D:")):
            for zone, alpha in (("all", 1.0), ("band", 0.5)):
                d = df[(df.interface == interface) & (df.field == field) & (df.method == method)
                       & (df.zone == zone) & (df.representation == "doubled")]
                ax.loglog(d.n_nodes, d.mean_deg.clip(lower=1e-3), style, alpha=alpha,
                          label=f"{method} ({zone})")
        ax.set_title(f"{interface} interface, {field} field", fontsize=9)
        ax.set_xlabel("nodes")
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel("mean axial angle error (deg), floor 1e-3")
    axes[0, -1].legend(fontsize=7)
    save_figure(fig, out)


def claim_cases(df, cfg, baseline):
    """One row per (interface, claim field, node count): mean axial error (doubled angle, whole plate) of
    EFGM with visibility and of ``baseline``, their ratio and the outcome for EFGM (studies.verdicts)."""
    d = df[(df.zone == "all") & (df.representation == "doubled") & df.field.isin(list(cfg["claim"]["fields"]))]
    e = d[d.method == "efgm"].set_index(["interface", "field", "n_nodes"]).mean_deg
    f = d[d.method == baseline].set_index(["interface", "field", "n_nodes"]).mean_deg
    rows = []
    for key in sorted(e.index):
        ratio = e[key] / f[key] if f[key] > 0 else (math.inf if e[key] > 0 else 1.0)
        rows.append({"interface": key[0], "field": key[1], "n_nodes": key[2], "baseline": baseline,
                     "efgm_deg": e[key], "baseline_deg": f[key], "ratio": ratio,
                     "outcome": verdicts.outcome(ratio, float(cfg["claim"]["tie_margin"]))})
    return pd.DataFrame(rows)


def write_readme(df, out, quick, cfg):
    def val(method, n, interface="straight", field="constant", rep="doubled", zone="all", col="mean_deg"):
        d = df[(df.interface == interface) & (df.field == field) & (df.method == method) & (df.n_nodes == n)
               & (df.zone == zone) & (df.representation == rep)]
        return float(d[col].iloc[0])
    n8 = int(df.n_nodes.min())
    fields = list(cfg["claim"]["fields"])
    excluded = sorted(set(cfg["fields"]) - set(fields))
    same_info = claim_cases(df, cfg, "fem_p1_per_material")
    same_nodes = claim_cases(df, cfg, "fem_p1")
    g_info, t_info = verdicts.summary(same_info.outcome)
    g_nodes, t_nodes = verdicts.summary(same_nodes.outcome)
    exact = {(i, f): max(val("efgm", n, i, f) for n in sorted(set(df.n_nodes))) for i in cfg["interfaces"]
             for f in excluded}
    exact_pm = {(i, f): max(val("fem_p1_per_material", n, i, f) for n in sorted(set(df.n_nodes)))
                for i in cfg["interfaces"] for f in excluded}

    def span(t):
        r = t.ratio[np.isfinite(t.ratio)]
        return f"{r.min():.3g} to {r.max():.3g}" if len(r) else "n/a"
    lead = (f"Rules, fixed before the numbers: a case is an interface and a node count on the fields where the "
            f"comparison can fail ({', '.join(fields)}; the piecewise-constant field is exact for EFGM with visibility "
            f"and for P1 per material by construction); the error is the mean axial angle error of the doubled-angle "
            f"fit; EFGM wins, loses or ties a case (error ratio within {100 * cfg['claim']['tie_margin']:g} %); ties "
            "are left out and the share of wins grades the claim (`studies/verdicts.py`: holds >= 80 %, mostly holds "
            "60-80 %, mixed, mostly does not hold 20-40 %, does not hold <= 20 %). **EFGM (visibility) against P1 "
            f"given the same material information: {g_info} ({t_info}; error ratio EFGM / P1 {span(same_info)}). "
            f"Against P1 over the same nodes without it (the paper's comparison): {g_nodes} ({t_nodes}; error ratio "
            f"{span(same_nodes)}).**")
    lines = [
        "# Fibre fitting (paper Fig. 2) — generated by `python -m studies.fiber_fitting`" + (" --quick" if quick else ""),
        "",
        lead,
        "",
        "| interface | field | nodes | EFGM (deg) | P1 per material | ratio | outcome | P1 same nodes | ratio | outcome |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (_, a), (_, b) in zip(same_info.iterrows(), same_nodes.iterrows()):
        lines.append(f"| {a.interface} | {a.field} | {a.n_nodes} | {a.efgm_deg:.3g} | {a.baseline_deg:.3g} | "
                     f"{a.ratio:.3g} | {a.outcome} | {b.baseline_deg:.3g} | {b.ratio:.3g} | {b.outcome} |")
    lines += [
        "",
        "## Rules (fixed before the numbers)", "",
        "- Error: mean axial angle error (deg) of the doubled-angle fit over the whole plate; the raw-angle fit is "
        "an ablation and in no claim.",
        f"- A case is an (interface, field, node count) on the fields where the comparison can fail: "
        f"{', '.join(fields)}. Left out: {', '.join(excluded) or 'none'} — piecewise constant, which EFGM with "
        "visibility and P1 per material both reproduce exactly by construction (their largest errors there: "
        + ", ".join(f"{i} EFGM {exact[(i, f)]:.2g}, P1 per material {exact_pm[(i, f)]:.2g} deg" for i, f in exact)
        + ").",
        f"- EFGM wins a case when its error is below the baseline's / (1 + {cfg['claim']['tie_margin']:g}), loses "
        f"above (1 + {cfg['claim']['tie_margin']:g}) x, ties in between.",
        f"- {verdicts.RULE_TEXT}",
        "- Baselines: `fem_p1_per_material` gets the material information EFGM with visibility gets (the nodes' and "
        "the points' materials, from the same interface): a P1 mesh per material of that material's nodes, each "
        "point interpolated on its own material's mesh (linearly extrapolated from the nearest triangle outside "
        "it). `fem_p1` is P1 over one triangulation of all the nodes, without material information (the paper's "
        "comparison).",
        "",
        "## Verdicts", "",
        f"- EFGM (visibility) against P1 with the same material information: **{g_info}** ({t_info}; error "
        f"ratio EFGM / P1 {span(same_info)}).",
        f"- EFGM (visibility) against P1 over the same nodes without material information (the paper's "
        f"comparison): **{g_nodes}** ({t_nodes}; error ratio {span(same_nodes)}).",
        f"- At the paper's {n8} nodes: straight interface, smooth field EFGM {val('efgm', n8, 'straight', 'smooth'):.3g} "
        f"deg, P1 per material {val('fem_p1_per_material', n8, 'straight', 'smooth'):.3g}, P1 same nodes "
        f"{val('fem_p1', n8, 'straight', 'smooth'):.3g}; curved interface EFGM {val('efgm', n8, 'curved', 'smooth'):.3g}, "
        f"P1 per material {val('fem_p1_per_material', n8, 'curved', 'smooth'):.3g}, P1 same nodes "
        f"{val('fem_p1', n8, 'curved', 'smooth'):.3g}. The paper's -45/+45 field: EFGM {val('efgm', n8):.3g}, P1 per "
        f"material {val('fem_p1_per_material', n8):.3g}, P1 same nodes {val('fem_p1', n8):.3g}, EFGM without "
        f"visibility {val('efgm_no_visibility', n8):.3g} deg.",
        "",
        "The advantage over the same-nodes P1 comes from the material information (visibility: a point uses only "
        "nodes of its own material), not from the MLS approximation itself: without visibility EFGM blends the two "
        "materials like P1 does, and P1 given the same information closes most of the gap.",
        "",
        "Angles are axial; they are fitted through the doubled-angle vector (cos 2t, sin 2t). For the paper's "
        "orthogonal fibres (-45/+45) the doubled vectors are antiparallel, so any blend flips between the two "
        "angles: errors are 0 or 90 deg, and the mean error is 90 deg times the fraction of the plate that flips "
        "(a vanishing vector, i.e. no orientation, also counts 90 deg). On the paper's symmetric grid the flip "
        "falls exactly on the straight interface, so P1 over the same nodes looks nearly perfect with the doubled "
        "angle and poor with the raw angle: much of the deviation in the paper's Fig. 2 is a property of the angle "
        "representation.",
        "",
        "All cases:",
        "",
        "| interface | field | representation | method | nodes | mean (deg) | sd | max | band mean |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (interface, field, rep, method, n), d in df.groupby(["interface", "field", "representation", "method",
                                                            "n_nodes"], sort=True):
        a = d[d.zone == "all"].iloc[0]
        b = d[d.zone == "band"].iloc[0]
        lines.append(f"| {interface} | {field} | {rep} | {method} | {n} | {a.mean_deg:.3g} | {a.sd_deg:.3g} | "
                     f"{a.max_deg:.3g} | {b.mean_deg:.3g} |")
    lines += ["", "Figures: `fig2.png` (Fig. 2 analogue, raw angle as in the paper's figure), `fig2_curved.png` "
              "(curved interface, smooth field, doubled angle), `error_vs_nodes.png`. Tables: `errors.csv`, "
              "`claim_cases.csv`. Parameters: `config.toml` (copied in `provenance.json`)."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_csv(pd.concat([same_info, same_nodes], ignore_index=True), out / "claim_cases.csv")
    write_json([{"study": "fiber_fitting", "claim": "With a few nodes, meshfree (EFGM with visibility) fits a two-material "
                 "fibre field better than linear FEM given the same material information (P1 per material)",
                 "paper": "qualitative (Fig. 2; the paper's FEM had no material information)",
                 "ours": f"EFGM better in {t_info} ({', '.join(fields)} field, {len(cfg['interfaces'])} interfaces x "
                         f"{len(set(df.n_nodes))} node counts); error ratio EFGM / P1 {span(same_info)}",
                 "verdict": g_info},
                {"study": "fiber_fitting", "claim": "With 8 nodes, meshfree (EFGM) fits a two-material fibre field much "
                 "better than linear FEM over the same nodes (Fig. 2)", "paper": "qualitative (figure)",
                 "ours": f"EFGM better in {t_nodes} ({', '.join(fields)} field); error ratio EFGM / P1 "
                         f"{span(same_nodes)}; the advantage is the material information (visibility), see the first "
                         "row", "verdict": g_nodes}], out / "claims.json")


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.fiber_fitting")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    out = results_dir("fiber_fitting", args.quick)
    points = eval_grid(cfg, args.quick)
    shape = tuple(cfg["evaluation"]["quick_grid" if args.quick else "grid"])
    grids = cfg["sweep"]["quick_node_grids" if args.quick else "node_grids"]
    rows, timings, fig_fits = [], {}, {}
    cases = [(i, f, r, m, g) for i in cfg["interfaces"] for f in sorted(cfg["fields"])
             for r in cfg["representation"]["names"] for g in grids for m in METHODS]
    for interface, field, rep, method, (nx, ny) in tqdm(cases, desc="fiber_fitting", disable=None):
        xi = Expression(cfg["interfaces"][interface])(points)
        band = np.abs(points[:, 0] - xi) <= cfg["evaluation"]["band"]
        truth = true_angles(cfg, interface, field, points)
        start = time.perf_counter()
        fitted, err, undetermined = run_case(cfg, interface, field, method, rep, nx, ny, points, truth)
        timings[f"{interface}/{field}/{rep}/{method}/{nx}x{ny}"] = time.perf_counter() - start
        for zone, mask in (("all", np.ones(len(points), bool)), ("band", band)):
            rows.append({"interface": interface, "field": field, "representation": rep, "method": method,
                         "n_nodes": nx * ny, "zone": zone, **summarise(err, mask),
                         "undetermined_fraction": float(np.mean(undetermined[mask]))})
        if (interface, field, rep) in (("straight", "constant", "raw"), ("curved", "smooth", "doubled")) \
                and (nx, ny) == tuple(grids[0]):
            fig_fits[(interface, field, rep, method)] = fitted
    df = pd.DataFrame(rows)
    if not np.all(np.isfinite(df[["mean_deg", "sd_deg", "max_deg"]].to_numpy())):
        print("error: non-finite error statistics", file=sys.stderr)
        return 1
    write_csv(df, out / "errors.csv")
    nodes8 = node_grid(cfg, *grids[0])
    for (interface, field, rep), name in ((("straight", "constant", "raw"), "fig2"),
                                          (("curved", "smooth", "doubled"), "fig2_curved")):
        fits = {m: fig_fits[(interface, field, rep, m)] for m in METHODS}
        figure_fig2(cfg, interface, points, shape, fits, true_angles(cfg, interface, field, points), nodes8,
                    true_angles(cfg, interface, field, nodes8), out / name, rep)
    figure_sweep(df, out / "error_vs_nodes")
    write_json(provenance(seed=cfg.get("seed"), parameters=cfg, timestamp=False), out / "provenance.json")
    write_json({"seconds": timings}, out / "timings.json")
    write_readme(df, out, args.quick, cfg)
    return 0
