"""3D LV motion recovery and strain from boundary data: the reduced-order Kalman filter with EFGM and P1.

Steps: the LV tracking study's ground-truth cycle (cached) evaluated exactly at the phantom's vertices and
cell centroids (studies.lv_motion.truth); the reduced filter against the full one on a coarse LV
(studies.lv_motion.check); per model and basis the mode count read off that check; protocol (a), the true
boundary displacements plus noise, per SNR and seed; protocol (b), the boundary motion tracked through the
LV tracking study's images, per seed; then tables, figures, ParaView files and the README
(studies.lv_motion.report).
"""

import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from tqdm import tqdm

from meshfree.errors import NumericalError
from meshfree.fields import frame_strains
from meshfree.tracking.kalman import KalmanError
from meshfree.provenance import provenance
from studies import config as configuration
from studies.lv_motion import aha, check, figures, report
from studies.lv_motion import model as model_module
from studies.lv_motion import truth as exact_module
from studies.lv_tracking import images as tracking_images
from studies.lv_tracking import study as tracking_study
from studies.lv_tracking import tracking
from studies.lv_tracking import truth as tracking_truth
from studies.output import REPO, results_dir, write_csv, write_json

HERE = Path(__file__).resolve().parent
CACHE = REPO / "results" / "_cache"
TRACKING_CONFIG = HERE.parent / "lv_tracking" / "config.toml"
METHODS = model_module.METHODS
VARIANTS = model_module.VARIANTS


# ----------------------------------------------------------------------------------------------- protocol (b)
def track_task(tcfg, quick, snr_db, seed):
    """The LV tracking study's tracker on one noisy sequence: per method the tracked displacement of every
    phantom vertex per frame (F, nv, 3), or None with the reason of the failure."""
    truth = tracking_truth.compute(tcfg, quick, CACHE)
    grid = tracking_images.image_grid(tcfg, truth)
    clean = tracking_study.clean_sequence(tcfg, quick, truth, grid, 1)
    disp = {m: [] for m in METHODS}
    reasons = {m: "" for m in METHODS}
    bodies = {}
    for k, _image, bodies, states in tracking.track(tcfg, quick, truth, clean, grid, snr_db, seed):
        for m in METHODS:
            U, _, _, reason = states[m]
            if reason is not None:
                reasons[m] = reasons[m] or f"frame {k + 1}: {reason}"
                continue
            disp[m].append(bodies[m].P_vertices @ U.reshape(-1, 3))
    out = {m: (np.stack(disp[m]) if not reasons[m] else None) for m in METHODS}
    return {"snr_db": snr_db, "seed": seed, "displacement": out, "reasons": reasons,
            "seconds": {m: bodies[m].seconds for m in METHODS}}


def run_tracking(tcfg, quick, tasks, jobs):
    """{(snr_db, seed): :func:`track_task`'s result} of the tracked sequences ``tasks`` [(snr_db, seed)]."""
    c = tracking_study.plain(tcfg)
    results = configuration.run_in_pool([(track_task, (c, quick, snr, seed)) for snr, seed in tasks], jobs, "track")
    return dict(zip(tasks, results))


