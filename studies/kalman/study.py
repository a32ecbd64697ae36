"""Kalman study driver: ground truth, noisy edge measurements, EFGM and FEM filters, tables, figures.

``python -m studies.kalman [--quick] [--seeds N] [--backend efgm fem]``
"""

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json

from . import model as km

HERE = Path(__file__).resolve().parent
TABLES = {1: False, 2: True}          # table number -> anisotropic model constraint


def noise_variance(z, snr_db):
    """sigma^2 = mean(z^2) / 10^(SNR/10)."""
    return float(np.mean(z ** 2) / 10 ** (snr_db / 10))


def measurements(truth_nodes, edge, sigma2, rng):
    """Noisy edge-node displacements (frames, 2 * n_edge), ordered node-major (x, y per node)."""
    z = truth_nodes[:, edge, :].reshape(len(truth_nodes), -1)
    return z + rng.normal(0.0, np.sqrt(sigma2), z.shape)


def nodal_errors(estimate, truth):
    """Position difference |estimate - truth| per frame and node (frames, n_nodes)."""
    return np.linalg.norm(estimate - truth, axis=2)


def frame_table(errors, published, table):
    """The paper's layout: per frame mean and sd for each method, totals, published values and ratios."""
    rows = []
    frames = [str(k + 1) for k in range(next(iter(errors.values())).shape[0])] + ["total"]
    for f in frames:
        row = {"frame": f}
        for method, err in errors.items():
            e = err.ravel() if f == "total" else err[int(f) - 1]
            row[f"{method}_mean"] = float(np.mean(e))
            row[f"{method}_sd"] = float(np.std(e))
        for method in errors:
            p = published[(published.table == table) & (published.method == method) & (published.frame == f)]
            pm, ps = (float(p["mean"].iloc[0]), float(p["sd"].iloc[0])) if len(p) else (np.nan, np.nan)
            row[f"published_{method}_mean"] = pm
            row[f"published_{method}_sd"] = ps
            row[f"ratio_{method}_mean"] = row[f"{method}_mean"] / pm if len(p) else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def ci95(values):
    v = np.asarray(values, dtype=float)
    half = 1.96 * np.std(v, ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.nan
    return float(np.mean(v)), float(half)


def figure_errors(tables, published, out):
    """Per-frame errors: ours (colour, right axis) and the paper's (grey, left axis). The paper's length
    unit is unknown, so each set has its own axis; the shapes and the EFGM/FEM ordering are comparable."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.9))
    for ax, (table, df) in zip(axes, sorted(tables.items())):
        d = df[df.frame != "total"]
        fr = d.frame.astype(int)
        ours = ax.twinx()
        for method, color in (("efgm", "tab:blue"), ("fem", "tab:red")):
            if f"{method}_mean" not in d:                # a run of one backend (--backend)
                continue
            ours.errorbar(fr, d[f"{method}_mean"], yerr=d[f"{method}_sd"], color=color, marker="o", ms=4,
                          capsize=2, label=f"{method.upper()} (ours, right axis)")
            p = published[(published.table == table) & (published.method == method) & (published.frame != "total")]
            ax.plot(p.frame.astype(int), p["mean"], color="0.55", ls="--" if method == "fem" else ":",
                    marker="s" if method == "fem" else "o", mfc="none", label=f"{method.upper()} (published)")
        ax.set_title(f"Table {table}: {'anisotropic' if TABLES[table] else 'isotropic'} model constraint")
        ax.set_xlabel("frame")
        ax.set_ylabel("published error (paper's unit)", color="0.4")
        ours.set_ylabel("our error (plate length unit)")
        ax.set_ylim(bottom=0)
        ours.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    ours.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    save_figure(fig, out)


def figure_fig7(cfg, truth_nodes, y_noisy, edge, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    nodes = km.plate_nodes(cfg)
    Lx, Ly = km.plate_size(cfg)
    frames = len(truth_nodes)
    for tag, title in (("a", "ground truth"), ("b", "noisy observations")):
        fig, axes = plt.subplots(4, 4, figsize=(11, 6.5))
        for k, ax in enumerate(axes.ravel()[:frames]):
            pos = nodes + truth_nodes[k]
            ax.set_aspect("equal")
            ax.set_xlim(-0.25 * Lx, 1.25 * Lx)
            ax.set_ylim(-0.2 * Ly, 1.2 * Ly)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"frame {k + 1}", fontsize=8)
            if tag == "a":
                ax.plot(pos[:, 0], pos[:, 1], ".", color="k", ms=3)
                ax.plot(pos[edge, 0], pos[edge, 1], "-", color="gold", lw=0)
                for e0, e1 in ((0, len(edge) // 2), (len(edge) // 2, len(edge))):
                    ax.plot(pos[edge[e0:e1], 0], pos[edge[e0:e1], 1], color="gold", lw=2)
                for x0, ang in ((0.25 * Lx, cfg["material"]["left_fiber_angle"]),
                                (0.75 * Lx, cfg["material"]["right_fiber_angle"])):
                    a = np.deg2rad(ang)
                    for yy in np.linspace(0.2, 0.8, 3) * Ly:
                        ax.plot([x0 - 0.08 * np.cos(a), x0 + 0.08 * np.cos(a)],
                                [yy - 0.08 * np.sin(a), yy + 0.08 * np.sin(a)], color="c", lw=1)
            else:
                obs = nodes[edge] + y_noisy[k].reshape(-1, 2)
                ax.plot(pos[:, 0], pos[:, 1], ".", color="0.8", ms=2)
                ax.plot(obs[:, 0], obs[:, 1], "x", color="tab:red", ms=3)
        fig.suptitle(f"Fig. 7({tag}) analogue: {title} (SNR = {cfg['measurement']['snr_db']} dB)")
        save_figure(fig, out / f"fig7{tag}")


def figure_sensitivity(sens, q_used, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for table in sorted(sens.table.unique()):
        d = sens[sens.table == table]
        label = f"Table {table} ({'anisotropic' if TABLES[table] else 'isotropic'})"
        curves = {m: d[d.method == m].set_index("q").total_mean for m in ("efgm", "fem") if (d.method == m).any()}
        for m, style in (("efgm", "o-"), ("fem", "s--")):
            if m in curves:                              # a run of one backend (--backend) has one
                axes[0].loglog(curves[m].index, curves[m], style, label=f"{m.upper()}, {label}")
                axes[0].axvline(q_used[(table, m)], color="0.8", lw=0.8)
        if len(curves) == 2:
            axes[1].semilogx(curves["efgm"].index, curves["efgm"] / curves["fem"], "o-", label=label)
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].axhline(0.66, color="0.55", ls=":", label="paper, anisotropic")
    axes[0].set_xlabel("process-noise level q")
    axes[1].set_xlabel("process-noise level q")
    axes[0].set_ylabel("total mean error")
    axes[1].set_ylabel("EFGM / FEM")
    axes[0].legend(fontsize=6)
    axes[1].legend(fontsize=7)
    save_figure(fig, out)


def write_readme(out, tables, mc, cfg, n_seeds, quick, truth_stats, q_used, sens):
    def total(t, m):
        d = tables[t]
        return float(d[d.frame == "total"][f"{m}_mean"].iloc[0])
    r2 = total(2, "efgm") / total(2, "fem")
    r1 = total(1, "efgm") / total(1, "fem")

    def mcrow(t, m, kind):
        d = mc[(mc.table == t) & (mc.method == m) & (mc.estimate == kind)]
        return float(d["mean"].iloc[0]), float(d["ci95"].iloc[0])

    def ratio_row(t, kind):
        d = mc[(mc.table == t) & (mc.method == "efgm/fem") & (mc.estimate == kind)]
        return float(d["mean"].iloc[0]), float(d["ci95"].iloc[0])

    rr2, rc2 = ratio_row(2, "filtered")
    rr1, rc1 = ratio_row(1, "filtered")

    def verdict(ratio, ci, claim):
        lo, hi = ratio - ci, ratio + ci
        if claim == "better":
            return ("holds" if hi < 1 else "does not hold" if lo >= 1 else "is not resolved by the noise")
        return ("holds" if lo <= 1 <= hi or abs(ratio - 1) < 0.05 else "does not hold")

    lines = [
        "# Kalman motion recovery (paper Tables 1 and 2) — generated by `python -m studies.kalman`"
        + (" --quick" if quick else ""),
        "",
        f"**EFGM/FEM ratio of total mean errors, seed {cfg['seed']}: anisotropic (Table 2) {r2:.2f} "
        f"(paper 0.66), isotropic (Table 1) {r1:.2f} (paper 1.01).**",
        f"Over {n_seeds} noise seeds: anisotropic {rr2:.3f} ± {rc2:.3f}, isotropic {rr1:.3f} ± {rc1:.3f} "
        "(mean ± 95 % half-width of the per-seed ratio).",
        "",
        f"- Claim 'EFGM is better under anisotropy': {verdict(rr2, rc2, 'better')} here "
        f"(ratio {rr2:.3f} ± {rc2:.3f}; paper 0.66).",
        f"- Claim 'equal under isotropy': {verdict(rr1, rc1, 'equal')} here (ratio {rr1:.3f} ± {rc1:.3f}; paper 1.01).",
        "",
        "Errors are nodal position differences to the ground truth in the plate's length unit (node spacing "
        "h = 1/7); the paper does not state its unit, so absolute values are not comparable, ratios are.",
        "",
        "The ranking depends on the process-noise level q more than on anything else (`sensitivity_q.png`): "
        "EFGM/FEM ratio of total mean errors (filtered, first seeds) per q:",
        "",
        "| q | " + " | ".join(f"Table {t}" for t in sorted(TABLES)) + " |",
        "|---|" + "---|" * len(TABLES),
    ]
    for q, d in sens.groupby("q"):
        cells = []
        for t in sorted(TABLES):
            dt = d[d.table == t].set_index("method").total_mean
            cells.append(f"{dt['efgm'] / dt['fem']:.3f}")
        lines.append(f"| {q:g} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Process-noise levels used (likelihood-calibrated on seed "
        f"{cfg['seed'] - 1} unless fixed in config.toml): "
        + ", ".join(f"Table {t} {m.upper()} q = {q:g}" for (t, m), q in sorted(q_used.items())) + ".",
        "",
        "| table | method | estimate | mean total error over seeds | 95 % half-width |",
        "|---|---|---|---|---|",
    ]
    for _, row in mc.iterrows():
        lines.append(f"| {row.table} | {row.method} | {row.estimate} | {row['mean']:.4g} | {row['ci95']:.2g} |")
    lines += [
        "",
        "## Set-up and choices (see `config.toml`; the paper is silent on all of these)",
        f"- Plate {km.plate_size(cfg)[0]:.4g} x {km.plate_size(cfg)[1]:.4g}, 11 x 6 = 66 nodes, h = 1/7; left half "
        "fibres -45 deg, right half +45 deg; E_f = 75 kPa, E_cf = 25 kPa, nu = 0.47 (paper); plane "
        f"{cfg['material']['plane']}; Table 1's isotropic model uses E = {cfg['material']['isotropic_E']} kPa.",
        f"- Loading: outward uniform tractions on the left and right edges, p(t) = {cfg['loading']['traction']} "
        "(1 - cos 2 pi t / T) / 2, one cycle = 16 frames, starting at rest; Rayleigh damping "
        f"{cfg['dynamics']['rayleigh']}; density {cfg['material']['density']}.",
        f"- Ground truth: dolfinx P{cfg['truth']['degree']} on a conforming gmsh mesh of size h/"
        f"{cfg['truth']['refinement']} ({truth_stats.get('dofs')} dofs), anisotropic, Newmark average acceleration "
        f"with {cfg['truth']['substeps']} steps per frame — neither compared model.",
        "- Measurements: both displacement components of the 12 edge nodes plus Gaussian noise, sigma^2 = "
        "mean(z^2) / 10^(SNR/10) over all frames, SNR = 2.912 dB, seeded.",
        f"- Models: EFGM (linear basis, cubic spline, circular supports) and P1 triangles on the same 66 nodes; "
        f"penalty alpha = {cfg['filter']['alpha']:g} on the measured edges; the noisy edge displacements enter as "
        "R^b = alpha int Phi^T ubar (ubar piecewise linear between edge nodes) held over each frame interval, and "
        "are also the filter's measurements (D = edge-node rows of the interpolation matrix).",
        f"- State space: exact zero-order-hold discretisation (meshfree.statespace) of M, C, K + K^b; white force "
        f"noise W = q I (q above); prior x0 = 0, P0 = {cfg['filter']['initial_variance']:g} I.",
        "",
        "Files: `table1.csv`, `table2.csv` (paper layout with published values and ratios), `montecarlo.csv`, "
        "`errors_per_frame.png`, `fig7a.png`, `fig7b.png`, `provenance.json`; timings in `timings.json`.",
    ]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_json([
        {"study": "kalman", "claim": "Under anisotropy EFGM recovers the motion better than linear FEM (Table 2)",
         "paper": "EFGM/FEM total mean 0.1189/0.1793 = 0.66",
         "ours": f"seed {cfg['seed']}: {r2:.2f}; {n_seeds} seeds: {rr2:.3f} +/- {rc2:.3f}",
         "verdict": verdict(rr2, rc2, "better")},
        {"study": "kalman", "claim": "Under isotropy EFGM and FEM are equal (Table 1)",
         "paper": "EFGM/FEM total mean 0.2298/0.2279 = 1.01",
         "ours": f"seed {cfg['seed']}: {r1:.2f}; {n_seeds} seeds: {rr1:.3f} +/- {rc1:.3f}",
         "verdict": verdict(rr1, rc1, "equal")}], out / "claims.json")


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.kalman")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=configuration.seeds_count, default=None,
                        help=f"Monte Carlo seeds (1 to {configuration.MAX_SEEDS}; default: config.toml)")
    parser.add_argument("--backend", nargs="+", default=["efgm", "fem"], choices=["efgm", "fem"])
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml",
                             alternatives={"filter.process_noise": ("string", "number")})
    qn = cfg["filter"]["process_noise"]
    if isinstance(qn, str):
        configuration.choice(cfg["filter"], "process_noise", ("calibrate",))
    elif not qn >= 0:
        raise configuration.ConfigError(f"{cfg.source}: key filter.process_noise must be >= 0 or \"calibrate\", "
                                        f"got {qn!r}")
    n_seeds = args.seeds or cfg["montecarlo"]["quick_seeds" if args.quick else "seeds"]
    out = results_dir("kalman", args.quick)
    timings = {}
    t0 = time.perf_counter()
    published = pd.read_csv(HERE / "published" / "tables.csv", dtype={"frame": str})
    Lx, Ly = km.plate_size(cfg)
    gx, gy = np.meshgrid(np.linspace(0, Lx, 41), np.linspace(0, Ly, 21))
    dense = np.column_stack([gx.ravel(), gy.ravel()])
    truth, truth_dense, truth_stats = km.ground_truth(cfg, REPO / "results" / "_cache", dense)
    timings["ground_truth"] = time.perf_counter() - t0
    nodes = km.plate_nodes(cfg)
    edge = km.edge_node_index(cfg, nodes)
    sigma2 = noise_variance(truth[:, edge, :], cfg["measurement"]["snr_db"])
    filters = {}
    t1 = time.perf_counter()
    for method in args.backend:
        L = None
        for table, aniso in TABLES.items():
            fm = km.FilterModel(cfg, method, aniso, rb_operator=L)
            L = fm.L                                  # R^b does not depend on the material
            filters[(table, method)] = fm
    timings["models"] = time.perf_counter() - t1
    # process-noise level per model: calibrated by likelihood on a separate noise realisation, or fixed
    y_cal = measurements(truth, edge, sigma2, np.random.default_rng(cfg["seed"] - 1))
    q_used = {}
    for key, fm in filters.items():
        qn = cfg["filter"]["process_noise"]
        q_used[key] = fm.calibrate(y_cal, cfg, sigma2)[0] if qn == "calibrate" else float(qn)
    t2 = time.perf_counter()
    per_seed = []
    tables = {}
    first = {}
    for k in tqdm(range(n_seeds), desc="kalman seeds", disable=None):
        rng = np.random.default_rng(cfg["seed"] + k)
        y = measurements(truth, edge, sigma2, rng)
        if k == 0:
            first["y"] = y
        for (table, method), fm in filters.items():
            filt, smooth = fm.run(y, cfg, sigma2, q_used[(table, method)])
            for kind, est in (("filtered", filt), ("smoothed", smooth)):
                err = nodal_errors(est, truth)
                per_seed.append({"seed": cfg["seed"] + k, "table": table, "method": method, "estimate": kind,
                                 "total_mean": float(err.mean()), "total_sd": float(err.std())})
                if k == 0 and kind == "filtered":
                    first[(table, method)] = err
    timings["filters"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    sens = []
    n_sens = min(n_seeds, cfg["montecarlo"]["quick_sensitivity_seeds" if args.quick else "sensitivity_seeds"])
    for q in cfg["filter"]["calibration_grid"]:
        for k in range(n_sens):
            y = measurements(truth, edge, sigma2, np.random.default_rng(cfg["seed"] + k))
            for (table, method), fm in filters.items():
                filt, _ = fm.run(y, cfg, sigma2, q)
                sens.append({"q": q, "seed": cfg["seed"] + k, "table": table, "method": method,
                             "total_mean": float(nodal_errors(filt, truth).mean())})
    sens = pd.DataFrame(sens).groupby(["q", "table", "method"], as_index=False).total_mean.mean()
    write_csv(sens, out / "sensitivity_q.csv")
    timings["sensitivity"] = time.perf_counter() - t3
    for table in TABLES:
        errs = {m: first[(table, m)] for m in args.backend if (table, m) in first}
        tables[table] = frame_table(errs, published, table)
        write_csv(tables[table], out / f"table{table}.csv")
    ps = pd.DataFrame(per_seed)
    rows = []
    for (table, method, kind), d in ps.groupby(["table", "method", "estimate"], sort=True):
        m, h = ci95(d.total_mean)
        rows.append({"table": table, "method": method, "estimate": kind, "mean": m, "ci95": h, "seeds": len(d)})
    if set(args.backend) == {"efgm", "fem"}:
        for (table, kind), d in ps.groupby(["table", "estimate"], sort=True):
            e = d[d.method == "efgm"].set_index("seed").total_mean
            f = d[d.method == "fem"].set_index("seed").total_mean
            m, h = ci95((e / f).to_numpy())
            rows.append({"table": table, "method": "efgm/fem", "estimate": kind, "mean": m, "ci95": h, "seeds": len(e)})
    mc = pd.DataFrame(rows)
    write_csv(mc, out / "montecarlo.csv")
    write_csv(ps, out / "per_seed.csv")
    finite = np.all(np.isfinite(ps[["total_mean", "total_sd"]].to_numpy()))
    if not finite:
        print("error: non-finite errors in the Kalman study", file=sys.stderr)
        return 1
    figure_errors(tables, published, out / "errors_per_frame")
    figure_sensitivity(sens, q_used, out / "sensitivity_q")
    write_csv(pd.DataFrame([{"table": t, "method": m, "q": q} for (t, m), q in sorted(q_used.items())]),
              out / "process_noise.csv")
    figure_fig7(cfg, truth, first["y"], edge, out)
    if set(args.backend) == {"efgm", "fem"}:
        write_readme(out, tables, mc, cfg, n_seeds, args.quick, truth_stats, q_used, sens)
    write_json(provenance(seed=cfg["seed"], parameters=cfg | {"seeds": n_seeds, "backends": args.backend},
                          timestamp=False), out / "provenance.json")
    timings["total"] = time.perf_counter() - t0
    write_json({"seconds": timings}, out / "timings.json")
    return 0
