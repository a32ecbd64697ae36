"""Kalman study driver: ground truth, noisy edge measurements, EFGM and FEM filters, tables, figures.

``python -m studies.kalman [--quick] [--seeds N] [--backend efgm fem]``
"""

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from meshfree.provenance import provenance
from studies import config as configuration
from studies import verdicts
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json, write_pvd, write_vtu

from . import grid as kg
from . import model as km
from .grid import ci95

HERE = Path(__file__).resolve().parent
TABLES = {1: False, 2: True}          # table number -> anisotropic model constraint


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


def figure_errors(tables, published, out):
    """Per-frame mean errors, ours and the paper's, each divided by its own total mean (the paper's length
    unit is unknown): the shapes over the frames and the EFGM/FEM ordering are comparable on one axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.9), sharey=True)
    for ax, (table, df) in zip(axes, sorted(tables.items())):
        d = df[df.frame != "total"]
        fr = d.frame.astype(int)
        ref_ours = next((float(df[df.frame == "total"][f"{m}_mean"].iloc[0]) for m in ("fem", "efgm")
                         if f"{m}_mean" in df), 1.0)
        p_all = published[(published.table == table)]
        p_tot = p_all[(p_all.method == "fem") & (p_all.frame == "total")]
        ref_paper = float(p_tot["mean"].iloc[0]) if len(p_tot) else 1.0
        for method, color in (("efgm", "tab:blue"), ("fem", "tab:red")):
            if f"{method}_mean" not in d:                # a run of one backend (--backend)
                continue
            ax.errorbar(fr, d[f"{method}_mean"] / ref_ours, yerr=d[f"{method}_sd"] / ref_ours, color=color,
                        marker="o", ms=4, capsize=2, label=f"{method.upper()}, ours (first seed)")
            p = p_all[(p_all.method == method) & (p_all.frame != "total")]
            ax.plot(p.frame.astype(int), p["mean"] / ref_paper, color=color, alpha=0.5, ls="--",
                    marker="s", mfc="none", label=f"{method.upper()}, published")
        ax.set_title(f"Table {table}: {'anisotropic' if TABLES[table] else 'isotropic'} model constraint", fontsize=9)
        ax.set_xlabel("frame")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean nodal error / FEM's total mean error")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Per-frame error, ours and the paper's, each relative to its own FEM total (paper formulation)",
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, out)


def figure_fig7(cfg, truth_nodes, y_noisy, edge, out):
    """Fig. 7 analogue: the truth and the noisy edge observations over the 16 frames, displacements
    magnified so that the motion shows (the factor is in the title), the plate at rest in grey."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    nodes = km.plate_nodes(cfg)
    Lx, Ly = km.plate_size(cfg)
    frames = len(truth_nodes)
    peak = float(np.max(np.abs(truth_nodes))) or 1.0
    scale = float(max(1, round(0.12 * Lx / peak)))          # the largest motion drawn as 12 % of the length
    outline = np.array([[0, 0], [Lx, 0], [Lx, Ly], [0, Ly], [0, 0]])
    for tag, title in (("a", "ground truth"), ("b", "noisy observations of the edge nodes")):
        fig, axes = plt.subplots(4, 4, figsize=(11, 6.8), sharex=True, sharey=True)
        for k, ax in enumerate(axes.ravel()[:frames]):
            pos = nodes + scale * truth_nodes[k]
            ax.set_aspect("equal")
            ax.plot(outline[:, 0], outline[:, 1], color="0.8", lw=0.8, label="plate at rest")
            ax.set_title(f"frame {k + 1}", fontsize=8)
            ax.tick_params(labelsize=6)
            if tag == "a":
                ax.plot(pos[:, 0], pos[:, 1], ".", color="k", ms=3, label="nodes (truth)")
                half = len(edge) // 2
                for e0, e1 in ((0, half), (half, len(edge))):
                    ax.plot(pos[edge[e0:e1], 0], pos[edge[e0:e1], 1], color="goldenrod", lw=2,
                            label="measured edges" if e0 == 0 else None)
                for x0, ang in ((0.25 * Lx, cfg["material"]["left_fiber_angle"]),
                                (0.75 * Lx, cfg["material"]["right_fiber_angle"])):
                    a = np.deg2rad(ang)
                    for j, yy in enumerate(np.linspace(0.2, 0.8, 3) * Ly):
                        ax.plot([x0 - 0.08 * np.cos(a), x0 + 0.08 * np.cos(a)],
                                [yy - 0.08 * np.sin(a), yy + 0.08 * np.sin(a)], color="c", lw=1,
                                label="fibre direction" if (j == 0 and x0 < Lx / 2) else None)
            else:
                obs = nodes[edge] + scale * y_noisy[k].reshape(-1, 2)
                ax.plot(pos[:, 0], pos[:, 1], ".", color="0.6", ms=2, label="nodes (truth)")
                ax.plot(obs[:, 0], obs[:, 1], "x", color="tab:red", ms=3, label="observations")
        for ax in axes[-1]:
            ax.set_xlabel("x", fontsize=7)
        for ax in axes[:, 0]:
            ax.set_ylabel("y", fontsize=7)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
        fig.suptitle(f"Fig. 7({tag}) analogue: {title} (SNR = {cfg['measurement']['snr_db']} dB); displacements "
                     f"drawn {scale:g} times their size", fontsize=9)
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        save_figure(fig, out / f"fig7{tag}")