# ----------------------------------------------------------------------------------------------- scoring
class Scene:
    """What every condition is scored on: the truth at the vertices and centroids, node sets, frames."""

    def __init__(self, truth, geometry, exact_nodes, exact_cells, cell_volumes):
        self.truth, self.geometry = truth, geometry
        self.U = exact_nodes.displacements()                          # (F, nv, 3)
        self.exact_cells = exact_cells
        v = geometry.vertices
        on_surface = np.unique(np.concatenate([f.ravel() for f in geometry.facets.values()]))
        # the interior (mid-wall) vertices: on no surface, so never measured; a coarse mesh may have none,
        # and then every vertex stands in (``interior_fallback``)
        interior = np.setdiff1d(np.arange(len(v)), on_surface)
        self.interior_fallback = not len(interior)
        self.interior = interior if len(interior) else np.arange(len(v))
        self.centroids = v[geometry.cells].mean(1)
        self.weights = cell_volumes
        self.frame = geometry.cardiac_frame(self.centroids)
        self.segments = aha.segments(geometry, self.centroids)
        self.es = int(truth.stats["end_systole_frame"]) - 1
        self.true_strain = frame_strains(self.frame, exact_cells.gradient(self.es))
        self.true_segments = self.segment_means(self.true_strain)

    def segment_means(self, strain):
        """(17, 3) volume-weighted means per segment (segment 17, the apex cap, NaN: the frame is undefined
        on the axis)."""
        out = np.full((aha.N_SEGMENTS, 3), np.nan)
        w = self.weights
        for c in range(3):
            num = np.bincount(self.segments, weights=w * strain[:, c], minlength=aha.N_SEGMENTS + 1)[1:]
            den = np.bincount(self.segments, weights=w, minlength=aha.N_SEGMENTS + 1)[1:]
            out[:, c] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        out[16] = np.nan
        return out

    def frame_rows(self, est, common):
        """Rows per frame: the mean and sd of the positional error over all vertices and the interior ones."""
        E = np.linalg.norm(est - self.U, axis=2)
        mid = E[:, self.interior]
        rows = []
        for k in range(len(E)):
            rows.append({"tracker": "", **common, "frame": k + 1, "time_ms": float(self.truth.times[k]),
                         "error_mean": float(E[k].mean()), "error_sd": float(E[k].std()),
                         "interior_mean": float(mid[k].mean()), "interior_sd": float(mid[k].std())})
        return rows

    def strain_rows(self, strain, common):
        """Segment values and RMSEs at end-systole of one estimate's strain (m, 3) at the centroids."""
        seg = self.segment_means(strain)
        keep = self.segments != 17
        rows, rmse = [], []
        for c, name in enumerate(aha.STRAIN_NAMES):
            for s in range(16):
                rows.append({"tracker": "", **common, "segment": s + 1, "component": name, "value": float(seg[s, c]),
                             "truth": float(self.true_segments[s, c])})
            d = seg[:16, c] - self.true_segments[:16, c]
            dp = (strain[keep, c] - self.true_strain[keep, c])
            rmse.append({"tracker": "", **common, "component": name, "rmse_segments": float(np.sqrt(np.nanmean(d ** 2))),
                         "rmse_points": float(np.sqrt(np.average(dp ** 2, weights=self.weights[keep])))})
        return rows, rmse


def nearest_baseline(geometry, nodes, y, k):
    """The model-free baseline: each vertex gets the mean measured displacement of its k nearest measured
    nodes (y (F, len(nodes), 3) in x, y, z)."""
    tree = cKDTree(geometry.vertices[nodes])
    _, idx = tree.query(geometry.vertices, k=min(k, len(nodes)))
    idx = np.atleast_2d(idx.T).T
    return y[:, idx].mean(2)


# ----------------------------------------------------------------------------------------------- the study
def choose_modes(cfg, quick, recs, H, sigma2, y_cal, check_table, corrections=True):
    """The mode count of one basis variant, one for both models (``basis.modes`` when > 0, else by
    ``basis.choose``: the check curve, :func:`check.choose`, or the largest calibration likelihood on the
    study's LV, the larger of the two models' choices), and per model the likelihood curve on the study's LV
    over the candidates (each with its own calibrated force noise). Returns (modes, rows)."""
    b = cfg["basis"]
    suffix = next(s for s, c in VARIANTS if c == corrections)
    from_check, met = check.choose(check_table, b["agreement"])
    fixed = int(b["modes"])
    cands = sorted(set(tracking_truth.pick(b, "candidates", quick)) | {from_check[suffix]}
                   | ({fixed} if fixed > 0 else set()))
    f = cfg["filter"]
    rows, best = [], {}
    for m, rec in recs.items():
        for k in cands:
            rec.set_basis(k, corrections)
            s, ll, edge = rec.calibrate(H[m], sigma2, y_cal, f["force_noise_grid"], f["initial_variance"])
            top = float(np.max(ll))
            states = int(3 * rec.r)
            if not corrections:                        # what the same modes capture: the corrected basis' record
                rec.set_basis(k, True)
            capture = rec.basis.static_capture
            rows.append({"method": m, "corrections": bool(corrections), "modes": int(k), "states": states,
                         "force_noise": s, "at_grid_edge": edge,
                         "log_likelihood": top, "static_capture_pressure": float(capture[0]),
                         "static_capture_tension": float(capture[1]),
                         "lowest_period_ms": float(2 * np.pi / np.sqrt(rec.basis.omega2[0])),
                         "last_mode_period_ms": rec.mode_period_ms(k),
                         "check_choice": from_check[suffix], "check_met": met[suffix][m]})
            if m not in best or top > best[m][1]:
                best[m] = (int(k), top)
    if fixed > 0:
        choice = fixed
    elif b["choose"] == "likelihood":
        choice = max(k for k, _ in best.values())
    else:
        choice = from_check[suffix]
    for row in rows:
        row["likelihood_choice"] = best[row["method"]][0]
        row["chosen"] = row["modes"] == choice
    return choice, rows


