"""3D left-ventricle tracking through a synthetic image sequence: EFGM vs P1 tetrahedra on the same nodes.

Steps: the ground-truth cycle (studies.lv_tracking.truth, cached), the clean image of every frame
(studies.lv_tracking.images, cached), then per noise level and seed one tracking task (both methods and both
baselines on the same noisy images: studies.lv_tracking.tracking), then tables, figures, the ParaView files
and the README (studies.lv_tracking.report).
"""

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from meshfree.provenance import provenance
from studies import config as configuration
from studies.lv_tracking import figures, images, quadrature, report, tracking
from studies.lv_tracking import truth as truth_module
from studies.output import REPO, read_npz, results_dir, write_csv, write_json, write_npz

HERE = Path(__file__).resolve().parent
CACHE = REPO / "results" / "_cache"


def plain(cfg):
    return json.loads(json.dumps(cfg))


def clean_sequence(cfg, quick, truth, grid, jobs):
    """The clean images (F, nx, ny, nz) of every frame, cached beside the truth by every input."""
    image = {k: cfg["image"][k] for k in ("shape", "spacing", "supersample", "myocardium", "blood", "background")}
    key = truth_module.cache_key({"truth": truth.key, "image": image, "code": truth_module.source_hash(images.__file__)})
    path = CACHE / f"lv_images_{key}.npz"
    shape = (truth.frames,) + tuple(grid.shape)
    cached = read_npz(path, {"clean": shape})
    if cached is not None:
        return cached["clean"]
    if jobs == 1:
        frames = [images.render(cfg, truth, grid, k) for k in tqdm(range(truth.frames), desc="render", disable=None)]
    else:
        frames = configuration.run_in_pool([(render_task, (plain(cfg), quick, k)) for k in range(truth.frames)],
                                           jobs, "render")
    clean = np.stack(frames)
    write_npz(path, {"clean": clean, "stats": {"frames": truth.frames}})
    return clean


def render_task(cfg, quick, k):
    truth = truth_module.compute(cfg, quick, CACHE)
    return images.render(cfg, truth, images.image_grid(cfg, truth), k)


def sequence_task(cfg, quick, snr_db, seed, keep, jobs):
    truth = truth_module.compute(cfg, quick, CACHE)
    grid = images.image_grid(cfg, truth)
    clean = clean_sequence(cfg, quick, truth, grid, 1)
    start = time.perf_counter()
    rows, failures, kept = tracking.run_sequence(cfg, quick, truth, clean, grid, snr_db, seed, keep)
    return rows, failures, kept, {"snr_db": snr_db, "seed": seed, "seconds": time.perf_counter() - start}


def sequences(cfg, quick):
    """(snr_db, seed) of every tracking task: the paper's SNR with ``seeds`` draws, the others with
    ``seeds_other`` (quick: ``quick_snr_db`` with ``quick_seeds``)."""
    im = cfg["image"]
    if quick:
        return [(s, k) for s in im["quick_snr_db"] for k in range(im["quick_seeds"])]
    return [(s, k) for s in im["snr_db"] for k in range(im["seeds"] if s == im["paper_snr_db"] else im["seeds_other"])]


def run_tasks(cfg, quick, tasks, jobs):
    c = plain(cfg)
    return configuration.run_in_pool([(sequence_task, (c, quick, snr, seed, keep, 1)) for snr, seed, keep in tasks],
                                     jobs, "track")


RULES = {"seed": "count", "image.seeds": "count", "image.seeds_other": "count", "image.quick_seeds": "count",
         "phantom.scale": "positive", "phantom.mesh_size": "positive", "phantom.quick_mesh_size": "positive",
         "truth.mesh_size": "positive", "truth.quick_mesh_size": "positive", "truth.E_fiber": "positive",
         "truth.E_cross": "positive", "truth.base_spring": "positive", "truth.period": "positive",
         "truth.frames": "count", "truth.quick_frames": "count", "truth.twitch": "positive",
         "image.supersample": "count", "image.shape": "count", "image.spacing": "positive",
         "gvf.edge_sigma": "nonnegative", "gvf.mu": "positive", "gvf.tol": "positive",
         "snake.E": "positive", "snake.force_scale": "positive", "snake.tau": "positive", "snake.tol": "positive",
         "snake.max_iterations": "count", "snake.boundary_order": "count", "snake.efgm_quadrature_order": "count",
         "snake.base_margin": "nonnegative", "snake.base_penalty": "positive",
         "baseline.smooth_sigma": "nonnegative", "score.sample_spacing": "positive",
         "score.base_margin": "nonnegative", "claim.confidence": "fraction", "claim.min_static_error": "positive",
         "quadrature.orders": "count", "quadrature.tolerance": "nonnegative", "claim.tie_margin": "nonnegative",
         "truth.nu": "poisson", "snake.nu": "poisson", "baseline.level": "fraction", "truth.pressure_delay": "nonnegative",
         "truth.pressure_peak": "nonnegative", "image.myocardium": "positive"}