def write_time_series(cfg, truth, firsts, out):
    """The first seed's motion at the paper's point as a time series ParaView opens in one go
    (``fields/kalman.pvd`` + one .vtu per frame) on a triangulation of the 66 nodes: the truth, each model's
    filtered estimate (both formulations) and its error, Table 2's model constraint."""
    import meshio
    from scipy.spatial import Delaunay
    nodes = km.plate_nodes(cfg)
    cells = Delaunay(nodes).simplices
    folder = out / "fields"
    folder.mkdir(exist_ok=True)
    times = km.frame_times(cfg)
    pad = lambda u: np.column_stack([u, np.zeros(len(u))])
    entries = []
    for k, t in enumerate(times):
        data = {"truth": pad(truth[k])}
        for (table, method), first in sorted(firsts.items()):
            if table != 2:
                continue
            for form in ("paper", "consistent"):
                est = first.get(f"{form}_estimate")
                if est is not None:
                    data[f"{method}_{form}"] = pad(est[k])
                    data[f"{method}_{form}_error"] = np.linalg.norm(est[k] - truth[k], axis=1)
        name = f"frame_{k + 1:02d}.vtu"
        write_vtu(folder / name, meshio.Mesh(pad(nodes), [("triangle", cells)], point_data=data))
        entries.append((float(t), name))
    write_pvd(folder / "kalman.pvd", entries)


def figure_sensitivity(sens, q_used, out):
    """Total mean error per process-noise level q (oracle seeds), both formulations, and the EFGM/FEM ratio."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for (table, formulation), d in sens.groupby(["table", "formulation"], sort=True):
        label = f"Table {table}, {formulation}"
        curves = {m: d[d.method == m].set_index("q").total_mean for m in ("efgm", "fem") if (d.method == m).any()}
        for m, style in (("efgm", "o-"), ("fem", "s--")):
            if m in curves:                              # a run of one backend (--backend) has one
                axes[0].loglog(curves[m].index, curves[m], style, label=f"{m.upper()}, {label}", ms=3)
                q = q_used.get((table, m, formulation))
                if q is not None:
                    axes[0].axvline(q, color="0.85", lw=0.8)
        if len(curves) == 2:
            axes[1].semilogx(curves["efgm"].index, curves["efgm"] / curves["fem"], "o-", label=label, ms=3)
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].axhline(0.66, color="0.55", ls=":", label="paper, Table 2")
    for ax in axes:
        ax.set_xlabel("process-noise level q")
    axes[0].set_ylabel("total mean error (oracle seeds)")
    axes[1].set_ylabel("EFGM / FEM")
    axes[0].legend(fontsize=5)
    axes[1].legend(fontsize=6)
    save_figure(fig, out)


def grid_table(cells, per_seed, zero):
    """One row per EFGM cell of Table 2 (filtered): both filters' errors, their paired ratio and the
    baselines beside it; ``zero`` maps an interface position to the zero-motion error."""
    efgm = cells[(cells.table == 2) & (cells.method == "efgm") & (cells.estimate == "filtered")]
    fem = cells[(cells.table == 2) & (cells.method == "fem") & (cells.estimate == "filtered")]
    ps = per_seed[(per_seed.table == 2) & (per_seed.estimate == "filtered")]
    rows = []
    for _, e in efgm.iterrows():
        f = fem[(fem.formulation == e.formulation) & np.isclose(fem.snr_db, e.snr_db) & (fem.position == e.position)]
        if f.empty:
            continue
        f = f.iloc[0]
        key = (ps.formulation == e.formulation) & np.isclose(ps.snr_db, e.snr_db) & (ps.position == e.position)
        pe = ps[key & (ps.method == "efgm") & np.isclose(ps.dilation, e.dilation) & (ps.interface == e.interface)]
        pf = ps[key & (ps.method == "fem")]
        paired = pe.set_index("seed").total_mean.to_frame("e").join(pf.set_index("seed").total_mean.to_frame("f"),
                                                                      how="inner")
        ratio, half = ci95((paired.e / paired.f).to_numpy())
        z = zero[e.position]
        beats_e = e.mean_error + e.ci95 < z
        beats_f = f.mean_error + f.ci95 < z
        rows.append({"formulation": e.formulation, "snr_db": e.snr_db, "dilation": e.dilation,
                     "interface": e.interface, "position": e.position, "seeds": len(paired),
                     "efgm_error": e.mean_error, "efgm_ci95": e.ci95, "fem_error": f.mean_error, "fem_ci95": f.ci95,
                     "ratio": ratio, "ratio_ci95": half, "zero_motion": z,
                     "efgm_noise_free": e.noise_free, "fem_noise_free": f.noise_free,
                     "efgm_beats_zero_motion": bool(beats_e), "fem_beats_zero_motion": bool(beats_f),
                     "defensible": bool(e.formulation == "consistent" and beats_e and beats_f),
                     "q_efgm": e.q, "q_fem": f.q, "q_oracle_efgm": e.q_oracle, "q_oracle_fem": f.q_oracle,
                     "efgm_better": _side(ratio, half)})
    return pd.DataFrame(rows)


def _side(ratio, half):
    """'yes' when the ratio's 95 % CI lies below 1, 'no' above 1, 'unresolved' when it contains 1."""
    return "yes" if ratio + half < 1 else "no" if ratio - half > 1 else "unresolved"