def boundary_conditions(cfg, quick):
    b = cfg["boundary"]
    snrs = tracking_truth.pick(b, "snr_db", quick)
    out = []
    for snr in snrs:
        n = b["quick_seeds"] if quick else (b["seeds"] if snr == b["paper_snr_db"] else b["seeds_other"])
        out.append((float(snr), list(range(int(n)))))
    return out


RULES = {"seed": "count", "model.E_fiber": "positive", "model.E_cross": "positive", "model.nu": "poisson",
         "model.density": "positive", "model.rayleigh": "nonnegative", "model.base_penalty": "positive",
         "model.efgm_quadrature_order": "count", "basis.candidates": "count", "basis.quick_candidates": "count",
         "check.mesh_size": "positive", "check.quick_mesh_size": "positive", "check.modes": "count",
         "check.quick_modes": "count", "check.all_but": "count", "check.frames": "nonnegative", "filter.initial_variance": "positive", "filter.force_noise_grid": "positive",
         "filter.calibration_seed": "count", "boundary.seeds": "count", "boundary.seeds_other": "count",
         "boundary.quick_seeds": "count", "images.seeds": "count", "images.quick_seeds": "count",
         "images.tangential_factor": "nonnegative", "claim.min_decided": "count", "score.trajectory_points": "count",
         "score.neighbours": "count", "score.paraview_stride": "count", "claim.confidence": "fraction", "claim.tie_margin": "nonnegative",
         "basis.modes": "nonnegative", "basis.choose": ("check", "likelihood"), "basis.agreement": "nonnegative"}


