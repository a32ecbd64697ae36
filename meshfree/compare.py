"""The speed-accuracy trade on a user's own scene: each backend solved on a ladder of spacings.

Every backend gets the same pipeline, timed the same way: the scene with the level's spacing, then
``solve`` (node generation or meshing, discretisation, assembly, solve), wall time of the whole call in
this process after one untimed warm-up solve of the coarsest level (imports, form compilation), peak
resident memory of the call (which includes the process's baseline: the FEM backend's libraries). Errors are measured the same way for every backend, at
one fixed set of points inside the domain (``Domain.sample_points``): the relative RMS error of the
displacement and of the strain, against the scene's ``[exact]`` displacement when it has one, else against
a reference solve (FEM P2 at half the finest spacing), which the table names.
"""

import time

import numpy as np

from . import backend
from .errors import SceneError
from .results import reset_rss_high_water, rss_high_water_mb

DEFAULT_BACKENDS = ("efgm", "fem:1")
SAMPLE_POINTS = 2000


def parse_backend(text):
    """("efgm", None) or ("fem", degree) from "efgm", "fem", "fem:1", "fem:2"; SceneError otherwise."""
    name, _, degree = text.partition(":")
    if name == "efgm" and not degree:
        return "efgm", None
    if name == "fem" and degree in ("", "1", "2"):
        return "fem", int(degree or 1)
    raise SceneError(f"unknown backend {text!r}: use efgm, fem:1 or fem:2", key="--backends")


def scene_at(scene, spacing, degree=None):
    """The scene with another spacing (and FEM degree)."""
    overrides = {"spacing": spacing}
    if degree is not None:
        overrides["degree"] = degree
    return scene.with_overrides(**overrides)


def _fields(result, points):
    u = result.displacement(points)
    e = result.strain(points)
    return u, e


def _relative_rms(a, b):
    scale = np.sqrt(np.mean(np.sum(np.reshape(b, (len(b), -1)) ** 2, axis=1)))
    diff = np.sqrt(np.mean(np.sum(np.reshape(a - b, (len(b), -1)) ** 2, axis=1)))
    return float(diff / scale) if scale > 0 else float("nan")


def reference_fields(scene, spacing, points):
    """(displacement, strain, source) at points: the scene's exact solution, else FEM P2 at ``spacing``."""
    if scene.exact is not None:
        u = scene.exact(points)
        h = 1e-6 * float(np.max(np.ptp(points, axis=0)))
        grads = np.empty((len(points), scene.dim, scene.dim))
        for j in range(scene.dim):                   # central differences of the exact field (smooth)
            step = np.zeros(scene.dim)
            step[j] = h
            grads[:, :, j] = (scene.exact(points + step) - scene.exact(points - step)) / (2 * h)
        return u, 0.5 * (grads + np.swapaxes(grads, 1, 2)), "exact"
    result = backend("fem").solve(scene_at(scene, spacing, 2))
    u, e = _fields(result, points)
    return u, e, f"fem:2 at spacing {spacing:g}"


def compare(scene, backends=DEFAULT_BACKENDS, levels=3, progress=None):
    """Rows (dicts) of the comparison: backend, level, spacing, n_nodes, dofs, nnz, seconds, peak_mb,
    displacement_error, strain_error, reference. ``progress(text)`` is called before each solve."""
    if scene.geometry["kind"] == "gmsh":
        raise SceneError("a gmsh file scene's mesh size is set in its file, so spacing cannot refine it; "
                         "compare needs an analytic geometry", key="geometry.kind", source=scene.source)
    if scene.geometry["kind"] == "lv_ellipsoid":
        raise SceneError("the LV phantom's mesh size is geometry.mesh_size, so spacing cannot refine it; "
                         "compare needs an analytic geometry (compare mesh_size values by hand)",
                         key="geometry.kind", source=scene.source)
    if not 1 <= int(levels) <= 8:
        raise SceneError(f"levels must be 1 to 8, got {levels}", key="--levels")
    parsed = [parse_backend(b) for b in backends]
    h0 = scene.discretization["spacing"]
    spacings = [h0 / 2 ** k for k in range(int(levels))]
    points = scene.domain.sample_points(SAMPLE_POINTS)
    if progress:
        progress("reference")
    ref_u, ref_e, source = reference_fields(scene, spacings[-1] / 2, points)
    rows = []
    for name, degree in parsed:
        label = name if degree is None else f"{name}:{degree}"
        backend(name).solve(scene_at(scene, spacings[0], degree))      # warm-up (imports, JIT), not timed
        for level, h in enumerate(spacings):
            if progress:
                progress(f"{label} level {level} (spacing {h:g})")
            sc = scene_at(scene, h, degree)
            reset_rss_high_water()
            start = time.perf_counter()
            result = backend(name).solve(sc)
            seconds = time.perf_counter() - start
            peak = rss_high_water_mb()
            u, e = _fields(result, points)
            rows.append({"backend": label, "level": level, "spacing": h, "n_nodes": int(result.stats["n_nodes"]),
                         "dofs": int(result.stats["dofs"]), "nnz": int(result.stats.get("nnz", -1)),
                         "seconds": seconds, "peak_mb": peak, "displacement_error": _relative_rms(u, ref_u),
                         "strain_error": _relative_rms(e, ref_e), "reference": source})
    return rows


def figure(rows, path_stem, title):
    """Error against DOFs and against wall time, one line per backend (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for label in dict.fromkeys(r["backend"] for r in rows):
        rr = [r for r in rows if r["backend"] == label]
        for ax, x in zip(axes, ("dofs", "seconds")):
            ax.loglog([r[x] for r in rr], [r["displacement_error"] for r in rr], "o-", label=f"{label} displacement")
            ax.loglog([r[x] for r in rr], [r["strain_error"] for r in rr], "s--", label=f"{label} strain", ms=4)
    axes[0].set_xlabel("degrees of freedom")
    axes[1].set_xlabel("wall time of the solve (s)")
    for ax in axes:
        ax.set_ylabel(f"relative RMS error (vs {rows[0]['reference']})")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.savefig(f"{path_stem}.png", dpi=150, metadata={"Software": None})
    plt.close(fig)
