"""Verdict cells and the README of the LV motion study."""

import numpy as np
import pandas as pd

from studies import verdicts
from studies.output import atomic_write_text, write_json
from studies.verdicts import t_interval

METRICS = ("position", "circumferential", "longitudinal", "radial")


def per_seed(frames, rmse, methods):
    """(protocol, snr_db, seed, method) -> the mean positional error over frames and vertices, and the
    segment strain RMSE per component."""
    pos = frames[frames.method.isin(methods)].groupby(["protocol", "snr_db", "seed", "method"])
    out = pos.error_mean.mean().rename("position").reset_index()
    r = rmse[rmse.method.isin(methods)].pivot_table(index=["protocol", "snr_db", "seed", "method"],
                                                    columns="component", values="rmse_segments")
    return out.merge(r.reset_index(), on=["protocol", "snr_db", "seed", "method"])


def cell_table(frames, rmse, cfg, suffix=""):
    """One cell per (protocol, SNR, metric): the means of EFGM and P1 (the basis variant ``suffix``) over the
    seeds, the interval of the per-seed difference P1 - EFGM, and the outcome (win: EFGM lower by more than
    the tie margin and the interval above 0; loss: the reverse; otherwise a tie)."""
    c = cfg["claim"]
    me_, mp_ = "efgm" + suffix, "fem_p1" + suffix
    d = per_seed(frames, rmse, (me_, mp_))
    rows = []
    for (protocol, snr), g in d.groupby(["protocol", "snr_db"]):
        e = g[g.method == me_].set_index("seed")
        p = g[g.method == mp_].set_index("seed")
        seeds = e.index.intersection(p.index)
        for metric in METRICS:
            diff = (p.loc[seeds, metric] - e.loc[seeds, metric]).to_numpy()
            me, mp = float(e.loc[seeds, metric].mean()), float(p.loc[seeds, metric].mean())
            mean_diff, half = t_interval(diff, c["confidence"]) if len(diff) > 1 else (float(diff.mean()), np.inf)
            ratio = me / mp if mp > 0 else np.nan
            out = verdicts.outcome(ratio, c["tie_margin"])
            if out == "win" and not mean_diff - half > 0:
                out = "tie"
            if out == "loss" and not mean_diff + half < 0:
                out = "tie"
            rows.append({"basis": "modes only" if suffix else "modes + load corrections", "protocol": protocol,
                         "snr_db": snr, "metric": metric, "seeds": int(len(seeds)),
                         "efgm": me, "fem_p1": mp, "ratio": ratio, "fem_minus_efgm": mean_diff,
                         "fem_minus_efgm_ci": half, "outcome": out})
    return pd.DataFrame(rows)


def verdict(cells):
    """The graded verdict over the cells, overall and per protocol."""
    def one(c):
        word, text = verdicts.summary(list(c.outcome))
        return {"verdict": word, "text": text, "wins": int((c.outcome == "win").sum()),
                "losses": int((c.outcome == "loss").sum()), "ties": int((c.outcome == "tie").sum())}
    out = one(cells)
    out["protocols"] = {p: one(g) for p, g in cells.groupby("protocol")}
    return out


def counts(v):
    """"W wins, L losses, T ties" with singular forms."""
    def n(k, word):
        k = int(v.get(k, 0))
        return f"{k} {word if k == 1 else word + ('es' if word == 'loss' else 's')}"
    return ", ".join((n("wins", "win"), n("losses", "loss"), n("ties", "tie")))


def _mean_sd(frames, protocol, snr, method, key="error_mean"):
    d = frames[(frames.protocol == protocol) & (frames.snr_db == snr) & (frames.method == method)]
    if not len(d):
        return "-"
    per_seed = d.groupby("seed")[key].mean()
    sd_key = key.replace("mean", "sd")
    return f"{per_seed.mean():.3f} ± {d[sd_key].mean():.3f}"


