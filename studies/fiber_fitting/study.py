"""Fibre fitting: EFGM (with and without visibility) vs linear triangles over the same nodes.

Nodes on an nx x ny grid carry the true fibre angle of their material; each method maps the nodal
doubled-angle vectors to a dense grid through its interpolation matrix (``Model.interpolation`` of
the backend, the same call the solvers use) and the axial angular error to the truth is measured over
the whole plate and within a band around the interface.
"""

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

import meshfree
from meshfree import fibers
from meshfree.expressions import Expression
from meshfree.provenance import provenance
from studies.output import results_dir, save_figure, write_csv, write_json, atomic_write_text

HERE = Path(__file__).resolve().parent
METHODS = ("efgm", "efgm_no_visibility", "fem_p1")


def load_config(path=HERE / "config.toml"):
    return tomllib.loads(Path(path).read_text())


def fitting_scene(cfg, nodes, visibility):
    """A scene with the plate, the two materials split at the interface and the given nodes."""
    Lx, Ly = cfg["domain"]["size"]
    xi = cfg["domain"]["interface_x"]
    return meshfree.Scene.from_dict({
        "name": "fiber_fitting", "dim": 2,
        "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [Lx, Ly]},
        "regions": [{"name": "left", "box": [[0.0, xi], [0.0, Ly]]}],
        "materials": [{"region": "left", "model": "isotropic", "E": 1.0, "nu": 0.3},
                      {"model": "isotropic", "E": 1.0, "nu": 0.3}],
        "discretization": {"spacing": Lx / (len(np.unique(nodes[:, 0])) - 1), "nodes": nodes.tolist(),
                           "efgm": {"visibility": visibility, "dilation": cfg["efgm"]["dilation"],
                                    "basis": cfg["efgm"]["basis"], "max_growth_steps": 40},
                           "fem": {"mesh": "nodes"}}})


def true_angles(cfg, field, points):
    xi = cfg["domain"]["interface_x"]
    f = cfg["fields"][field]
    left = Expression(f["left"])(points)
    right = Expression(f["right"])(points)
    return np.where(points[:, 0] <= xi, left, right)


def node_grid(cfg, nx, ny):
    Lx, Ly = cfg["domain"]["size"]
    x, y = np.meshgrid(np.linspace(0, Lx, nx), np.linspace(0, Ly, ny), indexing="ij")
    nodes = np.column_stack([x.ravel(), y.ravel()])
    # keep nodes off the interface so every node has one material (the paper's set-up)
    xi = cfg["domain"]["interface_x"]
    on = np.abs(nodes[:, 0] - xi) < 1e-12
    nodes[on, 0] -= 1e-3 * Lx / (nx - 1)
    return nodes


