"""The extremes study's figures, one per sweep (PNG and PDF); failed runs are marked x on the knob axis."""

import numpy as np

from studies.output import save_figure


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out):
    fig.subplots_adjust(wspace=0.32)
    save_figure(fig, out)


STYLES = ["o-", "s--", "^-.", "v:", "D-", "P--", "X-.", "*:"]
# axis labels of the table columns the figures plot (in words, with units where there are units)
LABELS = {"alpha_factor": "penalty factor α / (E/h)", "energy_error": "relative energy error",
          "l2_error": "relative L2 displacement error",
          "bc_error": "relative L2 displacement error on the clamped edge",
          "system_cond": "condition number of the matrix solved",
          "moment_cond_max": "largest MLS moment-matrix condition",
          "cg_iterations": "CG iterations", "cg_difference": "relative difference to direct solve",
          "dilation": "dilation (support / node spacing)", "zero_energy_ratio": "zero-energy ratio of the softest mode",
          "min_neighbours": "minimum neighbour count", "mean_neighbours": "mean nodes per quadrature point",
          "tau": "snake time step τ", "iterations": "snake iterations",
          "filtered_error": "filtered position error (plate units)"}
PENALTY_COND = "condition number of K + K^b"


def _mark_failures(ax, x):
    if len(x):
        ax.plot(x, np.full(len(x), 0.03), "x", color="k", ms=8, mew=1.5, transform=ax.get_xaxis_transform(),
                clip_on=False)


def _curves(ax, df, x, y, by, logx=True, logy=True, styles=None):
    """One curve per group; failed runs (and -1 = n/a values) are left out, failures marked x on the axis."""
    plotted = False
    for i, (name, d) in enumerate(df.groupby(by, sort=True)):
        d = d.sort_values(x)
        good = d[~d.failed & (d[y] > 0)]
        style = (styles or {}).get(name, STYLES[i % len(STYLES)])
        ax.plot(good[x], good[y], style, ms=4, label=str(name))
        plotted |= len(good) > 0
        _mark_failures(ax, d[d.failed][x].to_numpy(dtype=float))
    if logx and (df[x] > 0).any():
        ax.set_xscale("log")
    if logy and plotted:
        ax.set_yscale("log")
    ax.set_xlabel(LABELS.get(x, x))
    ax.set_ylabel(LABELS.get(y, y))
    ax.grid(True, which="both", alpha=0.3)


def figure_penalty(df, out):
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    pen = df[df.constraint == "penalty"]
    refs = df[df.constraint != "penalty"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, y in zip(axes.ravel(), ("l2_error", "bc_error", "energy_error", "system_cond")):
        _curves(ax, pen, "alpha_factor", y, "method")
        for i, (_, r) in enumerate(refs[~refs.failed].iterrows()):
            if r[y] > 0:
                ax.axhline(r[y], color=colors[(i + 3) % len(colors)], ls=":", lw=1.2, label=f"{r.method} (no alpha)")
        ax.set_xlabel(LABELS["alpha_factor"])
        if y == "system_cond":
            ax.set_ylabel(PENALTY_COND)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=7, bbox_to_anchor=(0.5, -0.04))
    fig.suptitle("Penalty alpha on the cantilever (h = 2): error window and conditioning (x = failed)", fontsize=10)
    _save(fig, out)


