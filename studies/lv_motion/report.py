"""Verdict cells and the README of the LV motion study."""

import numpy as np
import pandas as pd

from studies import verdicts
from studies.output import atomic_write_text, write_json
from studies.verdicts import t_interval

METRICS = ("position", "strain")
KEYS = ["protocol", "tracker", "snr_db"]
BASES = {"": "modes + load corrections", "_modes_only": "modes only"}


def per_seed(frames, rmse, methods):
    """(protocol, tracker, snr_db, seed, method) -> "position": the mean positional error over the frames at
    the interior (unmeasured) vertices; "strain": the mean over the three components of the end-systolic
    segment RMSE."""
    keys = KEYS + ["seed", "method"]
    pos = frames[frames.method.isin(methods)].groupby(keys).interior_mean.mean().rename("position").reset_index()
    st = rmse[rmse.method.isin(methods)].groupby(keys).rmse_segments.mean().rename("strain").reset_index()
    return pos.merge(st, on=keys)


def cell_table(frames, rmse, cfg, suffix=""):
    """One cell per (protocol, tracker, SNR, metric): the means of EFGM and P1 (the basis variant ``suffix``)
    over the seeds, the interval of the per-seed difference P1 - EFGM, and the outcome (win: EFGM lower by
    more than the tie margin and the interval above 0; loss: the reverse; otherwise a tie)."""
    c = cfg["claim"]
    me_, mp_ = "efgm" + suffix, "fem_p1" + suffix
    d = per_seed(frames, rmse, (me_, mp_))
    rows = []
    for (protocol, tracker, snr), g in d.groupby(KEYS):
        e = g[g.method == me_].set_index("seed")
        p = g[g.method == mp_].set_index("seed")
        seeds = e.index.intersection(p.index)
        for metric in METRICS:
            diff = (p.loc[seeds, metric] - e.loc[seeds, metric]).to_numpy()
            me, mp = float(e.loc[seeds, metric].mean()), float(p.loc[seeds, metric].mean())
            mean_diff, half = t_interval(diff, c["confidence"]) if len(diff) > 1 else (float(np.mean(diff)), np.nan)
            ratio = me / mp if mp > 0 else np.nan
            out = verdicts.outcome(ratio, c["tie_margin"])
            if out == "win" and not mean_diff - half > 0:
                out = "tie"
            if out == "loss" and not mean_diff + half < 0:
                out = "tie"
            rows.append({"basis": BASES[suffix], "protocol": protocol, "tracker": tracker, "snr_db": snr,
                         "metric": metric, "seeds": int(len(seeds)), "efgm": me, "fem_p1": mp, "ratio": ratio,
                         "fem_minus_efgm": mean_diff, "fem_minus_efgm_ci": half, "outcome": out})
    return pd.DataFrame(rows)


def verdict(cells, min_decided):
    """The graded verdict over the cells, overall and per protocol; fewer than ``min_decided`` decided cells
    is "undecided"."""
    def one(c):
        word, text = verdicts.summary(list(c.outcome))
        wins, losses = int((c.outcome == "win").sum()), int((c.outcome == "loss").sum())
        if wins + losses < min_decided:
            word = verdicts.UNDECIDED
        return {"verdict": word, "text": text, "wins": wins, "losses": losses, "ties": int((c.outcome == "tie").sum())}
    out = one(cells)
    out["protocols"] = {p: one(g) for p, g in cells.groupby("protocol")}
    return out


def counts(v):
    """"W wins, L losses, T ties" with singular forms."""
    def n(k, word):
        k = int(v.get(k, 0))
        return f"{k} {word if k == 1 else word + ('es' if word == 'loss' else 's')}"
    return ", ".join((n("wins", "win"), n("losses", "loss"), n("ties", "tie")))


def _select(frames, protocol, snr, method, tracker=""):
    return frames[(frames.protocol == protocol) & (frames.snr_db == snr) & (frames.method == method)
                  & (frames.tracker == tracker)]


