"""Figures and ParaView files of the LV tracking study."""


import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from meshfree.imaging import volume  # noqa: E402
from studies.output import save_figure, write_pvd, write_vtu  # noqa: E402

FIG4_FRAMES = (1, 4, 7, 10, 13)          # the paper's Fig. 4
STYLE = {"truth": ("truth", "#2ca02c", "-"), "efgm": ("EFGM", "#d62728", "-"), "fem_p1": ("P1 FEM", "#1f77b4", "--"),
         "static": ("frame 1 held still", "0.5", ":"), "threshold": ("threshold + marching cubes", "#ff7f0e", "-.")}


def fig4_frames(n_frames, extra=None):
    """The paper's Fig. 4 frames that the run has (1-based; the quick run's first, middle and last otherwise),
    and ``extra`` (the frame of the largest deformation, which the paper's frames do not reach)."""
    frames = [k for k in FIG4_FRAMES if k <= n_frames]
    frames = frames if len(frames) >= 3 else [1, (n_frames + 1) // 2, n_frames]
    return sorted(set(frames) | ({int(extra)} if extra else set()))


def plane_segments(vertices, triangles, axis, value):
    """Segments (n, 2, 3) where the plane x[axis] = value cuts the triangles."""
    p = vertices[triangles]                                    # (nt, 3, 3)
    d = p[:, :, axis] - value
    out = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        cross = (d[:, i] * d[:, j]) < 0
        t = np.where(cross, d[:, i] / np.where(cross, d[:, i] - d[:, j], 1.0), np.nan)
        out.append(p[:, i] + t[:, None] * (p[:, j] - p[:, i]))
    pts = np.stack(out, 1)                                      # (nt, 3 edges, 3), NaN where no crossing
    ok = np.isfinite(pts[:, :, 0])
    two = ok.sum(1) == 2
    segs = [pts[k][ok[k]] for k in np.flatnonzero(two)]
    return np.array(segs).reshape(-1, 2, 3)


def fig4(cfg, truth, clean, grid, kept, snr, path):
    """Short-axis (top) and long-axis (bottom) slices at the Fig. 4 frames: the noisy image of the first seed
    at the paper's SNR, the true surfaces, and the EFGM and P1 surfaces."""
    frames = fig4_frames(truth.frames, truth.stats["end_systole_frame"])
    z_axis = grid.origin[2] + np.arange(grid.shape[2]) * grid.spacing[2]
    y_axis = grid.origin[1] + np.arange(grid.shape[1]) * grid.spacing[1]
    g = truth.geometry
    iz = int(np.argmin(np.abs(z_axis - 0.5 * (g.base_z - g.epi_axes[1]))))      # mid-ventricle slice
    iy = int(np.argmin(np.abs(y_axis)))
    ext_xy = [grid.origin[0] - grid.spacing[0] / 2, grid.origin[0] + (grid.shape[0] - 0.5) * grid.spacing[0],
              grid.origin[1] - grid.spacing[1] / 2, grid.origin[1] + (grid.shape[1] - 0.5) * grid.spacing[1]]
    ext_xz = ext_xy[:2] + [grid.origin[2] - grid.spacing[2] / 2, grid.origin[2] + (grid.shape[2] - 0.5) * grid.spacing[2]]
    fig, axes = plt.subplots(2, len(frames), figsize=(3.1 * len(frames), 6.4), squeeze=False)
    bodies = kept["bodies"]
    for col, frame in enumerate(frames):
        k = frame - 1
        image = kept["images"][k]
        surfaces = {"truth": truth.surface(k)}
        for m in ("efgm", "fem_p1"):
            if k < len(kept["efgm_vertices" if m == "efgm" else "fem_p1_vertices"]):
                surfaces[m] = (kept[f"{m}_vertices"][k], bodies[m])
        for row, (axis, value, sl, ext, dims) in enumerate(
                ((2, z_axis[iz], image[:, :, iz].T, ext_xy, (0, 1)), (1, y_axis[iy], image[:, iy, :].T, ext_xz, (0, 2)))):
            ax = axes[row, col]
            ax.imshow(sl, origin="lower", extent=ext, cmap="gray", vmin=-0.5, vmax=1.5, aspect="equal",
                      interpolation="nearest")
            for name, (v, tri) in surfaces.items():
                label, colour, ls = STYLE[name]
                segs = plane_segments(v, tri, axis, value)[:, :, dims]
                ax.add_collection(LineCollection(segs, colors=colour, linestyles=ls, linewidths=1.0,
                                                 label=label if (row, col) == (0, 0) else None))
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"frame {frame} ({truth.times[k]:.0f} ms)", fontsize=9)
        axes[0, 0].set_ylabel(f"short axis, z = {z_axis[iz]:.1f} mm", fontsize=8)
        axes[1, 0].set_ylabel(f"long axis, y = {y_axis[iy]:.1f} mm", fontsize=8)
    axes[0, 0].legend(loc="upper left", fontsize=6, framealpha=0.8)
    fig.suptitle(f"Fig. 4 analogue: the {snr:g} dB sequence (first seed), true and tracked surfaces; the last column "
                 f"is the smallest cavity (frame {truth.stats['end_systole_frame']})", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def error_per_frame(frames, snr, path):
    """Symmetric surface distance per frame at the paper's SNR: mean over the seeds (band: min to max), both
    methods and both baselines."""
    d = frames[(frames.snr_db == snr) & ~frames.failed.astype(bool)]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for m in ("efgm", "fem_p1", "static", "threshold"):
        g = d[d.method == m].groupby("frame").msd
        if not len(g):
            continue
        label, colour, ls = STYLE[m]
        mean = g.mean()
        ax.plot(mean.index, mean.values, ls, color=colour, label=label)
        ax.fill_between(mean.index, g.min().values, g.max().values, color=colour, alpha=0.15, linewidth=0)
    ax.set_xlabel("frame")
    ax.set_ylabel("symmetric surface distance (mm)")
    ax.set_title(f"Distance to the true surfaces per frame, {snr:g} dB (mean over seeds; band: their range)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _write_vtu(path, vertices, triangles):
    import meshio
    write_vtu(path, meshio.Mesh(np.asarray(vertices, dtype=np.float32), [("triangle", np.asarray(triangles))]))


def paraview(cfg, truth, kept, clean, grid, snr, folder):
    """Per frame the true surfaces and the EFGM and P1 ones (first seed at the paper's SNR) as .vtu, one .pvd
    time series per surface, and the noisy images of the Fig. 4 frames as .vti."""
    folder.mkdir(parents=True, exist_ok=True)
    series = {"truth": [], "efgm": [], "fem_p1": []}
    for k in range(truth.frames):
        t_ms = float(truth.times[k])
        v, tri = truth.surface(k)
        items = {"truth": (v, tri)}
        for m in ("efgm", "fem_p1"):
            if k < len(kept[f"{m}_vertices"]):
                items[m] = (kept[f"{m}_vertices"][k], kept["bodies"][m])
        for name, (vv, tt) in items.items():
            fname = f"{name}_{k + 1:03d}.vtu"
            _write_vtu(folder / fname, vv, tt)
            series[name].append((t_ms, fname))
    for name, entries in series.items():
        write_pvd(folder / f"{name}.pvd", entries)
    for frame in fig4_frames(truth.frames, truth.stats["end_systole_frame"]):
        volume.write_vti(folder / f"image_{frame:03d}.vti", kept["images"][frame - 1].astype(np.float32), grid)
        volume.write_vti(folder / f"clean_{frame:03d}.vti", clean[frame - 1].astype(np.float32), grid)