def _against_incompressibility(df, out, columns, title, mark=None):
    """Three panels of ``columns`` against 0.5 - nu (reversed: towards incompressibility), one curve per
    method; ``mark(ax, d, y)`` adds to each panel."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    d = df.assign(incompressibility=0.5 - df.nu)
    for ax, y in zip(axes, columns):
        _curves(ax, d, "incompressibility", y, "method")
        if mark is not None:
            mark(ax, d, y)
        ax.invert_xaxis()
        ax.set_xlabel("0.5 - Poisson's ratio ν")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    _save(fig, out)


def figure_poisson(df, out):
    _against_incompressibility(df, out, ("energy_error", "l2_error", "system_cond"),
                               "Plane-strain cantilever towards incompressibility (volumetric locking)")


def figure_cg(df, out):
    def fallbacks(ax, d, y):
        back = d[~d.failed & d.fallback.astype(bool) & (d[y] > 0)]
        if len(back):
            ax.plot(back.incompressibility, back[y], "o", ms=9, mfc="none", color="k", label="CG fell back to direct")
    _against_incompressibility(df, out, ("cg_iterations", "energy_error", "cg_difference"),
                               "CG (multigrid, stall rule, direct fallback) on the plane-strain cantilever towards "
                               "incompressibility", mark=fallbacks)


def figure_dilation(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, y in zip(axes, ("energy_error", "moment_cond_max", "system_cond")):
        _curves(ax, df, "dilation", y, "method", logx=False)
        if y == "system_cond":
            ax.set_ylabel(PENALTY_COND)
    axes[0].legend(fontsize=7)
    fig.suptitle("EFGM support dilation, adaptive growth off (fixed) and on; x = failed run", fontsize=10)
    _save(fig, out)


def figure_quadrature(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, y in zip(axes, ("energy_error", "l2_error", "zero_energy_ratio")):
        _curves(ax, df, "points_per_node", y, "method")
        ax.set_xlabel("quadrature points per node")
    axes[2].axhline(1e-9, color="k", ls=":", lw=1, label="solver.zero_energy_ratio")
    axes[0].legend(fontsize=7)
    fig.suptitle("EFGM background quadrature from under- to over-integration (x = failed: the count or "
                 "zero-energy check)", fontsize=10)
    _save(fig, out)


def figure_min_neighbours(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, y in zip(axes, ("energy_error", "mean_neighbours")):
        _curves(ax, df, "min_neighbours", y, "method", logx=False, logy=(y == "energy_error"))
    axes[0].legend(fontsize=7)
    fig.suptitle("Adaptive supports with a minimum neighbour count", fontsize=10)
    _save(fig, out)


def figure_irregularity(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (kind, knob) in zip(axes, (("jitter", "jitter"), ("graded", "grading"), ("hole", "hole_radius"))):
        d = df[df.kind == kind]
        if kind == "jitter":       # worst seed per setting; failed if any seed failed
            d = d.groupby(["method", "jitter"], as_index=False).agg(energy_error=("energy_error", "max"),
                                                                    failed=("failed", "any"))
        _curves(ax, d, knob, "energy_error", "method", logx=False)
        ax.set_title(kind + (" (worst seed)" if kind == "jitter" else ""), fontsize=9)
    axes[0].set_xlabel("node jitter (fraction of the spacing h)")
    axes[1].set_xlabel("grading exponent g (x = L s^g)")
    axes[2].set_xlabel("hole radius (h = 2)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Irregular node sets on the cantilever; x = failed run", fontsize=10)
    _save(fig, out)


def figure_scale_offset(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, problem in zip(axes, ("cantilever", "patch")):
        d = df[df.problem == problem].copy()
        d["offset_plot"] = d.offset.where(d.offset > 0, 1.0)       # offset 0 drawn at 1 on the log axis
        d["curve"] = d.method + ", scale " + d.scale.map(lambda s: f"{s:g}")
        _curves(ax, d, "offset_plot", "l2_error", "curve")
        ax.set_xlabel("offset of both coordinates (0 drawn at 1)")
        ax.set_title(f"{problem}: relative L2 error", fontsize=9)
        ax.legend(fontsize=6)
    fig.suptitle("Translated and scaled problems (the errors should not change)", fontsize=10)
    _save(fig, out)


def figure_snake(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    _curves(axes[0], df, "tau", "mean_dist", "method")
    _curves(axes[1], df.assign(iterations=df.iterations.astype(float)), "tau", "iterations", "method")
    axes[0].set_ylabel("mean contour distance (px)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Elastic GVF snake: time step tau up to divergence (x = diverged; 1500 iterations = not converged)",
                 fontsize=10)
    _save(fig, out)


def figure_kalman(df, out):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    d1 = df[df.q_factor == 1.0]
    _curves(axes[0], d1, "snr_db", "filtered_error", "method", logx=False)
    axes[0].axhline(d1.zero_motion_error.iloc[0], color="0.5", ls=":", label="zero-motion estimate")
    axes[0].invert_xaxis()
    axes[0].set_xlabel("measurement SNR (dB)")
    axes[0].set_title("q = q_ref", fontsize=9)
    axes[0].legend(fontsize=7)
    snrs = sorted(set(df.snr_db), reverse=True)
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(snrs)))
    for ax, method in zip(axes[1:], ("efgm", "fem")):
        for color, snr in zip(colors, snrs):
            d = df[(df.method == method) & (df.snr_db == snr)].sort_values("q_factor")
            good = d[~d.failed]
            ax.loglog(good.q_factor, good.filtered_error, "o-", color=color, ms=4, label=f"{snr:g} dB")
            _mark_failures(ax, d[d.failed].q_factor.to_numpy(dtype=float))
        ax.set_xlabel("process-noise factor q / q_ref")
        ax.set_ylabel(LABELS["filtered_error"])
        ax.set_title(f"{method.upper()}: process-noise mismatch", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle("Kalman motion recovery (anisotropic model constraint): SNR and process-noise mismatch", fontsize=10)
    _save(fig, out)


FIGURES = {"penalty": figure_penalty, "poisson": figure_poisson, "cg": figure_cg, "dilation": figure_dilation,
           "min_neighbours": figure_min_neighbours, "quadrature": figure_quadrature, "irregularity": figure_irregularity,
           "scale_offset": figure_scale_offset, "snake_tau": figure_snake, "kalman": figure_kalman}