def _mean_sd(d, key):
    if not len(d):
        return "-"
    return f"{d.groupby('seed')[key].mean().mean():.3f} ± {d[key.replace('mean', 'sd')].mean():.3f}"


def _rule(cfg):
    """How the mode counts were chosen, in words."""
    b = cfg["basis"]
    if int(b["modes"]) > 0:
        return "fixed by basis.modes"
    if b["choose"] == "likelihood":
        return "the larger of the two models' largest calibration likelihoods on the study's LV"
    return ("read off the full-filter check below: per model the smallest count whose error, averaged over the "
            f"frames after the first, exceeds the full filter's by at most {b['agreement']:.0%} "
            "(basis.agreement), and of the two models' counts the larger")


def _reduced_filter_section(cfg, quick, basis, choice, check, run_timings, paper, n_frames):
    lines = ["", "## The reduced filter", "",
             f"One mode count per basis, the same for both models (the same effort), {_rule(cfg)}.", ""]
    from_check = int(cfg["basis"]["modes"]) <= 0 and cfg["basis"]["choose"] == "check"
    for suffix, what in (("", "eigenmodes + 2 static corrections"), ("_modes_only", "eigenmodes alone")):
        if suffix not in choice:
            continue
        b = basis[(basis.corrections == (suffix == "")) & (basis.modes == choice[suffix])]
        parts = []
        for _, r in b.iterrows():
            lk = int(r.likelihood_choice)
            cands = sorted(basis[(basis.method == r.method) & (basis.corrections == (suffix == ""))].modes)
            parts.append(f"{r.method}: {int(r.states)} states"
                         f"{'; no count tried meets the check (its largest stands in)' if from_check and not bool(r.check_met) else ''}"
                         f"; the likelihood would choose {lk} among {', '.join(str(k) for k in cands)}"
                         f"{' (an end of the list: not bracketed)' if lk in (cands[0], cands[-1]) else ''}; these "
                         f"eigenmodes alone capture {r.static_capture_pressure:.1%} of the static pressure response "
                         f"and {r.static_capture_tension:.1%} of the active-tension one; periods "
                         f"{r.lowest_period_ms:.1f} ms (lowest) to {r.last_mode_period_ms:.1f} ms (the last mode)")
        lines.append(f"- {BASES[suffix]}: {choice[suffix]} {what}. " + ". ".join(parts) + ".")
    ft = {r["method"]: r for r in run_timings["filter"]}
    lines.append("- Filter time per frame (median over runs, after the model and basis are built): " + ", ".join(
        f"{m} {ft[m]['filter_seconds_per_frame_median'] * 1e3:.1f} ms" for m in ft) + ".")
    if not len(check):
        return lines
    frames = int(cfg["check"]["quick_frames" if quick else "frames"])
    frames = min(frames, n_frames) if frames else n_frames
    noise_text = ("the reduced filter's calibrated value, unchecked in this quick run" if quick else
                  "the full filter's likelihood choice among the largest basis' value, a tenth and ten times it")
    lines += ["", "Against the full filter on a coarse LV (%d vertices, %d dofs, %d full states; protocol (a), "
              "%g dB, seed 0, %s; the same force noise for both, %s; check.csv, check_frames.csv per frame, "
              "check.png). Excess: E_reduced / E_full - 1, the positional errors against the truth averaged over "
              "the frames after the first (largest per frame beside it); difference: the largest per-frame mean "
              "distance between the two filters' estimates:" % (
                  check.nodes.iloc[0], check.dofs.iloc[0], check.full_states.iloc[0], paper,
                  f"the first {frames} frames" if frames < n_frames else "every frame", noise_text), "",
              "| method | basis | modes | states | period of the last mode (ms) | excess | largest per frame | "
              "difference (mm) | difference / full error | reduced error (mm) | full filter error (mm) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in check.iterrows():
        lines.append(f"| {r.method} | {BASES['' if r.corrections else '_modes_only']} | {r.modes} | {r.states} | "
                     f"{r.last_mode_period_ms:.1f} | {r.error_excess:+.3f} | {r.max_error_excess:+.3f} | "
                     f"{r.max_difference_mm:.4f} | {r.max_relative_difference:.3f} | {r.mean_error_reduced_mm:.4f} | "
                     f"{r.mean_error_full_mm:.4f} |")
    ordinary = check[~check.near_complete]
    better = int((ordinary.error_excess < 0).sum())
    lines += ["", f"With nearly every mode the reduced filter is the full one (difference / full error "
              f"{check[check.near_complete].max_relative_difference.max():.4f} at most; with every mode exactly: "
              f"tests/test_reduced_kalman.py). Below that the two estimates differ, and in {better} of "
              f"{len(ordinary)} rows the reduced filter is the more accurate: the full filter's force noise "
              "reaches every dof, the reduced one's only the basis. So the rule asks that the reduction cost no "
              "accuracy, not that the two agree. The check scores against the truth of the cycle the study "
              "recovers (on the coarse mesh, its own noise draw): the counts are tuned with knowledge a filter "
              "would not have in practice, which is why the likelihood's choices, which need no truth, are "
              "reported beside them."]
    periods = []
    for _, r in basis[basis.corrections & basis.modes.isin(ordinary.modes.unique())].iterrows():
        c = ordinary[(ordinary.method == r.method) & (ordinary.modes == r.modes)]
        if len(c):
            periods.append(r.last_mode_period_ms / float(c.last_mode_period_ms.iloc[0]) - 1.0)
    if periods:
        lines += ["", "A count carries over from the coarse LV to the study's mesh as far as the modes do: the "
                  "period of the last mode kept differs between the two meshes by "
                  f"{min(np.abs(periods)):.0%} to {max(np.abs(periods)):.0%} over the counts both tried "
                  "(basis.csv, check.csv)."]
    return lines


def write(out, cfg, tcfg, quick, truth, scene, frames, rmse, cells, verdict_, cells_modes, verdict_modes, basis,
          choice, check, calib, closure, failures, trackers, run_timings, paper):
    frames = frames.fillna({"tracker": ""})
    rmse = rmse.fillna({"tracker": ""})
    es = scene.es + 1
    err = per_seed(frames, rmse, ("efgm", "fem_p1", "efgm_modes_only", "fem_p1_modes_only"))
    at = err[err.snr_db == paper].groupby(["protocol", "tracker", "method"]).position.mean()
    zero = frames[(frames.method == "zero_motion") & (frames.snr_db == paper)].groupby("protocol").interior_mean.mean()
    tracked = frames[frames.method == "tracked"].groupby("tracker").interior_mean.mean()

    def g(protocol, method, tracker=""):
        return float(at.get((protocol, tracker, method), np.nan))
    where = "interior (unmeasured) vertices" if not scene.interior_fallback else "vertices (this mesh has no interior ones)"
    lines = ["# 3D LV motion recovery and strain from boundary data (paper Figs. 8-10)", ""]
    pa, pb = verdict_["protocols"].get("a"), verdict_["protocols"].get("b")
    ma, mb = verdict_modes["protocols"].get("a", {}), verdict_modes["protocols"].get("b", {})
    lead = (f"**Claim: EFGM recovers the LV's motion and strain better than P1 here: {verdict_['verdict']}** with "
            f"the study's basis ({counts(verdict_)}), **{verdict_modes['verdict']}** with the eigenmodes alone "
            f"({counts(verdict_modes)}).")
    if pa is not None:
        lead += (f" The study's basis holds each model's own static response to the truth's two loads (endocardial "
                 "pressure, active fibre tension), and the truth is exactly those two responses (computed on a "
                 "finer P2 mesh) with time-varying amplitudes: with the true boundary displacements plus noise "
                 "(protocol a) the filter is close to fitting two amplitudes per frame, and EFGM against P1 "
                 "measures how well each discretises those two fields. At "
                 f"{paper:g} dB its error at the {where} is {g('a', 'efgm'):.3f} mm (EFGM) against "
                 f"{g('a', 'fem_p1'):.3f} mm (P1), where no motion scores {float(zero.get('a', np.nan)):.2f} mm "
                 f"(verdict {pa['verdict']}: {counts(pa)}). With the eigenmodes alone, which know nothing of the "
                 f"loads, the errors are {g('a', 'efgm_modes_only'):.3f} and {g('a', 'fem_p1_modes_only'):.3f} mm "
                 f"(verdict {ma.get('verdict', '-')}: {counts(ma)}).")
    if "" in choice and "_modes_only" in choice:
        lead += (f" Both models use {choice['']} eigenmodes + 2 corrections, and {choice['_modes_only']} eigenmodes "
                 f"in the modes-only basis ({_rule(cfg)}; see the reduced filter below).")
    if pb is not None:
        lead += (" With the boundary tracked through the images (protocol b, each tracker's boundary fed to both "
                 f"filters) the tracker's error dominates: its own boundary motion is off by "
                 f"{float(tracked.mean()):.2f} mm at the interior, the filters by {g('b', 'efgm', 'efgm'):.2f} "
                 f"(EFGM) and {g('b', 'fem_p1', 'efgm'):.2f} mm (P1) on the EFGM tracker's boundary, against "
                 f"{float(zero.get('b', np.nan)):.2f} mm for no motion (verdict {pb['verdict']}: {counts(pb)}; "
                 f"eigenmodes alone: {mb.get('verdict', '-')}).")
    if quick:
        lead += " Quick run: coarse phantom, few frames and seeds; not the study's numbers."
    lines.append(lead)
    lines += ["", "| protocol, SNR | tracker | method | positional error (mm), all vertices | interior vertices |",
              "|---|---|---|---|---|"]
    methods = ["efgm", "fem_p1", "efgm_modes_only", "fem_p1_modes_only", "nearest", "tracked", "zero_motion",
               "efgm_noise_free", "fem_p1_noise_free", "efgm_modes_only_noise_free", "fem_p1_modes_only_noise_free"]
    for (protocol, snr), d in frames.groupby(["protocol", "snr_db"]):
        for tracker in sorted(d.tracker.unique()):
            for m in methods:
                sel = _select(frames, protocol, snr, m, tracker)
                if not len(sel):
                    continue
                lines.append(f"| ({protocol}) {snr:g} dB | {tracker or '-'} | {m} | {_mean_sd(sel, 'error_mean')} | "
                             f"{_mean_sd(sel, 'interior_mean')} |")
    interior_text = (f"Interior vertices ({len(scene.interior)}) lie on no surface and are never measured." if not
                     scene.interior_fallback else "This mesh has no interior vertices: every vertex stands in.")
    lines += ["", "Mean over seeds and frames; ± the mean over frames of the sd over vertices. " + interior_text +
              " `nearest`: each vertex takes the "
              "mean measurement of its nearest measured nodes (no model); `tracked`: protocol (b)'s input itself, "
              "the tracked body's motion at every vertex; `*_modes_only`: the same filter with the eigenmodes "
              "alone; `*_noise_free`: the basis' least-squares fit to the exact boundary displacements of each "
              "frame (what the basis can represent).", ""]
    lines += ["## End-systolic strain (frame %d), RMSE over AHA segments 1-16" % es, "",
              "| protocol, SNR | tracker | method | circumferential | longitudinal | radial |", "|---|---|---|---|---|---|"]
    piv = rmse.groupby(["protocol", "snr_db", "tracker", "method", "component"]).rmse_segments.mean().unstack("component")
    for (protocol, snr, tracker, m), row in piv.iterrows():
        lines.append(f"| ({protocol}) {snr:g} dB | {tracker or '-'} | {m} | {row['circumferential']:.4f} | "
                     f"{row['longitudinal']:.4f} | {row['radial']:.4f} |")
    ts = scene.true_segments[:16]
    lines += ["", f"True segment strains at end-systole: circumferential {np.nanmean(ts[:, 0]):+.3f}, longitudinal "
              f"{np.nanmean(ts[:, 1]):+.3f}, radial {np.nanmean(ts[:, 2]):+.3f} (means over segments 1-16). "
              "`zero_strain` is the trivial estimate 0. Point-wise RMSEs are in strain_rmse.csv; bullseye.png "
              "shows the segments (protocol b: the EFGM tracker's boundary).", ""]
    c = cfg["claim"]
    lines += ["## Verdict", "", "Rule (fixed before the numbers): a cell per (protocol, tracker, SNR, metric), the "
              "metric per seed either the mean positional error over the frames at the interior vertices, or the "
              "mean over the three components of the end-systolic segment RMSE (one strain cell: the components "
              f"come from one displacement field). A cell is a win when EFGM's mean is lower than P1's by more than "
              f"{c['tie_margin']:.0%} and the {c['confidence']:.0%} Student-t interval of the per-seed difference "
              f"P1 - EFGM lies above 0, a loss in the reverse case, a tie otherwise; fewer than {c['min_decided']} "
              "decided cells is undecided. " + verdicts.RULE_TEXT, "",
              "| basis | protocol | tracker | SNR (dB) | metric | seeds | EFGM | P1 | EFGM / P1 | P1 - EFGM (CI) | outcome |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in pd.concat([cells, cells_modes]).iterrows():
        lines.append(f"| {r.basis} | {r.protocol} | {r.tracker or '-'} | {r.snr_db:g} | {r.metric} | {r.seeds} | "
                     f"{r.efgm:.4f} | {r.fem_p1:.4f} | {r.ratio:.3f} | {r.fem_minus_efgm:+.4f} ± "
                     f"{r.fem_minus_efgm_ci:.4f} | {r.outcome} |")
    lines += _reduced_filter_section(cfg, quick, basis, choice, check, run_timings, paper, int(truth.frames))
    lines += ["", "## Measurements and noise", "",
              "- Protocol (a): the true displacements of every endocardial and epicardial vertex plus Gaussian noise, "
              "sigma^2 = mean(z^2) / 10^(SNR/10) over all measured values and frames (the 2D study's definition); "
              "R = sigma^2 I (the noise level is known to the filter).",
              "- Protocol (b): the LV tracking study's tracked boundary (the EFGM body's and the P1 body's, each fed "
              "to both filters) at the vertices that feel image forces (below one slice from the base). R is per "
              "vertex diagonal in (normal, tangent, tangent) of the reference surface: sigma_n^2 is the tracker's "
              "mean squared normal error on a calibration sequence (noise draw %d, not an evaluation seed), measured "
              "against the truth (information the filter would not have in practice), and sigma_t^2 = %g sigma_n^2 "
              "(images.tangential_factor): the image forces act along the normal, so tangential motion is seen only "
              "through the elastic body. The tracker's measured tangential error is smaller than its normal one "
              "(table), because its error is mostly a normal undershoot of the wall motion, a bias rather than "
              "noise." % (cfg["filter"]["calibration_seed"], cfg["images"]["tangential_factor"]), ""]
    if len(trackers):
        lines += ["| tracker | SNR | sigma normal (mm) | sigma tangential used (mm) | tangential measured (mm) |",
                  "|---|---|---|---|---|"]
        for _, r in trackers.iterrows():
            lines.append(f"| {r.tracker} | {r.snr_db:g} | {r.sigma_normal_mm:.3f} | {r.sigma_tangential_mm:.3f} | "
                         f"{r.measured_sigma_tangential_mm:.3f} |")
        lines.append("")
    edges = calib[calib.at_grid_edge.astype(bool)]
    lines += ["- The force noise (the variance per frame of the held force's increments) is calibrated by the "
              "innovation likelihood on the calibration sequence, per model, basis and condition, over "
              f"{', '.join(f'{x:g}' for x in cfg['filter']['force_noise_grid'])} (calibration.csv). "
              + (f"**{len(edges)} of {len(calib)} calibrations chose an end of the grid** (not bracketed: "
                 + ", ".join(f"{r.protocol}/{r.tracker or '-'}/{r.snr_db:g} dB/{r.method}" for _, r in edges.iterrows())
                 + ")." if len(edges) else "Every maximum is inside the grid."), ""]
    nf = int(failures.failed.sum()) if len(failures) else 0
    lines += [f"Protocol (b) tracking failures: {nf} of {len(failures)} tracked sequences (failures.csv); "
              "filter failures (numerical trouble, counted and not scored): filter_failures.csv.", ""]
    lines += ["## Trajectories (Fig. 8 analogue)", "",
              "| protocol | method | loop closure (mm) | path length (mm) |", "|---|---|---|---|"]
    for _, r in closure.iterrows():
        lines.append(f"| {r.protocol} | {r.method} | {r.closure_mm:.3f} | {r.path_length_mm:.2f} |")
    lines += ["", "Loop closure: the mean distance between a point's first and last positions over "
              f"{cfg['score']['trajectory_points']} endocardial vertices (seed 0, {paper:g} dB; protocol (b): each "
              "model on its own tracker's boundary); the truth's cycle ends at rest, so a filter that barely moves "
              "also closes its loops: compare the path lengths (trajectories.png, trajectories.csv).", ""]
    t = run_timings["timings"]
    m = cfg["model"]
    lines += ["## Model, choices and run time", "",
              f"- Models: the LV tracking study's phantom ({len(scene.geometry.vertices)} vertices), transversely "
              f"isotropic along its helix fibres (E_f {m['E_fiber']:g}, E_cf {m['E_cross']:g} kPa, nu {m['nu']:g}: "
              f"the truth's material), density {m['density']:g} g/ml, Rayleigh damping {list(m['rayleigh'])} "
              "(every mode overdamped, slowest pole ~100 ms: the model lags a fast change, which the held force "
              "absorbs), base held in z by a penalty and in x and y by the truth's spring. Dynamic and linear; the "
              "truth is the fine P2 quasi-static cycle of the LV tracking study, evaluated exactly at the vertices "
              "and cell centroids.",
              "- Nothing but the boundary data drives the models: the force is a state held over each frame that "
              "drifts as a random walk; the load patterns (pressure, active tension) enter only the study's basis.",
              "- Strains: small strain of the recovered displacement at the cell centroids, projected on the cardiac "
              "frame of the reference shape; AHA segments by the long-axis thirds of the cavity and the azimuth "
              "(aha.py; no right ventricle, so segments are numbered from +x). The protocol (b) normals are the "
              "reference surface's, for every frame.",
              f"- Run time: {t['seconds']:.0f} s (truth and images {t['truth_and_images_s']:.0f} s, tracking "
              f"{t['tracking_s']:.0f} s, full-filter check {t['check_s']:.0f} s, models {t['models_s']:.0f} s, mode "
              f"choice {t['mode_choice_s']:.0f} s, protocol (a) {t['protocol_a_s']:.0f} s, (b) {t['protocol_b_s']:.0f} s); "
              f"peak memory {t['peak_rss_mb']:.0f} MB.", "",
              "Files: frames.csv (error per frame, method, tracker, seed), strain_segments.csv, strain_rmse.csv, "
              "cells.csv, calibration.csv, basis.csv, check.csv, check_frames.csv, trackers.csv, closure.csv, trajectories.csv, "
              "failures.csv, filter_failures.csv; figures error_per_frame, bullseye, trajectories, check (PNG + "
              "PDF); paraview/lv_motion.pvd (true and recovered displacements, errors and cardiac-frame strains, "
              f"every {cfg['score']['paraview_stride']} frames with end-systole and the last, protocol (a), seed 0); "
              "provenance.json, runtime.json."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_json([{"study": "lv_motion", "claim": "EFGM recovers the LV's motion and strain better than P1 (Figs. 8-10)",
                 "paper": "qualitative (EFGM strains more consistent over the cycle; no numbers)",
                 "ours": f"with the load corrections in the basis: {counts(verdict_)}; eigenmodes alone: "
                         f"{counts(verdict_modes)} ({verdict_modes['verdict']})",
                 "verdict": verdict_["verdict"], "verdict_modes_only": verdict_modes["verdict"]}], out / "claims.json")
