"""The reduced filter against the full filter on a coarse LV.

On a coarse mesh of the same shell (``check.mesh_size``) the full filter (meshfree.tracking.kalman, dense,
the state [V; V'; f] of 3n) is affordable. Both see protocol (a) at the paper's SNR (seed 0) over the
first ``check.frames`` frames (the contraction) and the same prior (the full prior v I, projected onto the
basis for the reduced one). The force noise is the full filter's likelihood choice on the calibration draw
(the best of the value the largest ordinary basis calibrates over the grid, a tenth and ten times it; in
quick runs that value, unchecked), and every reduced filter uses the same value, so the difference is the
truncation alone. The mode count ``n - check.all_but`` is nearly the complete basis, where the two must
agree. Per mode count and basis variant: the largest over the frames of the mean positional distance
between the two filters' estimates at the nodes, absolute and relative to the full filter's own mean error
in that frame; each filter's own error against the truth; the reduced filter's error excess over the full
filter's, E_r / E_f - 1 with the errors averaged over the frames after the first (``error_excess``: the
curve the study's mode counts are read from, :func:`choose`), and its largest per-frame value. The check
scores against the truth of the same cycle the study recovers (on the coarse mesh, with its own noise
draw), so a count read from it is tuned with knowledge the filter would not have in practice.
"""

import time

import numpy as np

from meshfree.tracking import statespace
from meshfree.tracking.kalman import kalman_filter
from studies.lv_motion import model as model_module
from studies.lv_motion import truth as exact_module
from studies.config import ConfigError
from studies.lv_tracking import truth as tracking_truth