@configuration.command
def main(argv=None):
    args, cfg = configuration.study_start("python -m studies.lv_motion", HERE / "config.toml", RULES, argv)
    for key in ("frames", "quick_frames"):             # the first frame is not scored by the check
        v = cfg["check"][key]
        if not (float(v).is_integer() and (v == 0 or v >= 2)):
            raise configuration.ConfigError(f"{cfg.source}: key check.{key} must be 0 or a whole number >= 2, "
                                            f"got {v!r}")
    tcfg = configuration.load(TRACKING_CONFIG, TRACKING_CONFIG)
    q = args.quick
    start = time.perf_counter()
    out = results_dir("lv_motion", q)
    timings = {}
    t0 = time.perf_counter()
    truth = tracking_truth.compute(tcfg, q, CACHE)
    dt = float(truth.times[1] - truth.times[0])
    mesh_size = tracking_truth.pick(tcfg["phantom"], "mesh_size", q)
    # the tracked sequences of protocol (b), and their calibration sequence
    im = cfg["images"]
    b_tasks = [(float(s), k) for s in im["snr_db"] for k in range(int(im["quick_seeds"] if q else im["seeds"]))]
    b_tasks += [(float(s), int(cfg["filter"]["calibration_seed"])) for s in im["snr_db"]]
    tracking_study.clean_sequence(tcfg, q, truth, tracking_images.image_grid(tcfg, truth), args.jobs)
    timings["truth_and_images_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tracked = run_tracking(tcfg, q, b_tasks, args.jobs)
    timings["tracking_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with tqdm(total=2 * len(VARIANTS) * (len(check_modes(cfg, q)) + 1), desc="check", disable=None) as bar:
        check_rows, check_frames = check.run(tcfg, cfg, q, truth, CACHE, bar)        # + all but a few modes
    check_df = pd.DataFrame(check_rows)
    timings["check_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cands = tracking_truth.pick(cfg["basis"], "candidates", q)
    top = max(int(cfg["basis"]["modes"]), max(cands), int(check_df.modes[~check_df.near_complete].max()))
    recs = {m: model_module.Recovery(tcfg, cfg, m, mesh_size, dt, max_modes=top) for m in METHODS}
    geometry = recs["efgm"].geometry
    for m in METHODS:
        if not np.array_equal(recs[m].geometry.vertices, geometry.vertices):
            raise NumericalError("the two models' meshes differ (gmsh is not deterministic here)")
    cells = geometry.vertices[geometry.cells]
    volumes = np.abs(np.einsum("ci,ci->c", cells[:, 1] - cells[:, 0],
                               np.cross(cells[:, 2] - cells[:, 0], cells[:, 3] - cells[:, 0]))) / 6.0
    centroids = cells.mean(1)
    for rec in recs.values():
        rec.strain_points(centroids)
    exact_nodes = exact_module.evaluate(tcfg, q, truth, geometry.vertices, CACHE)
    exact_cells = exact_module.evaluate(tcfg, q, truth, centroids, CACHE)
    scene = Scene(truth, geometry, exact_nodes, exact_cells, volumes)
    timings["models_s"] = time.perf_counter() - t0

    f = cfg["filter"]
    paper = float(cfg["boundary"]["paper_snr_db"])
    nodes_a = model_module.surface_nodes(geometry)
    z_a = scene.U[:, nodes_a].reshape(truth.frames, -1)
    H_a = {m: recs[m].measurement_matrix(nodes_a) for m in METHODS}
    sig_paper = check.boundary_variance(z_a, paper)
    y_cal = z_a + np.sqrt(sig_paper) * check.noise(cfg, "boundary", paper, f["calibration_seed"]).standard_normal(z_a.shape)
    t0 = time.perf_counter()
    choice, mode_rows = {}, []
    for suffix, corrections in VARIANTS:
        choice[suffix], rows = choose_modes(cfg, q, recs, H_a, sig_paper, y_cal, check_df, corrections)
        mode_rows += rows
    timings["mode_choice_s"] = time.perf_counter() - t0

    def models():
        """(method, label, model) of every basis variant: the study's (load-pattern corrections) first."""
        for suffix, corrections in VARIANTS:
            for m in METHODS:
                recs[m].set_basis(choice[suffix], corrections)
                yield m, m + suffix, recs[m]

    frames, strain, rmse, calib, closure, traj = [], [], [], [], [], []
    filter_seconds = {m + suffix: [] for m in METHODS for suffix, _ in VARIANTS}
    kept, kept_V = {}, {}
    filter_failures = []
    # ------------------------------------------------------------------ protocol (a)
    t0 = time.perf_counter()
    conds = boundary_conditions(cfg, q)
    for snr, seeds in tqdm(conds, desc="boundary", disable=None):
        sigma2 = check.boundary_variance(z_a, snr)
        cal = z_a + np.sqrt(sigma2) * check.noise(cfg, "boundary", snr, f["calibration_seed"]).standard_normal(z_a.shape)
        common = {"protocol": "a", "snr_db": snr}
        s_of = {}
        for m, label, rec in models():
            s_of[label], ll, edge = rec.calibrate(H_a[m], sigma2, cal, f["force_noise_grid"], f["initial_variance"])
            calib.append({**common, "tracker": "", "method": label, "modes": rec.basis.n_modes,
                          "force_noise": s_of[label], "at_grid_edge": edge,
                          "sigma_normal_mm": float(np.sqrt(sigma2)), "sigma_tangential_mm": float(np.sqrt(sigma2)),
                          "log_likelihood": float(np.max(ll))})
            fit = rec.at_nodes(rec.boundary_fit(H_a[m], z_a))
            frames += scene.frame_rows(fit, {**common, "seed": 0, "method": f"{label}_noise_free"})
        frames += scene.frame_rows(np.zeros_like(scene.U), {**common, "seed": 0, "method": "zero_motion"})
        r0, e0 = scene.strain_rows(np.zeros((len(centroids), 3)), {**common, "seed": 0, "method": "zero_strain"})
        strain += r0
        rmse += e0
        for seed in seeds:
            y = z_a + np.sqrt(sigma2) * check.noise(cfg, "boundary", snr, seed).standard_normal(z_a.shape)
            ymeas = y.reshape(truth.frames, -1, 3)
            frames += scene.frame_rows(nearest_baseline(geometry, nodes_a, ymeas, cfg["score"]["neighbours"]),
                                       {**common, "seed": seed, "method": "nearest"})
            for m, label, rec in models():
                run = recover(rec, H_a[m], sigma2, y, s_of[label], f)
                if run is None:
                    filter_failures.append({**common, "tracker": "", "seed": seed, "method": label,
                                            "reason": rec.failure})
                    continue
                est, seconds = run
                filter_seconds[label].append(seconds / truth.frames)
                _score(scene, rec, est, {**common, "seed": seed, "method": label}, frames, strain, rmse)
                if snr == paper and seed == 0 and label == m:
                    kept[("a", m)] = est
                    kept_V[("a", m)] = recs[m].last_V
    timings["protocol_a_s"] = time.perf_counter() - t0

    # ------------------------------------------------------------------ protocol (b)
    # each tracker's boundary (the EFGM body's and the P1 body's) feeds both filters: the same information
    t0 = time.perf_counter()
    margin = tcfg["snake"]["base_margin"]
    v = geometry.vertices
    nodes_b = nodes_a[v[nodes_a, 2] < geometry.base_z - margin]
    normals = model_module.vertex_normals(geometry, nodes_b)
    rot = model_module.rotation(normals)
    failures, tracker_rows = [], []
    cal_seed = int(f["calibration_seed"])
    for snr in sorted({s for s, _ in b_tasks}):
        common = {"protocol": "b", "snr_db": snr}
        evaluation = sorted(seed for (snr_k, seed) in tracked if snr_k == snr and seed != cal_seed)
        frames += scene.frame_rows(np.zeros_like(scene.U), {**common, "seed": 0, "method": "zero_motion"})
        r0, e0 = scene.strain_rows(np.zeros((len(centroids), 3)), {**common, "seed": 0, "method": "zero_strain"})
        strain += r0
        rmse += e0
        z_b = scene.U[:, nodes_b]
        zb_rot = (rot @ z_b.reshape(truth.frames, -1).T).T
        for m, label, rec in models():
            Hb = rec.measurement_matrix(nodes_b, rotate=rot)
            frames += scene.frame_rows(rec.at_nodes(rec.boundary_fit(Hb, zb_rot)),
                                       {**common, "seed": 0, "method": f"{label}_noise_free"})
        for tracker in METHODS:
            cal_disp = tracked[(snr, cal_seed)]["displacement"][tracker]
            if cal_disp is None:
                raise NumericalError(f"protocol (b): the {model_module.LABELS[tracker]} tracker failed on the "
                                     f"calibration sequence ({tracked[(snr, cal_seed)]['reasons'][tracker]})")
            var_n, var_t, measured_t = tracker_variances(cal_disp[:, nodes_b] - z_b, normals,
                                                         cfg["images"]["tangential_factor"])
            tracker_rows.append({"snr_db": snr, "tracker": tracker, "sigma_normal_mm": float(np.sqrt(var_n)),
                                 "sigma_tangential_mm": float(np.sqrt(var_t)),
                                 "measured_sigma_tangential_mm": float(np.sqrt(measured_t))})
            Rv = np.tile([var_n, var_t, var_t], len(nodes_b))
            ycal = (rot @ cal_disp[:, nodes_b].reshape(truth.frames, -1).T).T
            tcommon = {**common, "tracker": tracker}
            for seed in evaluation:
                task = tracked[(snr, seed)]
                disp = task["displacement"][tracker]
                failures.append({"snr_db": snr, "seed": seed, "method": tracker, "failed": disp is None,
                                 "reason": task["reasons"][tracker]})
                if disp is not None:
                    frames += scene.frame_rows(disp, {**tcommon, "seed": seed, "method": "tracked"})
                    frames += scene.frame_rows(nearest_baseline(geometry, nodes_b, disp[:, nodes_b],
                                                                cfg["score"]["neighbours"]),
                                               {**tcommon, "seed": seed, "method": "nearest"})
            for m, label, rec in models():
                Hb = rec.measurement_matrix(nodes_b, rotate=rot)
                s_b, ll, edge = rec.calibrate(Hb, Rv, ycal, f["force_noise_grid"], f["initial_variance"])
                calib.append({**tcommon, "method": label, "modes": rec.basis.n_modes, "force_noise": s_b,
                              "at_grid_edge": edge, "sigma_normal_mm": float(np.sqrt(var_n)),
                              "sigma_tangential_mm": float(np.sqrt(var_t)), "log_likelihood": float(np.max(ll))})
                for seed in evaluation:
                    disp = tracked[(snr, seed)]["displacement"][tracker]
                    if disp is None:
                        continue
                    y = (rot @ disp[:, nodes_b].reshape(truth.frames, -1).T).T
                    run = recover(rec, Hb, Rv, y, s_b, f)
                    if run is None:
                        filter_failures.append({**tcommon, "seed": seed, "method": label, "reason": rec.failure})
                        continue
                    est, seconds = run
                    filter_seconds[label].append(seconds / truth.frames)
                    _score(scene, rec, est, {**tcommon, "seed": seed, "method": label}, frames, strain, rmse)
                    if seed == 0 and label == m and tracker == m:
                        kept[("b", m)] = est
    timings["protocol_b_s"] = time.perf_counter() - t0

    # ------------------------------------------------------------------ trajectories and closure
    picks = trajectory_nodes(geometry, cfg["score"]["trajectory_points"], margin)
    for (protocol, m), est in sorted(kept.items()):
        for name, series in (("truth", scene.U), (m, est)):
            if name == "truth" and m != METHODS[0]:
                continue
            pos = geometry.vertices[picks][None] + series[:, picks]
            closure.append({"protocol": protocol, "method": name,
                            "closure_mm": float(np.linalg.norm(pos[-1] - pos[0], axis=1).mean()),
                            "path_length_mm": float(np.linalg.norm(np.diff(pos, axis=0), axis=2).sum(0).mean())})
            for j, node in enumerate(picks):
                for k in range(truth.frames):
                    traj.append({"protocol": protocol, "method": name, "point": j, "node": int(node), "frame": k + 1,
                                 "x": pos[k, j, 0], "y": pos[k, j, 1], "z": pos[k, j, 2]})

    frames = pd.DataFrame(frames).fillna({"tracker": ""})
    strain = pd.DataFrame(strain).fillna({"tracker": ""})
    rmse = pd.DataFrame(rmse).fillna({"tracker": ""})
    cells_table = report.cell_table(frames, rmse, cfg)
    cells_modes = report.cell_table(frames, rmse, cfg, VARIANTS[1][0])
    verdict = report.verdict(cells_table, cfg["claim"]["min_decided"])
    verdict_modes = report.verdict(cells_modes, cfg["claim"]["min_decided"])
    basis_rows = pd.DataFrame(mode_rows)
    timing_rows = pd.DataFrame([{"method": label, "filter_seconds_per_frame_median": float(np.median(sec))}
                                for label, sec in filter_seconds.items() if sec])
    write_csv(frames, out / "frames.csv")
    write_csv(strain, out / "strain_segments.csv")
    write_csv(rmse, out / "strain_rmse.csv")
    write_csv(pd.DataFrame(calib), out / "calibration.csv")
    write_csv(basis_rows, out / "basis.csv")
    write_csv(check_df.drop(columns=["reduced_seconds", "full_seconds"]), out / "check.csv")
    write_csv(pd.DataFrame(check_frames), out / "check_frames.csv")
    write_csv(pd.DataFrame(closure), out / "closure.csv")
    write_csv(pd.DataFrame(traj), out / "trajectories.csv")
    write_csv(pd.DataFrame(failures), out / "failures.csv")
    write_csv(pd.DataFrame(filter_failures, columns=["protocol", "snr_db", "tracker", "seed", "method", "reason"]),
              out / "filter_failures.csv")
    write_csv(pd.DataFrame(tracker_rows), out / "trackers.csv")
    write_csv(pd.concat([cells_table, cells_modes], ignore_index=True), out / "cells.csv")
    figures.error_per_frame(frames, paper, out / "error_per_frame")
    figures.bullseyes(strain, paper, out / "bullseye")
    figures.trajectories(geometry, scene, kept, picks, out / "trajectories")
    figures.check_curve(check_df, out / "check", cfg["basis"]["agreement"])
    figures.paraview(geometry, scene, recs, kept, kept_V, out / "paraview", cfg["score"]["paraview_stride"])
    timings["seconds"] = time.perf_counter() - start
    timings["peak_rss_mb"] = tracking_study.peak_rss_mb()
    run_timings = {"timings": timings, "filter": timing_rows.to_dict("records"),
                   "tracking_seconds": [{"snr_db": k[0], "seed": k[1], **task["seconds"]} for k, task in sorted(tracked.items())],
                   "check_seconds": check_df[["method", "corrections", "modes", "reduced_seconds", "full_seconds"]].to_dict("records")}
    write_json(provenance(seed=cfg["seed"], parameters={"lv_motion": cfg, "lv_tracking": tcfg}, timestamp=False),
               out / "provenance.json")
    report.write(out, cfg, tcfg, q, truth, scene, frames, rmse, cells_table, verdict, cells_modes, verdict_modes,
                 basis_rows, choice, check_df,
                 pd.DataFrame(calib), pd.DataFrame(closure), pd.DataFrame(failures), pd.DataFrame(tracker_rows),
                 run_timings, paper)
    write_json(run_timings, out / "runtime.json")
    return 0


def tracker_variances(residual, normals, tangential_factor):
    """(normal variance, tangential variance used, tangential variance measured) of a tracker's displacement
    error (F, k, 3) at nodes with unit normals (k, 3): the mean squared normal component; half the mean
    squared tangential length (per tangential direction); the one used is ``tangential_factor`` times the
    normal one when that is > 0, else the measured one."""
    rn = np.einsum("fki,ki->fk", residual, normals)
    var_n = float(np.mean(rn ** 2))
    tang = residual - rn[..., None] * normals[None]
    measured = float(np.mean(np.sum(tang ** 2, axis=2)) / 2.0)
    factor = float(tangential_factor)
    return var_n, (factor * var_n if factor > 0 else measured), measured


def check_modes(cfg, quick):
    return tracking_truth.pick(cfg["check"], "modes", quick)


def recover(rec, H, R, y, s, f):
    """(displacements at the vertices (F, nv, 3), filter seconds) of one filter run, or None when the filter
    reports numerical trouble (the reason in ``rec.failure``; the run is counted, not scored)."""
    t = time.perf_counter()
    try:
        V = rec.filter(H, R, y, s, f["initial_variance"])
    except KalmanError as exc:
        rec.failure = str(exc)
        return None
    seconds = time.perf_counter() - t
    rec.last_V = V
    return rec.at_nodes(V), seconds


def _score(scene, rec, est, common, frames, strain, rmse):
    frames += scene.frame_rows(est, common)
    e = frame_strains(scene.frame, rec.gradients(rec.last_V[scene.es]))
    r, e_rows = scene.strain_rows(e, common)
    strain += r
    rmse += e_rows


def trajectory_nodes(geometry, count, margin):
    """About ``count`` endocardial vertices below the base margin, spread evenly (farthest-point order from
    the one nearest the apex)."""
    v = geometry.vertices
    endo = np.unique(geometry.facets["endo"].ravel())
    endo = endo[v[endo, 2] < geometry.base_z - margin]
    chosen = [endo[int(np.argmin(v[endo, 2]))]]
    d = np.linalg.norm(v[endo] - v[chosen[0]], axis=1)
    while len(chosen) < min(count, len(endo)):
        j = int(np.argmax(d))
        chosen.append(endo[j])
        d = np.minimum(d, np.linalg.norm(v[endo] - v[endo[j]], axis=1))
    return np.array(chosen)
