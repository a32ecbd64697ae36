"""Figures and ParaView files of the LV motion study."""


import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from meshfree.fields import frame_strains  # noqa: E402
from studies.lv_motion import aha  # noqa: E402
from studies.output import save_figure, write_pvd, write_vtu  # noqa: E402

STYLE = {"efgm": ("EFGM", "#d62728", "-"), "fem_p1": ("P1 FEM", "#1f77b4", "--"),
         "zero_motion": ("zero motion", "0.5", ":"), "nearest": ("nearest measured (model-free)", "#ff7f0e", "-."),
         "efgm_noise_free": ("EFGM noise-free fit", "#d62728", ":"),
         "fem_p1_noise_free": ("P1 noise-free fit", "#1f77b4", ":"),
         "efgm_modes_only": ("EFGM, eigenmodes alone", "#d62728", "-."),
         "fem_p1_modes_only": ("P1, eigenmodes alone", "#1f77b4", "-."),
         "tracked": ("the tracker itself", "#9467bd", "-."),
         "truth": ("truth", "#2ca02c", "-")}
PROTOCOLS = {"a": "(a) true boundary displacements + noise", "b": "(b) boundary tracked through the images (EFGM tracker)"}
SHOWN_TRACKER = {"a": "", "b": "efgm"}       # protocol (b)'s figures show the EFGM tracker's boundary


def error_per_frame(frames, paper, stem):
    """Mean positional error per frame (mean over the seeds) at all vertices and mid-wall ones, per protocol
    at the paper's SNR."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for col, protocol in enumerate(("a", "b")):
        d = frames[(frames.protocol == protocol) & (frames.snr_db == paper)
                   & frames.tracker.isin(["", SHOWN_TRACKER[protocol]])]
        for row, (key, what) in enumerate((("error_mean", "all vertices"), ("interior_mean", "interior vertices"))):
            ax = axes[row, col]
            for method, (label, colour, ls) in STYLE.items():
                g = d[d.method == method].groupby("frame")[key].mean()
                if len(g):
                    ax.plot(g.index, g.values, ls, color=colour, label=label, lw=1.5)
            ax.set_title(f"{PROTOCOLS[protocol]}, {paper:g} dB: {what}", fontsize=9)
            ax.set_ylabel("positional error (mm)")
            ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("frame")
    axes[0, 0].legend(fontsize=7)
    save_figure(fig, stem)
    plt.close(fig)


def bullseyes(strain, paper, stem):
    """Figs. 9-10 analogue: end-systolic strain per AHA segment (mean over the seeds), truth, EFGM and P1,
    rows circumferential, longitudinal, radial; one panel set per protocol at the paper's SNR."""
    protocols = [p for p in ("a", "b") if ((strain.protocol == p) & (strain.snr_db == paper)).any()]
    fig, axes = plt.subplots(3, 3 * len(protocols), figsize=(4.2 * 3 * len(protocols) / 1.6, 9.5))
    axes = np.atleast_2d(axes)
    for p_i, protocol in enumerate(protocols):
        d = strain[(strain.protocol == protocol) & (strain.snr_db == paper)
                   & strain.tracker.isin(["", SHOWN_TRACKER[protocol]])]
        for c, comp in enumerate(aha.STRAIN_NAMES):
            dc = d[d.component == comp]
            truth = dc.groupby("segment").truth.first()
            lim = max(float(np.nanmax(np.abs(truth.values))), 1e-6)
            for j, (label, values) in enumerate((("truth", truth),
                                                 ("EFGM", dc[dc.method == "efgm"].groupby("segment").value.mean()),
                                                 ("P1", dc[dc.method == "fem_p1"].groupby("segment").value.mean()))):
                vals = np.full(aha.N_SEGMENTS, np.nan)
                idx = values.index.to_numpy(dtype=int) - 1
                vals[idx] = values.values
                ax = axes[c, 3 * p_i + j]
                aha.bullseye(ax, vals, title=f"({protocol}) {label}: {comp}", vmin=-lim, vmax=lim)
    fig.suptitle(f"End-systolic strain per AHA segment at {paper:g} dB (mean over the seeds; segment 17 excluded)",
                 fontsize=10)
    save_figure(fig, stem)
    plt.close(fig)