def run(tcfg, cfg, quick, truth, cache_dir, progress=None):
    """(rows of the check table, one per method, basis variant and mode count; rows per frame of the same
    runs and of the full filter: each filter's error and the reduced one's distance from the full one)."""
    c = cfg["check"]
    mesh_size = c["quick_mesh_size"] if quick else c["mesh_size"]
    modes = list(tracking_truth.pick(c, "modes", quick))
    dt = float(truth.times[1] - truth.times[0])
    rows, per_frame = [], []
    fcfg = cfg["filter"]
    for method in model_module.METHODS:
        rec = model_module.Recovery(tcfg, cfg, method, mesh_size, dt)
        geo = rec.geometry
        n = rec.n
        complete = n - c["all_but"]
        if complete < 1 or min(modes) >= complete:
            raise ConfigError(f"{cfg.source}: key check.modes must hold counts below the coarse LV's dofs less "
                              f"check.all_but ({complete}), got {modes}")
        modes_m = sorted({k for k in modes if k < complete} | {complete})
        exact = exact_module.evaluate(tcfg, quick, truth, geo.vertices, cache_dir)
        U = exact.displacements()
        frames = int(tracking_truth.pick(c, "frames", quick))
        if frames > 0:                         # the first frames: the contraction, where the motion is
            U = U[:frames]
        nodes = model_module.surface_nodes(geo)
        z = U[:, nodes].reshape(len(U), -1)
        sigma2 = boundary_variance(z, cfg["boundary"]["paper_snr_db"])
        y = z + np.sqrt(sigma2) * noise(cfg, "boundary", cfg["boundary"]["paper_snr_db"], 0).standard_normal(z.shape)
        y_cal = z + np.sqrt(sigma2) * noise(cfg, "boundary", cfg["boundary"]["paper_snr_db"],
                                            fcfg["calibration_seed"]).standard_normal(z.shape)
        H = rec.measurement_matrix(nodes)
        rec.set_basis(modes_m[-2])                 # the largest ordinary basis
        s, _, _ = rec.calibrate(H, sigma2, y_cal, fcfg["force_noise_grid"], fcfg["initial_variance"])
        # the full filter, its force noise calibrated by its own likelihood around the reduced filter's
        mdl = rec.model
        start = time.perf_counter()
        unit = statespace.with_force_state(statespace.discretize(mdl.M, mdl.C, rec.Kt, dt), 1.0)
        Hf = np.hstack([H.toarray(), np.zeros((H.shape[0], 2 * n))])
        v = fcfg["initial_variance"]
        Rf = sigma2 * np.eye(H.shape[0])

        def full(force, data, loglik=False):
            return kalman_filter(data, unit.A, Hf, force * unit.Q, Rf, np.zeros(3 * n), v * np.eye(3 * n),
                                 return_loglik=loglik)
        local = [s] if quick else [s / 10.0, s, 10.0 * s]
        s_full = local[int(np.argmax([full(x, y_cal, True)[2] for x in local]))] if len(local) > 1 else s
        mf = full(s_full, y)[0]
        full_seconds = (time.perf_counter() - start) / (len(local) + 1 if len(local) > 1 else 1)
        full_nodes = rec.at_nodes(mf[:, :n])
        full_err = np.linalg.norm(full_nodes - U, axis=2).mean(1)
        per_frame += [{"method": method, "basis": "full", "modes": int(n), "frame": k + 1,
                       "error_mm": float(full_err[k]), "difference_mm": 0.0} for k in range(len(U))]
        for suffix, corrections in model_module.VARIANTS:
            for k in modes_m:
                rec.set_basis(k, corrections)
                start = time.perf_counter()
                V = rec.filter(H, sigma2, y, s_full, v)
                seconds = time.perf_counter() - start
                diff = np.linalg.norm(rec.at_nodes(V) - full_nodes, axis=2).mean(1)
                err = np.linalg.norm(rec.at_nodes(V) - U, axis=2).mean(1)
                rel = diff[1:] / full_err[1:]
                excess = (err[1:] - full_err[1:]) / full_err[1:]
                per_frame += [{"method": method, "basis": "corrections" if corrections else "modes_only",
                               "modes": int(k), "frame": j + 1, "error_mm": float(err[j]),
                               "difference_mm": float(diff[j])} for j in range(len(U))]
                rows.append({"method": method, "corrections": corrections, "nodes": int(len(geo.vertices)),
                             "dofs": int(n), "modes": int(k), "near_complete": bool(k == complete),
                             "states": int(3 * rec.r), "last_mode_period_ms": rec.mode_period_ms(k),
                             "force_noise": s_full, "largest_basis_force_noise": s, "full_states": int(3 * n),
                             "max_difference_mm": float(diff.max()), "max_relative_difference": float(rel.max()),
                             "max_error_excess": float(excess.max()),
                             "error_excess": float(err[1:].mean() / full_err[1:].mean() - 1.0),
                             "mean_error_reduced_mm": float(err.mean()),
                             "mean_error_full_mm": float(full_err.mean()), "reduced_seconds": seconds,
                             "full_seconds": full_seconds})
                if progress is not None:
                    progress.update(1)
    return rows, per_frame


def choose(check, agreement):
    """The mode count per basis variant read off the check curve, one count for both models (the same effort):
    per model the smallest count tried (the near-complete one aside) whose reduced filter's positional error,
    averaged over the frames after the first, exceeds the full filter's by at most ``agreement`` (relative),
    and of the two models' counts the larger. Returns ({suffix: modes}, {suffix: {method: met}}): where no
    count meets it for a model, its largest count tried stands in, with met False."""
    choice, met = {}, {}
    for suffix, corrections in model_module.VARIANTS:
        counts, met[suffix] = [], {}
        for method in model_module.METHODS:
            d = check[(check.method == method) & (check.corrections == corrections) & ~check.near_complete]
            d = d.sort_values("modes")
            ok = d[d.error_excess <= agreement]
            counts.append(int((ok if len(ok) else d).modes.iloc[0 if len(ok) else -1]))
            met[suffix][method] = bool(len(ok))
        choice[suffix] = max(counts)
    return choice, met


def boundary_variance(z, snr_db):
    """sigma^2 = mean(z^2) / 10^(SNR/10) over every measured value of every frame (the 2D study's)."""
    return float(np.mean(z ** 2) / 10 ** (snr_db / 10))


def noise(cfg, protocol, snr_db, seed):
    """The noise generator of a protocol (a) draw."""
    tag = {"boundary": 1, "images": 2}[protocol]
    return np.random.default_rng([int(cfg["seed"]), tag, int(round(1000 * snr_db)) % 2 ** 32, int(seed)])