@configuration.command
def main(argv=None):
    args, cfg = configuration.study_start("python -m studies.lv_tracking", HERE / "config.toml", RULES, argv)
    t = cfg["truth"]
    if not t["pressure_delay"] < t["twitch"] <= t["period"]:
        raise configuration.ConfigError(f"{cfg.source}: keys truth.pressure_delay < truth.twitch <= truth.period "
                                        f"must hold, got {t['pressure_delay']:g}, {t['twitch']:g}, {t['period']:g}")
    if not cfg["image"]["myocardium"] > max(cfg["image"]["blood"], cfg["image"]["background"]):
        raise configuration.ConfigError(f"{cfg.source}: key image.myocardium must be brighter than image.blood "
                                        "and image.background")
    start = time.perf_counter()
    out = results_dir("lv_tracking", args.quick)
    q = args.quick
    t0 = time.perf_counter()
    truth = truth_module.compute(cfg, q, CACHE)
    grid = images.image_grid(cfg, truth)
    clean = clean_sequence(cfg, q, truth, grid, args.jobs)
    truth_seconds = time.perf_counter() - t0
    paper = cfg["image"]["quick_snr_db"][0] if q else cfg["image"]["paper_snr_db"]
    tasks = [(snr, seed, snr == paper and seed == 0) for snr, seed in sequences(cfg, q)]
    results = run_tasks(cfg, q, tasks, args.jobs)
    snrs = sorted({s for s, _ in sequences(cfg, q)})
    frames = pd.DataFrame([r for res in results for r in res[0]] + tracking.static_rows(cfg, q, truth, snrs))
    frames = frames.sort_values(["snr_db", "seed", "frame", "method"], kind="stable").reset_index(drop=True)
    failures = pd.DataFrame([f for res in results for f in res[1]])
    timings = failures[["snr_db", "seed", "method", "tracking_seconds"]].copy()
    failures = failures.drop(columns=["tracking_seconds"])
    kept = next(res[2] for res in results if res[2] is not None)
    truth_rows = pd.DataFrame(truth_table(truth))
    image_rows = pd.DataFrame(image_table(cfg, clean, grid, snrs))
    quad = pd.DataFrame(quadrature.quadrature_rows(cfg, q, truth))
    summary = report.summary_table(frames, cfg)
    cells = report.cell_table(frames, cfg, paper)
    verdict = report.verdict(cells, failures, frames, cfg, paper)
    scored = frames[~frames.failed.astype(bool)]
    write_csv(scored.drop(columns=["failed", "iterations", "converged"]), out / "frames.csv")
    write_csv(scored[scored.method.isin(tracking.METHODS)][["snr_db", "seed", "frame", "method", "iterations",
                                                             "converged"]], out / "evolution.csv")
    write_csv(failures, out / "failures.csv")
    write_csv(summary, out / "summary.csv")
    write_csv(cells, out / "cells.csv")
    write_csv(truth_rows, out / "truth.csv")
    write_csv(image_rows, out / "images.csv")
    write_csv(timings, out / "timings.csv")
    write_csv(quad.drop(columns=["seconds"]), out / "quadrature.csv")
    write_csv(quad[["method", "order", "seconds"]], out / "quadrature_timings.csv")
    figures.fig4(cfg, truth, clean, grid, kept, paper, out / "fig4")
    figures.error_per_frame(frames, paper, out / "error_per_frame")
    figures.paraview(cfg, truth, kept, clean, grid, paper, out / "paraview")
    write_json(provenance(seed=cfg["seed"], parameters=cfg, timestamp=False), out / "provenance.json")
    report.write(out, cfg, q, truth, summary, cells, failures, frames, verdict, image_rows, paper, truth_seconds, quad,
                 timings)
    write_json({"seconds": time.perf_counter() - start, "truth_seconds": truth_seconds,
                "peak_rss_mb": peak_rss_mb()}, out / "runtime.json")
    return 0


def peak_rss_mb():
    """The largest resident set of this process and of its largest finished worker (MB; Linux reports KB)."""
    import resource
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, workers) / 1024.0


def truth_table(truth):
    rows = []
    for k in range(truth.frames):
        rows.append({"frame": k + 1, "time_ms": float(truth.times[k]), "pressure_kpa": float(truth.pressure[k]),
                     "tension_kpa": float(truth.tension[k]), "cavity_volume_ml": truth.stats["cavity_volume"][k] / 1e3,
                     "max_displacement_mm": float(np.linalg.norm(truth.vertex_displacement(k), axis=1).max())})
    return rows


def image_table(cfg, clean, grid, snrs):
    """Per SNR: the noise sd, and the same noise expressed in the 2D study's mean-power definition."""
    im = cfg["image"]
    power = float(np.mean(clean ** 2))
    rows = []
    for snr in snrs:
        sigma = images.volume.noise_sigma(im["myocardium"] - im["blood"], snr)
        rows.append({"snr_db": snr, "sigma": sigma, "power_snr_db": 10 * np.log10(power / sigma ** 2),
                     "myocardium_fraction": float(np.mean(clean[0] > 0.5))})
    return rows