def cell_name(row):
    return (f"{row.snr_db:g} dB, dilation {row.dilation:g}, interface {row.interface}, {row.position}")


def verdict_table2(grid):
    """The rule written before the numbers (README): each defensible cell (consistent formulation, both
    filters beating zero motion by their CI) is a win when the EFGM/FEM ratio's CI lies below 1, a loss when
    it lies above 1, a tie when it contains 1; the claim is graded by :func:`studies.verdicts.grade` on the
    share of wins among the decided cells. Returns (verdict, defensible cells, "W of N decided cells" text)."""
    d = grid[grid.defensible]
    outcomes = [{"yes": "win", "no": "loss", "unresolved": "tie"}[s] for s in d.efgm_better]
    word, text = verdicts.summary(outcomes)
    if d.empty:
        text = "no defensible cell: in no cell of the consistent formulation do both filters beat zero motion"
    return word, d, text


def figure_grid(grid, out):
    """Heat map of the EFGM/FEM ratio (filtered) per cell, with its 95 % half-width; one panel per
    formulation; cells that are not defensible (a filter not beating zero motion) are hatched."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm
    forms = [f for f in ("paper", "consistent") if (grid.formulation == f).any()]
    rows = sorted({(r.interface, r.position) for r in grid.itertuples()})
    cols = sorted({(r.snr_db, r.dilation) for r in grid.itertuples()})
    lo, hi = min(grid.ratio.min(), 0.9), max(grid.ratio.max(), 1.1)
    fig, axes = plt.subplots(1, len(forms), figsize=(max(7.0, 0.85 * len(cols) * len(forms) + 3), 0.6 * len(rows) + 2),
                             squeeze=False, sharey=True, constrained_layout=True)
    norm = TwoSlopeNorm(1.0, lo, hi)
    for n_ax, (ax, form) in enumerate(zip(axes[0], forms)):
        d = grid[grid.formulation == form]
        M = np.full((len(rows), len(cols)), np.nan)
        for r in d.itertuples():
            i, j = rows.index((r.interface, r.position)), cols.index((r.snr_db, r.dilation))
            M[i, j] = r.ratio
            txt = f"{r.ratio:.2f}\n±{r.ratio_ci95:.2f}"
            dark = abs(norm(r.ratio) - 0.5) > 0.3
            ax.text(j, i, txt, ha="center", va="center", fontsize=6, color="w" if dark else "k")
            if form == "consistent" and not r.defensible:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///", color="0.5", lw=0))
        im = ax.imshow(M, cmap="RdBu_r", norm=norm, aspect="auto")
        ax.set_xticks(range(len(cols)), [f"{s:g} dB\nd={dl:g}" for s, dl in cols], fontsize=6)
        if n_ax == 0:
            ax.set_yticks(range(len(rows)), [f"{i},\n{p}" for i, p in rows], fontsize=7)
        ax.set_title(f"{form} formulation" + (" (hatched: a filter does not beat zero motion)"
                                              if form == "consistent" else ""), fontsize=8)
    fig.suptitle("EFGM / FEM mean error, Table 2 (anisotropic), filtered; interface treatment, position by "
                 "SNR and EFGM dilation d", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="EFGM / FEM (blue: EFGM better)")
    save_figure(fig, out)


def baselines_table(cells, truths, edge, grid, n_paper, cfg):
    """The estimates beside every ratio at the paper's set-up, per table and SNR: zero motion, the raw
    measurements (at the edge nodes they cover), each model driven by the exact boundary data, and the
    filters and smoothers of both formulations."""
    truth = truths["column"]
    z = kg.zero_motion_error(truth)
    zedge = truth[:, edge, :].reshape(len(truth), -1)
    rows = []
    paper = cells[(cells.position == "column") & (cells.interface == "none")
                  & ((cells.method == "fem") | np.isclose(cells.dilation, km.PAPER["dilation"]))]
    for table in sorted(paper.table.unique()):
        for snr in grid["snr_db"]:
            sigma2 = kg.noise_variance(zedge, snr)
            n = n_paper if np.isclose(snr, grid["paper_snr_db"]) else min(grid["seeds"], n_paper)
            meas = kg.measurement_errors(truth, edge, sigma2, [cfg["seed"] + k for k in range(n)])
            common = {"table": int(table), "snr_db": float(snr)}
            rows.append(dict(common, method="none", formulation="none", estimate="zero_motion", mean_error=z,
                             ci95=0.0, seeds=0, nodes="all"))
            m, h = ci95(meas)
            rows.append(dict(common, method="none", formulation="none", estimate="measurement", mean_error=m,
                             ci95=h, seeds=n, nodes="edge"))
            at = paper[(paper.table == table) & np.isclose(paper.snr_db, snr)]
            for method in sorted(at.method.unique()):
                a = at[at.method == method]
                rows.append(dict(common, method=method, formulation="none", estimate="model_noise_free",
                                 mean_error=float(a.noise_free.iloc[0]), ci95=0.0, seeds=0, nodes="all"))
                for r in a.sort_values(["formulation", "estimate"]).itertuples():
                    rows.append(dict(common, method=method, formulation=r.formulation, estimate=r.estimate,
                                     mean_error=r.mean_error, ci95=r.ci95, seeds=r.seeds, nodes="all"))
    df = pd.DataFrame(rows)
    df["beats_zero_motion"] = df.mean_error + df.ci95 < z
    return df


def montecarlo_table(per_seed, backends):
    """Paper point (the paper's SNR and set-up): mean and 95 % half-width over seeds per table, method,
    formulation and estimate, and the per-seed EFGM/FEM ratio."""
    rows = []
    for (table, form, method, kind), d in per_seed.groupby(["table", "formulation", "method", "estimate"], sort=True):
        m, h = ci95(d.total_mean)
        rows.append({"table": table, "formulation": form, "method": method, "estimate": kind, "mean": m, "ci95": h,
                     "seeds": len(d)})
    if set(backends) == {"efgm", "fem"}:
        for (table, form, kind), d in per_seed.groupby(["table", "formulation", "estimate"], sort=True):
            e = d[d.method == "efgm"].set_index("seed").total_mean
            f = d[d.method == "fem"].set_index("seed").total_mean
            m, h = ci95((e / f).dropna().to_numpy())
            rows.append({"table": table, "formulation": form, "method": "efgm/fem", "estimate": kind, "mean": m,
                         "ci95": h, "seeds": len(e)})
    return pd.DataFrame(rows)


def _mc(mc, table, form, method, kind="filtered"):
    d = mc[(mc.table == table) & (mc.formulation == form) & (mc.method == method) & (mc.estimate == kind)]
    return (float(d["mean"].iloc[0]), float(d["ci95"].iloc[0])) if len(d) else (np.nan, np.nan)


def snr_trend(cells):
    """One sentence: the median EFGM/FEM ratio of the defensible cells at each SNR of the grid."""
    if cells.empty:
        return ""
    med = cells.groupby("snr_db").ratio.median()
    return ("Over the grid the ratio depends on the noise: median " + ", ".join(
        f"{v:.2f} at {s:g} dB" for s, v in med.items()) + ".")


def write_readme(out, tables, mc, base, grid, verdict, cfg, n_seeds, quick, truth_stats, q_used):
    r2, c2 = _mc(mc, 2, "consistent", "efgm/fem")
    r1, c1 = _mc(mc, 1, "consistent", "efgm/fem")
    p2, pc2 = _mc(mc, 2, "paper", "efgm/fem")
    p1, pc1 = _mc(mc, 1, "paper", "efgm/fem")
    snr0 = cfg["measurement"]["snr_db"]
    b = base[np.isclose(base.snr_db, snr0)]

    def bval(table, method, form, kind):
        d = b[(b.table == table) & (b.method == method) & (b.formulation == form) & (b.estimate == kind)]
        return (float(d.mean_error.iloc[0]), float(d.ci95.iloc[0]), bool(d.beats_zero_motion.iloc[0])) \
            if len(d) else (np.nan, np.nan, False)
    zero = bval(2, "none", "none", "zero_motion")[0]
    t1_verdict = "holds" if r1 - c1 <= 1 <= r1 + c1 else "does not hold"
    lines = [
        "# Kalman motion recovery (paper Tables 1 and 2) — generated by `python -m studies.kalman`"
        + (" --quick" if quick else ""),
        "",
        f"**Table 2 claim (EFGM recovers the motion better than linear FEM under anisotropy): {verdict[0]}** "
        f"({verdict[2]} of the condition grid). "
        f"At the paper's point, consistent formulation, {n_seeds} seeds: EFGM/FEM ratio of mean errors {r2:.3f} ± {c2:.3f} "
        f"(paper 0.66){', a tie: its CI contains 1' if r2 - c2 <= 1 <= r2 + c2 else ''}. {snr_trend(verdict[1])} "
        f"**Table 1 claim (equal under isotropy): {t1_verdict}** ({r1:.3f} ± {c1:.3f}; paper 1.01).",
        "",
        "The verdict rule, fixed before the numbers: the Table 2 claim is judged on the condition grid (below), "
        "over its defensible cells of the consistent formulation; a cell is defensible when both filters beat the "
        "estimate \"the plate does not move\" by their CI. A cell is a win for the claim when the EFGM/FEM ratio's "
        "95 % CI lies below 1, a loss when it lies above 1, a tie when it contains 1. " + verdicts.RULE_TEXT
        + " The Table 1 claim (equality) holds when the CI at the paper's point contains 1. The paper's "
        "formulation is reported beside it but not judged: its noise model is wrong for its data (below).",
        "",
        f"## Baselines at the paper's point (SNR {snr0:g} dB, Table 2, mean nodal error, plate length unit)",
        "",
        "| estimate | EFGM | FEM |",
        "|---|---|---|",
        f"| zero motion | {zero:.4g} | {zero:.4g} |",
        f"| raw measurements (edge nodes only) | {bval(2, 'none', 'none', 'measurement')[0]:.4g} | "
        f"{bval(2, 'none', 'none', 'measurement')[0]:.4g} |",
        f"| model driven by the exact boundary data | {bval(2, 'efgm', 'none', 'model_noise_free')[0]:.4g} | "
        f"{bval(2, 'fem', 'none', 'model_noise_free')[0]:.4g} |",
    ]
    for form in ("paper", "consistent"):
        for kind in ("filtered", "smoothed"):
            e, f = bval(2, "efgm", form, kind), bval(2, "fem", form, kind)
            flag = lambda v: "" if v[2] else " (not better than zero motion)"
            lines.append(f"| {kind}, {form} formulation | {e[0]:.4g} ± {e[1]:.2g}{flag(e)} | "
                         f"{f[0]:.4g} ± {f[1]:.2g}{flag(f)} |")
    worse = [(m, f) for m in ("efgm", "fem") for f in ("paper", "consistent")
             if bval(2, m, f, "smoothed")[0] > bval(2, m, f, "filtered")[0]]
    if worse:
        lines += ["", "The RTS smoother is worse than the filter in " + ", ".join(f"{m.upper()} {f}" for m, f in worse)
                  + ": the models carry errors their noise model does not describe (driven by the exact edge values "
                  f"they are still {bval(2, 'efgm', 'none', 'model_noise_free')[0]:.3g} (EFGM) and "
                  f"{bval(2, 'fem', 'none', 'model_noise_free')[0]:.3g} (FEM) from the truth), and the backward pass, "
                  "which trusts the model, spreads them over the frames."]
    lines += [
        "",
        f"Paper formulation at the paper's point: EFGM/FEM {p2:.3f} ± {pc2:.3f} (Table 2), {p1:.3f} ± {pc1:.3f} "
        "(Table 1). `baselines.csv` has every SNR and Table 1.",
        "",
        "## Two formulations",
        "",
        "Both feed the noisy edge displacements y_t into the model as a known input, u_t = G y_t (G = B L: the "
        "penalty right-hand side R^b of the measured values, held over the frame, Eq. 25), and use them as the "
        "measurements, y_t = H x_t + v_t, v_t ~ N(0, R).",
        "- *paper*: process noise W = q I only, as the paper reads. The measurement noise then drives the state "
        "(through G v_t) without being in Q, and it is correlated with the measurement of the same frame.",
        "- *consistent*: the input should be G z_t with z_t the true edge values; it is G y_t = G z_t + G v_t. "
        "So the transition carries -G v_t besides the model's own noise: Q = q Q_1 + G R G^T, and that noise is "
        "correlated with v_t, S = E[w_t v_t^T] = -G R, which `meshfree.tracking.kalman` takes (the filter and smoother "
        "condition on it exactly; tested against joint-Gaussian conditioning and a NEES test).",
        "",
        "q per model, formulation and SNR maximises the innovation likelihood summed over "
        f"{1 if quick else cfg['grid']['calibration_seeds']} calibration seeds (seed - 1, - 2, ...); the oracle q "
        f"(lowest true error on {1 if quick else cfg['grid']['oracle_seeds']} other seeds) is in `grid.csv` as a "
        "reference only. "
        "Process-noise levels at the paper's point: "
        + ", ".join(f"Table {t} {m.upper()} {f} q = {q:g}" for (t, m, f), q in sorted(q_used.items())) + ".",
        "",
        "## The condition grid (`grid.csv`, `grid.png`)",
        "",
        f"SNR {', '.join(f'{s:g}' for s in sorted(grid.snr_db.unique()))} dB x EFGM dilation "
        f"{', '.join(f'{s:g}' for s in sorted(grid.dilation.unique()))} x interface treatment "
        f"({', '.join(sorted(grid.interface.unique()))}) x interface position ({', '.join(sorted(grid.position.unique()))})"
        f" x formulation; FEM reads the SNR, the position and the formulation. {n_seeds} seeds at the paper's point, "
        f"{cfg['grid']['quick_seeds' if quick else 'seeds']} elsewhere (paired with the same seeds of FEM).",
        "",
        f"Consistent formulation: {int(grid[grid.formulation == 'consistent'].defensible.sum())} of "
        f"{int((grid.formulation == 'consistent').sum())} cells defensible; among them EFGM is better (CI below 1) in "
        f"{int((verdict[1].efgm_better == 'yes').sum())}, worse (CI above 1) in {int((verdict[1].efgm_better == 'no').sum())}, "
        f"unresolved in {int((verdict[1].efgm_better == 'unresolved').sum())}.",
        "",
        "| SNR dB | dilation | interface | position | EFGM/FEM (consistent) | EFGM/FEM (paper) | both beat zero motion |",
        "|---|---|---|---|---|---|---|",
    ]
    g = grid.set_index(["formulation", "snr_db", "dilation", "interface", "position"])
    for r in grid[grid.formulation == "consistent"].itertuples():
        key = ("paper", r.snr_db, r.dilation, r.interface, r.position)
        pr = g.loc[key] if key in g.index else None
        ptxt = f"{pr.ratio:.3f} ± {pr.ratio_ci95:.3f}" if pr is not None else "-"
        lines.append(f"| {r.snr_db:g} | {r.dilation:g} | {r.interface} | {r.position} | {r.ratio:.3f} ± "
                     f"{r.ratio_ci95:.3f} | {ptxt} | {'yes' if r.defensible else 'no'} |")
    lines += [
        "",
        "## Set-up and choices (see `config.toml`; the paper is silent on all of these)",
        f"- Plate {km.plate_size(cfg)[0]:.4g} x {km.plate_size(cfg)[1]:.4g}, 11 x 6 = 66 nodes, h = 1/7; left part "
        "fibres -45 deg, right part +45 deg; E_f = 75 kPa, E_cf = 25 kPa, nu = 0.47 (paper); plane "
        f"{cfg['material']['plane']}; Table 1's isotropic model uses E = {cfg['material']['isotropic_E']} kPa.",
        f"- Loading: outward uniform tractions on the left and right edges, p(t) = {cfg['loading']['traction']} "
        "(1 - cos 2 pi t / T) / 2, one cycle = 16 frames, starting at rest; Rayleigh damping "
        f"{cfg['dynamics']['rayleigh']}; density {cfg['material']['density']}.",
        f"- Ground truth: dolfinx P{cfg['truth']['degree']} on a conforming gmsh mesh of size h/"
        f"{cfg['truth']['refinement']} ({truth_stats.get('dofs')} dofs), anisotropic, Newmark average acceleration "
        f"with {cfg['truth']['substeps']} steps per frame — neither compared model; one per interface position.",
        "- Measurements: both displacement components of the 12 edge nodes plus Gaussian noise, sigma^2 = "
        "mean(z^2) / 10^(SNR/10) over all frames; the same standard normal draws for every SNR and model.",
        f"- Models: EFGM (linear basis, cubic spline, circular supports; volume cells cut at the interface) and P1 "
        f"triangles on the same 66 nodes; penalty alpha = {cfg['filter']['alpha']:g} on the measured edges.",
        f"- State space: exact zero-order-hold discretisation (meshfree.tracking.statespace) of M, C, K + K^b; white force "
        f"noise W = q I; prior x0 = 0, P0 = {cfg['filter']['initial_variance']:g} I.",
        "- Errors are nodal position differences to the ground truth in the plate's length unit; the paper does "
        "not state its unit, so absolute values are not comparable with its tables, ratios are.",
        "",
        "Files: `table1.csv`, `table2.csv` (paper layout, paper formulation, first seed, with published values), "
        "`montecarlo.csv`, `per_seed.csv`, `baselines.csv`, `grid.csv`, `grid.png`, `sensitivity_q.csv`, "
        "`errors_per_frame.png`, `fig7a.png`, `fig7b.png`, `fields/kalman.pvd` (the first seed's truth, estimates and "
        "errors per frame: open it in ParaView), `provenance.json`; timings in `timings.json`.",
    ]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_json([
        {"study": "kalman", "claim": "Under anisotropy EFGM recovers the motion better than linear FEM (Table 2)",
         "paper": "EFGM/FEM total mean 0.1189/0.1793 = 0.66",
         "ours": f"consistent formulation, paper's point, {n_seeds} seeds: {r2:.3f} +/- {c2:.3f}; paper formulation "
                 f"{p2:.3f} +/- {pc2:.3f}; condition grid: {verdict[2]}", "verdict": verdict[0]},
        {"study": "kalman", "claim": "Under isotropy EFGM and FEM are equal (Table 1)",
         "paper": "EFGM/FEM total mean 0.2298/0.2279 = 1.01",
         "ours": f"consistent formulation, paper's point, {n_seeds} seeds: {r1:.3f} +/- {c1:.3f}",
         "verdict": t1_verdict}], out / "claims.json")


def grid_settings(cfg, quick, backends):
    g = cfg["grid"]
    pick = lambda k: g[f"quick_{k}"] if quick else g[k]
    return {"snr_db": [float(s) for s in pick("snr_db")], "dilation": [float(d) for d in pick("dilation")],
            "interface": list(pick("interface")), "position": list(pick("position")),
            "formulations": list(g["formulations"]), "seeds": int(pick("seeds")),
            "calibration_seeds": 1 if quick else int(g["calibration_seeds"]),
            "oracle_seeds": 1 if quick else int(g["oracle_seeds"]),
            "q_grid": [float(q) for q in (g["quick_calibration_grid"] if quick else cfg["filter"]["calibration_grid"])],
            "paper_snr_db": float(cfg["measurement"]["snr_db"]), "backends": list(backends)}


def check_values(cfg):
    g = cfg["grid"]
    src = getattr(cfg, "source", "configuration")
    for key in ("interface", "quick_interface"):
        for v in g[key]:
            if v not in ("none", "nitsche"):
                raise configuration.ConfigError(f"{src}: key grid.{key} items must be \"none\" or \"nitsche\", got {v!r}")
    for key in ("position", "quick_position"):
        for v in g[key]:
            if v not in km.POSITIONS:
                raise configuration.ConfigError(f"{src}: key grid.{key} items must be one of "
                                                f"{', '.join(km.POSITIONS)}, got {v!r}")
    for v in g["formulations"]:
        if v not in km.FORMULATIONS:
            raise configuration.ConfigError(f"{src}: key grid.formulations items must be one of "
                                            f"{', '.join(km.FORMULATIONS)}, got {v!r}")
    for key in ("dilation", "quick_dilation", "snr_db", "quick_snr_db", "quick_calibration_grid"):
        if not g[key] or not all(np.isfinite(v) and (v > 0 or key.endswith("snr_db")) for v in g[key]):
            raise configuration.ConfigError(f"{src}: key grid.{key} must be a non-empty list of finite numbers"
                                            + ("" if key.endswith("snr_db") else " > 0"))
    for key in ("seeds", "quick_seeds", "calibration_seeds", "oracle_seeds"):
        if not (isinstance(g[key], int) and 1 <= g[key] <= configuration.MAX_SEEDS):
            raise configuration.ConfigError(f"{src}: key grid.{key} must be a whole number from 1 to "
                                            f"{configuration.MAX_SEEDS}, got {g[key]!r}")
    if float(cfg["measurement"]["snr_db"]) not in [float(s) for s in g["snr_db"]]:
        raise configuration.ConfigError(f"{src}: key grid.snr_db must include measurement.snr_db "
                                        f"({cfg['measurement']['snr_db']}), the paper's point")


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.kalman")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=configuration.seeds_count, default=None,
                        help=f"Monte Carlo seeds at the paper's point (1 to {configuration.MAX_SEEDS}; "
                             "default: config.toml)")
    parser.add_argument("--backend", nargs="+", default=["efgm", "fem"], choices=["efgm", "fem"])
    parser.add_argument("--jobs", type=configuration.jobs_count, default=2,
                        help=f"worker processes (1 to {configuration.MAX_JOBS}, default 2)")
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
    check_values(cfg)
    backends = sorted(set(args.backend))
    n_seeds = args.seeds or cfg["montecarlo"]["quick_seeds" if args.quick else "seeds"]
    grid = grid_settings(cfg, args.quick, backends)
    if not isinstance(qn, str):
        grid["q_grid"] = [float(qn)]                 # a fixed q: no calibration
    out = results_dir("kalman", args.quick)
    timings = {}
    t0 = time.perf_counter()
    published = pd.read_csv(HERE / "published" / "tables.csv", dtype={"frame": str})
    Lx, Ly = km.plate_size(cfg)
    gx, gy = np.meshgrid(np.linspace(0, Lx, 41), np.linspace(0, Ly, 21))
    dense = np.column_stack([gx.ravel(), gy.ravel()])
    truths, truth_stats = {}, {}
    for position in grid["position"]:
        truths[position], _, truth_stats = km.ground_truth(cfg, REPO / "results" / "_cache", dense, position)
    if "column" not in truths:
        truths["column"], _, truth_stats = km.ground_truth(cfg, REPO / "results" / "_cache", dense, "column")
    timings["ground_truth"] = time.perf_counter() - t0
    nodes = km.plate_nodes(cfg)
    edge = km.edge_node_index(cfg, nodes)
    todo = [t for t in kg.tasks(cfg, grid) if t["method"] in backends]
    t1 = time.perf_counter()
    results = configuration.run_in_pool([(kg.run_task, (dict(cfg), grid, t, truths, n_seeds)) for t in todo],
                                        args.jobs, "kalman models")
    timings["filters"] = time.perf_counter() - t1
    label = ["table", "method", "dilation", "interface", "position", "formulation", "snr_db"]
    per_seed = pd.DataFrame([r for res in results for r in res[0]])
    cells = pd.DataFrame([r for res in results for r in res[1]])
    sens = pd.DataFrame([r for res in results for r in res[3]])
    if not np.all(np.isfinite(per_seed[["total_mean", "total_sd"]].to_numpy())):
        print("error: non-finite errors in the Kalman study", file=sys.stderr)
        return 1
    paper_point = (per_seed.position == "column") & (per_seed.interface == "none") & \
        np.isclose(per_seed.snr_db, grid["paper_snr_db"]) & \
        ((per_seed.method == "fem") | np.isclose(per_seed.dilation, km.PAPER["dilation"]))
    at_paper = per_seed[paper_point].sort_values(label + ["seed", "estimate"])
    mc = montecarlo_table(at_paper, backends)
    write_csv(mc, out / "montecarlo.csv")
    write_csv(at_paper.drop(columns=["dilation", "interface", "position"]), out / "per_seed.csv")
    write_csv(cells.sort_values(label + ["estimate"]), out / "cells.csv")
    q_used = {}
    firsts = {}
    for task, res in zip(todo, results):
        if kg.is_paper_variant(task["variant"]):
            firsts[(task["table"], task["method"])] = res[2]
    for r in cells[(cells.position == "column") & (cells.interface == "none") & (cells.estimate == "filtered")
                   & np.isclose(cells.snr_db, grid["paper_snr_db"])
                   & ((cells.method == "fem") | np.isclose(cells.dilation, km.PAPER["dilation"]))].itertuples():
        q_used[(int(r.table), r.method, r.formulation)] = float(r.q)
    write_csv(pd.DataFrame([{"table": t, "method": m, "formulation": f, "q": q}
                            for (t, m, f), q in sorted(q_used.items())]), out / "process_noise.csv")
    if len(sens):
        sens = sens.sort_values(["table", "method", "formulation", "q"])
        write_csv(sens[["table", "method", "formulation", "q", "total_mean"]], out / "sensitivity_q.csv")
        figure_sensitivity(sens, q_used, out / "sensitivity_q")
    tables = {}
    for table in TABLES:
        errs = {m: firsts[(table, m)]["paper"] for m in backends if (table, m) in firsts and "paper" in firsts[(table, m)]}
        tables[table] = frame_table(errs, published, table)
        write_csv(tables[table], out / f"table{table}.csv")
    figure_errors(tables, published, out / "errors_per_frame")
    y0 = kg.measurements(truths["column"], edge, kg.noise_variance(truths["column"][:, edge, :], grid["paper_snr_db"]),
                         cfg["seed"])
    figure_fig7(cfg, truths["column"], y0, edge, out)
    write_time_series(cfg, truths["column"], firsts, out)
    base = baselines_table(cells, truths, edge, grid, n_seeds, cfg)
    write_csv(base, out / "baselines.csv")
    if backends == ["efgm", "fem"]:
        zero = {p: kg.zero_motion_error(t) for p, t in truths.items()}
        gt = grid_table(cells, per_seed, zero)
        write_csv(gt, out / "grid.csv")
        figure_grid(gt, out / "grid")
        verdict = verdict_table2(gt)
        write_readme(out, tables, mc, base, gt, verdict, cfg, n_seeds, args.quick, truth_stats, q_used)
    write_json(provenance(seed=cfg["seed"], parameters=cfg | {"seeds": n_seeds, "backends": backends,
                                                              "grid": grid}, timestamp=False), out / "provenance.json")
    timings["total"] = time.perf_counter() - t0
    write_json({"seconds": timings}, out / "timings.json")
    return 0