def trajectories(geometry, scene, kept, picks, stem):
    """Fig. 8 analogue: paths of the picked endocardial vertices over the cycle (seed 0, paper SNR), truth and
    both methods, over the true end-systolic endocardium."""
    protocols = [p for p in ("a", "b") if (p, "efgm") in kept]
    fig = plt.figure(figsize=(6 * len(protocols), 6))
    v = geometry.vertices
    tri = geometry.facets["endo"]
    es = v + scene.U[scene.es]
    for i, protocol in enumerate(protocols):
        ax = fig.add_subplot(1, len(protocols), i + 1, projection="3d")
        ax.plot_trisurf(es[:, 0], es[:, 1], es[:, 2], triangles=tri, color="0.85", alpha=0.25, lw=0)
        series = [("truth", scene.U)] + [(m, kept[(protocol, m)]) for m in ("efgm", "fem_p1") if (protocol, m) in kept]
        for name, disp in series:
            label, colour, ls = STYLE[name]
            pos = v[picks][None] + disp[:, picks]
            for j in range(len(picks)):
                ax.plot(pos[:, j, 0], pos[:, j, 1], pos[:, j, 2], ls, color=colour, lw=1.0,
                        label=label if j == 0 else None)
        ax.set_title(PROTOCOLS[protocol], fontsize=9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.legend(fontsize=7)
    save_figure(fig, stem)
    plt.close(fig)


def check_curve(check, stem, agreement):
    """The reduced filter against the full one on the coarse LV, per basis variant: the error excess over
    the full filter (the curve the mode counts are read from) and the errors vs the mode count."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for method in ("efgm", "fem_p1"):
        label, colour, ls = STYLE[method]
        for corrections, marker, what in ((True, "o", "+ corrections"), (False, "s", "modes only")):
            d = check[(check.method == method) & (check.corrections == corrections)].sort_values("modes")
            mfc = colour if corrections else "none"
            axes[0].plot(d.modes, d.error_excess, marker + ls, color=colour, mfc=mfc, label=f"{label}, {what}")
            axes[1].semilogx(d.modes, d.mean_error_reduced_mm, marker + ls, color=colour, mfc=mfc,
                             label=f"{label}, {what}")
        axes[1].axhline(float(check[check.method == method].mean_error_full_mm.iloc[0]), color=colour, ls=":",
                        label=f"{label} full filter")
    axes[0].axhline(agreement, color="k", lw=0.8, ls="--", label="allowed excess")
    axes[0].axhline(0.0, color="k", lw=0.5)
    axes[0].set_xscale("log")
    axes[0].set_yscale("symlog", linthresh=0.1)
    axes[0].set_ylabel("error excess over the full filter\nE_reduced / E_full - 1 (frames after the first)")
    axes[1].set_ylabel("mean positional error vs truth (mm)")
    for ax in axes:
        ax.set_xlabel("eigenmodes")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    save_figure(fig, stem)
    plt.close(fig)


def paraview(geometry, scene, recs, kept, kept_V, folder, stride=1):
    """One .vtu per frame of the phantom's tetrahedra (protocol (a), paper SNR, seed 0) for every ``stride``-th
    frame from the first, end-systole and the last: point data the true and recovered displacements and the
    errors, cell data the strain components in the cardiac frame (truth, EFGM, P1); one .pvd time series."""
    import meshio
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("lv_motion_*.vtu"):         # a previous run's frames (the results folder is staged
        old.unlink()                                   # from a copy of the last one)
    v = geometry.vertices.astype(np.float32)
    cells = [("tetra", np.asarray(geometry.cells, dtype=np.int32))]
    entries = []
    F = len(scene.U)
    methods = [m for m in ("efgm", "fem_p1") if ("a", m) in kept]
    Vs = {m: kept_V[("a", m)] for m in methods if ("a", m) in kept_V}
    for k in sorted(set(range(0, F, int(stride))) | {scene.es, F - 1}):
        point = {"u_truth": scene.U[k].astype(np.float32)}
        cell = {}
        e_true = frame_strains(scene.frame, scene.exact_cells.gradient(k))
        for c, name in enumerate(("Ecc", "Ell", "Err")):
            cell[f"{name}_truth"] = [e_true[:, c].astype(np.float32)]
        for m in methods:
            point[f"u_{m}"] = kept[("a", m)][k].astype(np.float32)
            point[f"error_{m}"] = np.linalg.norm(kept[("a", m)][k] - scene.U[k], axis=1).astype(np.float32)
            if m in Vs:
                e = frame_strains(scene.frame, recs[m].gradients(Vs[m][k]))
                for c, name in enumerate(("Ecc", "Ell", "Err")):
                    cell[f"{name}_{m}"] = [e[:, c].astype(np.float32)]
        name = f"lv_motion_{k + 1:03d}.vtu"
        write_vtu(folder / name, meshio.Mesh(v, cells, point_data=point, cell_data=cell))
        entries.append((float(scene.truth.times[k]), name))
    write_pvd(folder / "lv_motion.pvd", entries)