def write(out, cfg, tcfg, quick, truth, scene, frames, rmse, cells, verdict_, cells_modes, verdict_modes, basis,
          choice, check, calib, closure, failures, run_timings, paper):
    es = scene.es + 1
    pa, pb = verdict_["protocols"].get("a"), verdict_["protocols"].get("b")
    err = per_seed(frames, rmse, ("efgm", "fem_p1", "efgm_modes_only", "fem_p1_modes_only"))
    at = err[(err.snr_db == paper)].groupby(["protocol", "method"]).position.mean()
    zero = frames[(frames.method == "zero_motion") & (frames.snr_db == paper)].groupby("protocol").error_mean.mean()
    tracked = frames[frames.method.isin(("efgm_tracked", "fem_p1_tracked"))].groupby("method").error_mean.mean()

    def g(protocol, method):
        return float(at.get((protocol, method), np.nan))
    lines = ["# 3D LV motion recovery and strain from boundary data (paper Figs. 8-10)", ""]
    lead = (f"**Claim: EFGM recovers the LV's motion and strain better than P1 here: {verdict_['verdict']}** "
            f"({counts(verdict_)} over the (protocol, SNR, "
            "metric) cells).")
    if pa is not None:
        ma = verdict_modes["protocols"].get("a", {})
        lead += (f" With the true boundary displacements plus noise (protocol a) the verdict is **{pa['verdict']}** "
                 f"({counts(pa)}): at {paper:g} dB the mean "
                 f"positional error is {g('a', 'efgm'):.3f} mm (EFGM) against {g('a', 'fem_p1'):.3f} mm (P1), "
                 f"where not moving at all scores {float(zero.get('a', np.nan)):.2f} mm. Most of that accuracy "
                 "comes from the basis knowing the two load patterns (pressure, active tension) as static "
                 f"corrections: with the eigenmodes alone the errors are {g('a', 'efgm_modes_only'):.3f} and "
                 f"{g('a', 'fem_p1_modes_only'):.3f} mm, and the verdict, judged the same way, is "
                 f"**{ma.get('verdict', '-')}** ({counts(ma)}).")
    if pb is not None:
        lead += (f" With the boundary tracked through the images (protocol b) the verdict is **{pb['verdict']}** "
                 f"({counts(pb)}): the tracker's own error "
                 f"({float(tracked.mean()):.2f} mm) passes through, {g('b', 'efgm'):.2f} and {g('b', 'fem_p1'):.2f} mm "
                 f"against {float(zero.get('b', np.nan)):.2f} mm for no motion.")
    if quick:
        lead += " Quick run: coarse phantom, few frames and seeds; not the study's numbers."
    lines.append(lead)
    lines += ["", "| protocol, SNR | method | positional error (mm), all vertices | mid-wall vertices |",
              "|---|---|---|---|"]
    methods = ["efgm", "fem_p1", "efgm_modes_only", "fem_p1_modes_only", "nearest", "zero_motion", "efgm_noise_free",
               "fem_p1_noise_free", "efgm_modes_only_noise_free", "fem_p1_modes_only_noise_free", "efgm_tracked",
               "fem_p1_tracked"]
    for (protocol, snr), _ in frames.groupby(["protocol", "snr_db"]):
        for m in methods:
            a = _mean_sd(frames, protocol, snr, m)
            if a == "-":
                continue
            lines.append(f"| ({protocol}) {snr:g} dB | {m} | {a} | {_mean_sd(frames, protocol, snr, m, 'midwall_mean')} |")
    lines += ["", "Mean over seeds and frames; ± the mean over frames of the sd over vertices. `nearest`: each "
              "vertex takes the mean measurement of its nearest measured nodes (no model; in protocol (b) the EFGM "
              "tracker's boundary); `*_modes_only`: the same filter with the eigenmodes alone (no load "
              "patterns); `*_noise_free`: the "
              "basis' least-squares fit to the exact boundary displacements of each frame (what the model can "
              "represent); `*_tracked`: protocol (b)'s input itself at the vertices (the tracked body).", ""]
    lines += ["## End-systolic strain (frame %d), RMSE over AHA segments 1-16" % es, "",
              "| protocol, SNR | method | circumferential | longitudinal | radial |", "|---|---|---|---|---|"]
    piv = rmse.groupby(["protocol", "snr_db", "method", "component"]).rmse_segments.mean().unstack("component")
    for (protocol, snr, m), row in piv.iterrows():
        lines.append(f"| ({protocol}) {snr:g} dB | {m} | {row['circumferential']:.4f} | {row['longitudinal']:.4f} | "
                     f"{row['radial']:.4f} |")
    ts = scene.true_segments[:16]
    lines += ["", f"True segment strains at end-systole: circumferential {np.nanmean(ts[:, 0]):+.3f}, longitudinal "
              f"{np.nanmean(ts[:, 1]):+.3f}, radial {np.nanmean(ts[:, 2]):+.3f} (means over segments 1-16). "
              "`zero_strain` is the trivial estimate 0. Point-wise RMSEs are in strain_rmse.csv; bullseye.png "
              "shows the segments.", ""]
    lines += ["## Verdict", "", "Rule (fixed before the numbers): a cell per (protocol, SNR, metric), the metric "
              "the mean positional error over frames and vertices or the segment RMSE of one strain component, per "
              f"seed. A cell is a win when EFGM's mean is lower than P1's by more than {cfg['claim']['tie_margin']:.0%} "
              f"and the {cfg['claim']['confidence']:.0%} Student-t interval of the per-seed difference P1 - EFGM lies "
              "above 0, a loss in the reverse case, a tie otherwise. " + verdicts.RULE_TEXT, "",
              "| protocol | SNR (dB) | metric | seeds | EFGM | P1 | EFGM / P1 | P1 - EFGM (CI) | outcome |",
              "|---|---|---|---|---|---|---|---|---|"]
    for _, c in cells.iterrows():
        lines.append(f"| {c.protocol} | {c.snr_db:g} | {c.metric} | {c.seeds} | {c.efgm:.4f} | {c.fem_p1:.4f} | "
                     f"{c.ratio:.3f} | {c.fem_minus_efgm:+.4f} ± {c.fem_minus_efgm_ci:.4f} | {c.outcome} |")
    lines += ["", f"With the eigenmodes alone (no load patterns in the basis), the same rule gives "
              f"**{verdict_modes['verdict']}** ({verdict_modes['wins']} wins, {verdict_modes['losses']} losses, "
              f"{verdict_modes['ties']} ties; cells.csv, basis \"modes only\")."]
    lines += ["", "## The reduced filter", ""]
    for suffix, what in (("", "eigenmodes + 2 static corrections"), ("_modes_only", "eigenmodes alone")):
        for m in ("efgm", "fem_p1"):
            b = basis[(basis.method == m) & (basis.corrections == (suffix == ""))]
            if not len(b) or m not in choice.get(suffix, {}):
                continue
            chosen = b[b.modes == choice[suffix][m]].iloc[0]
            lines.append(f"- {m}{suffix}: {choice[suffix][m]} {what} ({int(chosen.states)} states), chosen by the "
                         f"largest calibration likelihood among {', '.join(str(k) for k in b.modes)}; the "
                         f"eigenmodes alone capture {chosen.static_capture_pressure:.1%} of the static pressure "
                         f"response and {chosen.static_capture_tension:.1%} of the active-tension one; lowest "
                         f"period {chosen.lowest_period_ms:.0f} ms.")
    ft = {r["method"]: r for r in run_timings["filter"]}
    lines.append("- Filter time per frame (median over runs, after the model and basis are built): " + ", ".join(
        f"{m} {ft[m]['filter_seconds_per_frame_median'] * 1e3:.1f} ms" for m in ft) + ".")
    if len(check):
        lines += ["", "Against the full filter on a coarse LV (%d vertices, %d dofs; protocol (a), %g dB, seed 0; "
                  "check.csv, check.png):" % (check.nodes.iloc[0], check.dofs.iloc[0], paper), "",
                  "| method | modes | states | largest per-frame mean difference (mm) | relative to the full "
                  "filter's error | reduced error (mm) | full filter error (mm) |", "|---|---|---|---|---|---|---|"]
        for _, c in check.iterrows():
            lines.append(f"| {c.method} | {c.modes} | {c.states} | {c.max_difference_mm:.4f} | "
                         f"{c.max_relative_difference:.3f} | {c.mean_error_reduced_mm:.4f} | {c.mean_error_full_mm:.4f} |")
        lines += ["", "The difference falls as modes are added (with every mode the two filters are the same: "
                  "tests/test_reduced_kalman.py), but slowly, and the full filter is the less accurate one: its "
                  "force noise reaches every dof, so its high modes follow the measurement noise, which a "
                  "truncated basis cannot. Agreement with the full filter therefore does not pick the mode count; "
                  "the calibration likelihood (no truth involved) does."]
    lines += ["", "## Measurements and noise", "",
              "- Protocol (a): the true displacements of every endocardial and epicardial vertex plus Gaussian noise, "
              "sigma^2 = mean(z^2) / 10^(SNR/10) over all measured values and frames (the 2D study's definition); "
              "R = sigma^2 I.",
              "- Protocol (b): the LV tracking study's tracked boundary (each model's own tracker: EFGM body for the "
              "EFGM filter, P1 for P1) at the vertices that feel image forces (below one slice from the base). "
              "R is per vertex diagonal in (normal, tangent, tangent): the image forces act along the normal, so "
              "tangential motion is seen only through the elastic body. Both variances are the tracker's own "
              "error, measured on a calibration sequence (noise draw %d, not among the evaluation seeds) against "
              "the truth." % cfg["filter"]["calibration_seed"], ""]
    lines += ["| protocol | SNR | method | sigma normal (mm) | sigma tangential (mm) | force noise |", "|---|---|---|---|---|---|"]
    for _, c in calib.iterrows():
        lines.append(f"| {c.protocol} | {c.snr_db:g} | {c.method} | {c.sigma_normal_mm:.3f} | "
                     f"{c.sigma_tangential_mm:.3f} | {c.force_noise:g} |")
    lines += ["", "- The force noise (the variance per frame of the held force's increments) is calibrated by "
              "the innovation likelihood on the calibration sequence, per model and condition, over "
              f"{', '.join(f'{x:g}' for x in cfg['filter']['force_noise_grid'])}.", ""]
    if len(failures):
        nf = int(failures.failed.sum())
        lines += [f"Protocol (b) tracking failures: {nf} of {len(failures)} sequences (failures.csv).", ""]
    lines += ["## Trajectories (Fig. 8 analogue)", "",
              "| protocol | method | loop closure (mm) | path length (mm) |", "|---|---|---|---|"]
    for _, c in closure.iterrows():
        lines.append(f"| {c.protocol} | {c.method} | {c.closure_mm:.3f} | {c.path_length_mm:.2f} |")
    lines += ["", "Loop closure: the mean distance between a point's first and last positions (trajectories.png, "
              "trajectories.csv); the truth's cycle ends at rest.", ""]
    t = run_timings["timings"]
    lines += ["## Model, choices and run time", "",
              f"- Models: the LV tracking study's phantom ({len(scene.geometry.vertices)} vertices), transversely "
              f"isotropic along its helix fibres (E_f {cfg['model']['E_fiber']:g}, E_cf {cfg['model']['E_cross']:g} "
              f"kPa, nu {cfg['model']['nu']:g}: the truth's material), density {cfg['model']['density']:g} g/ml, "
              f"Rayleigh damping {list(cfg['model']['rayleigh'])} (every mode overdamped), base held in z by a "
              "penalty and in x and y by the truth's spring. Dynamic and linear; the truth is the fine P2 "
              "quasi-static cycle of the LV tracking study, evaluated exactly at the vertices and cell centroids.",
              "- Nothing but the boundary data drives the models: the force is a state held over each frame that "
              "drifts as a random walk; the load patterns (pressure, active tension) enter only the basis.",
              "- Strains: small strain of the recovered displacement at the cell centroids, projected on the cardiac "
              "frame; AHA segments by the long-axis thirds of the cavity and the azimuth (aha.py; no right "
              "ventricle, so segments are numbered from +x).",
              f"- Run time: {t['seconds']:.0f} s (truth and images {t['truth_and_images_s']:.0f} s, tracking "
              f"{t['tracking_s']:.0f} s, full-filter check {t['check_s']:.0f} s, mode choice {t['mode_choice_s']:.0f} s, "
              f"protocol (a) {t['protocol_a_s']:.0f} s, (b) {t['protocol_b_s']:.0f} s); peak memory "
              f"{t['peak_rss_mb']:.0f} MB.", "",
              "Files: frames.csv (error per frame, method, seed), strain_segments.csv, strain_rmse.csv, cells.csv, "
              "calibration.csv, basis.csv, check.csv, closure.csv, trajectories.csv, failures.csv; figures "
              "error_per_frame, bullseye, trajectories, check (PNG + PDF); paraview/lv_motion.pvd (displacements, "
              "errors and strains per frame); provenance.json, runtime.json."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    write_json([{"study": "lv_motion", "claim": "EFGM recovers the LV's motion and strain better than P1 here",
                 "evidence": f"{verdict_['wins']} wins, {verdict_['losses']} losses, {verdict_['ties']} ties",
                 "verdict": verdict_["verdict"]}], out / "claims.json")
