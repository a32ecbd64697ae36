"""Figures of the snake study: the Fig. 3 analogue, the deformation sweep and the collapse diagnosis."""

import numpy as np

from studies.output import save_figure

COLOURS = {"efgm": "tab:orange", "fem_p1": "tab:red"}
NAMES = {"efgm": "EFGM", "fem_p1": "linear FEM"}
VARIANT_STYLE = {"gvf": ("-", "o", "GVF"), "pressure": ("--", "s", "GVF + hole pressure")}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def fig3(image, rows, title, out):
    """Grid of panels over the image: rows [(row title, {method: ((inner, outer), caption)})], columns FEM, EFGM."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(rows), 2, figsize=(10, 4.3 * len(rows)), squeeze=False)
    for i, (row_title, panels) in enumerate(rows):
        for j, method in enumerate(("fem_p1", "efgm")):
            ax = axes[i, j]
            ax.imshow(image, cmap="gray")
            (cin, cout), caption = panels[method]
            for c in (cin, cout):
                cc = np.vstack([c, c[:1]])
                ax.plot(cc[:, 0], cc[:, 1], color=COLOURS[method], lw=1.5)
            ax.set_title(f"{NAMES[method]}: {row_title}\n{caption}", fontsize=8)
            ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)


def sweep(cells, paired, baselines, noise, out):
    """Symmetric mean distance (mean and interval over the noise draws) and the fraction of degenerate runs
    against the deformation, one column per target, at one noise level; the initial contour's score and
    scikit-image's (outer boundary only) beside."""
    plt = _pyplot()
    sub = cells[cells.noise_db.astype(str) == str(noise)]
    targets = list(dict.fromkeys(sub.target))
    fig, axes = plt.subplots(2, len(targets), figsize=(3.3 * len(targets), 6.2), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": [2, 1]})
    for j, target in enumerate(targets):
        top, bottom = axes[0, j], axes[1, j]
        b = baselines[baselines.target == target]
        top.plot(b.deformation, b.mean_dist, ":", color="0.5", marker="o", mfc="none", label="no motion (initial contour)")
        for variant in dict.fromkeys(sub.variant):
            ls, marker, vname = VARIANT_STYLE[variant]
            for method in ("efgm", "fem_p1"):
                d = sub[(sub.target == target) & (sub.variant == variant) & (sub.method == method)]
                if d.empty:
                    continue
                label = f"{NAMES[method]}, {vname}"
                lower = np.minimum(d.mean_dist_ci, 0.9 * d.mean_dist)          # a log axis: keep bars above 0
                top.errorbar(d.deformation, d.mean_dist, yerr=[lower, d.mean_dist_ci], ls=ls, marker=marker, ms=4,
                             color=COLOURS[method], capsize=2, label=label)
                bottom.plot(d.deformation, d.degenerate / d.runs, ls=ls, marker=marker, ms=4, color=COLOURS[method])
        d = paired[(paired.noise_db.astype(str) == str(noise)) & (paired.target == target) & (paired.variant == "gvf")]
        if "skimage_outer_mean_dist" in d:
            top.plot(d.deformation, d.skimage_outer_mean_dist, "^:", color="tab:blue", ms=4,
                     label="scikit-image (outer boundary only)")
        top.set_title(f"{target} target, {noise} dB", fontsize=9)
        top.set_yscale("log")
        top.grid(alpha=0.3)
        bottom.set_ylim(-0.05, 1.05)
        bottom.grid(alpha=0.3)
        bottom.set_xlabel("deformation d of the initial annulus (px)")
    axes[0, 0].set_ylabel("symmetric mean boundary distance (px)")
    axes[1, 0].set_ylabel("fraction of runs degenerate\n(collapsed or past the edge)")
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    save_figure(fig, out)


def collapse(traces, diagnosis, true_radius, title, out):
    """Left and middle: the inner contour's equivalent radius and its centroid's offset from the hole centre
    along the evolution (first noise draw); right: the final equivalent radius per diagnosis configuration
    (mean over the draws, each draw a dot)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4), gridspec_kw={"width_ratios": [1, 1, 1.3]})
    for (config, method), d in traces.groupby(["configuration", "method"], sort=False):
        ls = "-" if config == "as in the study" else "--"
        label = f"{NAMES[method]}, {config}"
        axes[0].plot(d.iteration, d.inner_equivalent_radius, ls, color=COLOURS[method], label=label)
        axes[1].plot(d.iteration, d.inner_centroid_offset, ls, color=COLOURS[method], label=label)
    axes[0].axhline(true_radius, color="0.5", ls=":", label="true hole")
    axes[0].set_ylabel("inner contour: equivalent radius sqrt(area / pi) (px)")
    axes[1].set_ylabel("inner contour: centroid offset from the hole centre (px)")
    for ax in axes[:2]:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    configs = list(dict.fromkeys(diagnosis.configuration))
    y = np.arange(len(configs))
    for k, method in enumerate(("efgm", "fem_p1")):
        d = diagnosis[diagnosis.method == method]
        for i, c in enumerate(configs):
            v = d[d.configuration == c].inner_equivalent_radius.clip(upper=2 * true_radius)
            axes[2].plot(v, np.full(len(v), i + 0.15 * (k - 0.5)), ".", color=COLOURS[method], alpha=0.5)
            axes[2].plot([v.mean()], [i + 0.15 * (k - 0.5)], "|", color=COLOURS[method], ms=12, mew=2,
                         label=NAMES[method] if i == 0 else None)
    axes[2].axvline(true_radius, color="0.5", ls=":")
    axes[2].set_xlim(0, 2 * true_radius)           # larger values (a contour blown past the edge) at the right edge
    axes[2].set_yticks(y, configs, fontsize=7)
    axes[2].invert_yaxis()
    axes[2].set_xlabel(f"final inner equivalent radius (px; beyond {2 * true_radius:g} drawn at {2 * true_radius:g})")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, out)