def eval_grid(cfg, quick):
    Lx, Ly = cfg["domain"]["size"]
    nx, ny = cfg["evaluation"]["quick_grid" if quick else "grid"]
    x = (np.arange(nx) + 0.5) * Lx / nx
    y = (np.arange(ny) + 0.5) * Ly / ny
    X, Y = np.meshgrid(x, y, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


def interpolation(method, cfg, nodes, points):
    """(Phi (m, n_model_nodes), model_nodes) for a method, through the backends' Model contract."""
    if method == "fem_p1":
        import fem_reference
        model = fem_reference.discretize(fitting_scene(cfg, nodes, False))
    else:
        model = meshfree.discretize(fitting_scene(cfg, nodes, method == "efgm"))
    return model.interpolation(points), np.asarray(model.nodes)


def run_case(cfg, field, method, nx, ny, points, truth):
    nodes = node_grid(cfg, nx, ny)
    Phi, model_nodes = interpolation(method, cfg, nodes, points)
    fit = fibers.fit_orientations(Phi, true_angles(cfg, field, model_nodes))
    err = fibers.axial_difference(fit, truth)
    undetermined = ~np.isfinite(err)
    err = np.where(undetermined, 90.0, err)      # a vanishing doubled-angle vector: no orientation at all
    return fit, err, undetermined


def summarise(err, mask):
    e = err[mask]
    return {"mean_deg": float(np.mean(e)), "sd_deg": float(np.std(e)), "max_deg": float(np.max(e))}


def figure_fig2(cfg, points, shape, fits, truth, nodes, node_angles, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import Delaunay
    Lx, Ly = cfg["domain"]["size"]
    xi = cfg["domain"]["interface_x"]
    stride = max(1, shape[0] // 20)
    X = points[:, 0].reshape(shape)[::stride, ::stride]
    Y = points[:, 1].reshape(shape)[::stride, ::stride]

    def fibres(ax, angles, color):
        a = np.deg2rad(angles.reshape(shape)[::stride, ::stride])
        ax.quiver(X, Y, np.cos(a), np.sin(a), color=color, pivot="middle", headwidth=0, headlength=0,
                  headaxislength=0, scale=30, width=0.004)

    fig, axes = plt.subplots(2, 2, figsize=(10, 5.6))
    panels = [("ground truth (interface in blue)", truth), ("8 nodes with their fibres", None),
              ("EFGM (visibility), 8 nodes", fits["efgm"]), ("linear FEM, same 8 nodes", fits["fem_p1"])]
    for ax, (title, ang) in zip(axes.ravel(), panels):
        ax.set_xlim(0, Lx)
        ax.set_ylim(0, Ly)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.axvline(xi, color="tab:blue", lw=1.5)
        if ang is not None:
            fibres(ax, ang, "k")
        else:
            a = np.deg2rad(node_angles)
            ax.quiver(nodes[:, 0], nodes[:, 1], np.cos(a), np.sin(a), color="c", pivot="middle", headwidth=0,
                      headlength=0, headaxislength=0, scale=8, width=0.01)
        ax.plot(nodes[:, 0], nodes[:, 1], "o", color="gold", mec="k", ms=6)
        if title.startswith("linear FEM"):
            tri = Delaunay(nodes)
            ax.triplot(nodes[:, 0], nodes[:, 1], tri.simplices, color="r", lw=0.8)
    save_figure(fig, out)


def figure_sweep(df, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, field in zip(axes, sorted(df.field.unique())):
        for method, style in zip(METHODS, ("o-", "s--", "^-")):
            for zone, alpha in (("all", 1.0), ("band", 0.5)):
                d = df[(df.field == field) & (df.method == method) & (df.zone == zone)]
                ax.loglog(d.n_nodes, d.mean_deg.clip(lower=1e-6), style, alpha=alpha,
                          label=f"{method} ({zone})")
        ax.set_title(f"{field} fibre field")
        ax.set_xlabel("nodes")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean axial angle error (deg)")
    axes[1].legend(fontsize=7)
    save_figure(fig, out)


def write_readme(df, out, quick):
    def val(field, method, n, zone="all", col="mean_deg"):
        d = df[(df.field == field) & (df.method == method) & (df.n_nodes == n) & (df.zone == zone)]
        return float(d[col].iloc[0])
    n8 = int(df.n_nodes.min())
    e, f, nv = val("constant", "efgm", n8), val("constant", "fem_p1", n8), val("constant", "efgm_no_visibility", n8)
    lines = [
        "# Fibre fitting (paper Fig. 2) — generated by `python -m studies.fiber_fitting`" + (" --quick" if quick else ""),
        "",
        f"**With the paper's {n8} nodes and -45/+45 deg fibres, the mean axial angle error is {e:.3g} deg for EFGM "
        f"with visibility, {f:.3g} deg for linear FEM over the same nodes and {nv:.3g} deg for EFGM without "
        "visibility.**",
        "",
        "The paper's claim (meshfree fits the discontinuous fibre field well with 8 nodes, FEM does not) "
        + ("holds here: " if e < f else "does not hold here: ")
        + f"EFGM/FEM mean-error ratio {e / max(f, 1e-300):.3g} at {n8} nodes. The advantage comes from visibility "
        "(a point uses only nodes of its own material), not from the MLS approximation itself: without visibility "
        "EFGM blends the two materials like FEM does.",
        "",
        "Angles are axial; they are fitted through the doubled-angle vector (cos 2t, sin 2t). For the paper's "
        "orthogonal fibres (-45/+45) the doubled vectors are antiparallel, so any blend flips between the two "
        "angles: errors are 0 or 90 deg, and the mean error is 90 deg times the fraction of the plate that flips "
        "(a vanishing vector, i.e. no orientation, also counts 90 deg).",
        "",
        "| field | method | nodes | mean (deg) | sd | max | band mean |",
        "|---|---|---|---|---|---|---|",
    ]
    for (field, method, n), d in df.groupby(["field", "method", "n_nodes"], sort=True):
        a = d[d.zone == "all"].iloc[0]
        b = d[d.zone == "band"].iloc[0]
        lines.append(f"| {field} | {method} | {n} | {a.mean_deg:.3g} | {a.sd_deg:.3g} | {a.max_deg:.3g} | "
                     f"{b.mean_deg:.3g} |")
    lines += ["", "Figures: `fig2.png` (Fig. 2 analogue), `error_vs_nodes.png`. Table: `errors.csv`. "
              "Parameters: `config.toml` (copied in `provenance.json`)."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.fiber_fitting")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    out = results_dir("fiber_fitting", args.quick)
    points = eval_grid(cfg, args.quick)
    shape = tuple(cfg["evaluation"]["quick_grid" if args.quick else "grid"])
    band = np.abs(points[:, 0] - cfg["domain"]["interface_x"]) <= cfg["evaluation"]["band"]
    grids = cfg["sweep"]["quick_node_grids" if args.quick else "node_grids"]
    rows, timings, fig_fits = [], {}, {}
    cases = [(f, m, g) for f in sorted(cfg["fields"]) for g in grids for m in METHODS]
    for field, method, (nx, ny) in tqdm(cases, desc="fiber_fitting", disable=None):
        truth = true_angles(cfg, field, points)
        start = time.perf_counter()
        fit, err, undetermined = run_case(cfg, field, method, nx, ny, points, truth)
        timings[f"{field}/{method}/{nx}x{ny}"] = time.perf_counter() - start
        for zone, mask in (("all", np.ones(len(points), bool)), ("band", band)):
            rows.append({"field": field, "method": method, "n_nodes": nx * ny, "zone": zone,
                         **summarise(err, mask), "undetermined_fraction": float(np.mean(undetermined[mask]))})
        if field == "constant" and (nx, ny) == tuple(grids[0]):
            fig_fits[method] = fit
    df = pd.DataFrame(rows)
    if not np.all(np.isfinite(df[["mean_deg", "sd_deg", "max_deg"]].to_numpy())):
        print("error: non-finite error statistics", file=sys.stderr)
        return 1
    write_csv(df, out / "errors.csv")
    nodes8 = node_grid(cfg, *grids[0])
    figure_fig2(cfg, points, shape, fig_fits, true_angles(cfg, "constant", points), nodes8,
                true_angles(cfg, "constant", nodes8), out / "fig2")
    figure_sweep(df, out / "error_vs_nodes")
    write_json(provenance(seed=cfg.get("seed"), parameters=cfg, timestamp=False), out / "provenance.json")
    write_json({"seconds": timings}, out / "timings.json")
    write_readme(df, out, args.quick)
    return 0
