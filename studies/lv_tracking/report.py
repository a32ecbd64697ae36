"""Tables, the verdict and the generated README and claims.json of the LV tracking study."""

import numpy as np
import pandas as pd

from studies import verdicts
from studies.output import atomic_write_text, write_json
from studies.verdicts import RULE_TEXT as GRADED_RULE
from studies.verdicts import mcnemar, t_interval

CLAIM = ("Meshfree (EFGM) tolerates the large deformation of the 3D myocardium better than linear FEM "
         "without refinement (Fig. 4, Section IV.A.1)")
METHODS = ("efgm", "fem_p1")
ALL = ("efgm", "fem_p1", "static", "threshold")
LABEL = {"efgm": "EFGM", "fem_p1": "P1 FEM", "static": "frame 1 held still", "threshold": "threshold + marching cubes"}


def both_scored(frames):
    """The frames (snr, seed, frame) that both elastic bodies scored: where they are compared."""
    m = frames[frames.method.isin(METHODS) & ~frames.failed.astype(bool)]
    n = m.groupby(["snr_db", "seed", "frame"]).method.nunique()
    return set(n[n == len(METHODS)].index)


def summary_table(frames, cfg):
    """Per SNR and method: the symmetric mean surface distance and the paper's positional error (mean +- sd
    of the per-frame values over frames and seeds), Hausdorff, scored, failed and unconverged frames. The two
    bodies are summarised over the frames both scored (a body that fails early is not averaged over easier
    frames only); the baselines over every frame."""
    rows = []
    vox = cfg["image"]["spacing"][0]
    common = both_scored(frames)
    for (snr, method), g in frames.groupby(["snr_db", "method"], sort=True):
        ok = g[~g.failed.astype(bool)]
        if method in METHODS:
            ok = ok[[k in common for k in zip(ok.snr_db, ok.seed, ok.frame)]]
        conv = ok.converged.astype(bool) if "converged" in ok and method in METHODS else pd.Series(True, index=ok.index)
        rows.append({"snr_db": snr, "method": method, "frames_scored": len(ok), "frames_failed": int(g.failed.sum()),
                     "frames_unconverged": int((~conv).sum()),
                     "msd_mm": ok.msd.mean(), "msd_sd_mm": ok.msd.std(ddof=1), "msd_voxels": ok.msd.mean() / vox,
                     "node_error_mm": ok.node_error_mean.mean(), "node_error_sd_mm": ok.node_error_mean.std(ddof=1),
                     "node_error_voxels": ok.node_error_mean.mean() / vox,
                     "within_frame_sd_mm": ok.node_error_sd.mean(), "hausdorff_mm": ok.hausdorff.mean()})
    return pd.DataFrame(rows)


def cell_table(frames, cfg, paper):
    """One row per (SNR, frame): the static baseline's symmetric distance (is the frame covered?), and P1 - EFGM
    of the symmetric distance seed by seed with its interval, the ratio EFGM / P1 of the means, and the
    outcome (rule: :func:`verdict`); seeds where one method failed are counted."""
    claim = cfg["claim"]
    margin = claim["tie_margin"]
    rows = []
    for (snr, frame), g in frames.groupby(["snr_db", "frame"], sort=True):
        static = g[g.method == "static"].msd.mean()
        e = g[g.method == "efgm"].set_index("seed")
        f = g[g.method == "fem_p1"].set_index("seed")
        ok = e.index[~e.failed.astype(bool)].intersection(f.index[~f.failed.astype(bool)])
        row = {"snr_db": snr, "frame": frame, "static_msd": static, "covered": bool(static >= claim["min_static_error"]),
               "seeds": len(ok), "efgm_failed": int(e.failed.sum()), "fem_failed": int(f.failed.sum())}
        if len(ok):
            row["efgm_msd"] = e.loc[ok, "msd"].mean()
            row["fem_msd"] = f.loc[ok, "msd"].mean()
            row["ratio"] = row["efgm_msd"] / row["fem_msd"]
            row["threshold_msd"] = g[(g.method == "threshold") & g.seed.isin(ok)].msd.mean()
            row["efgm_node_error"] = e.loc[ok, "node_error_mean"].mean()
            row["fem_node_error"] = f.loc[ok, "node_error_mean"].mean()
        if len(ok) >= 2:
            diff = f.loc[ok, "msd"] - e.loc[ok, "msd"]
            row["fem_minus_efgm"], row["fem_minus_efgm_ci"] = t_interval(diff, claim["confidence"])
            lo, hi = row["fem_minus_efgm"] - row["fem_minus_efgm_ci"], row["fem_minus_efgm"] + row["fem_minus_efgm_ci"]
            size = verdicts.outcome(row["ratio"], margin)
            row["outcome"] = "win" if lo > 0 and size == "win" else "loss" if hi < 0 and size == "loss" else "tie"
        elif row["efgm_failed"] != row["fem_failed"]:
            row["outcome"] = "win" if row["fem_failed"] > row["efgm_failed"] else "loss"
        else:
            row["outcome"] = "tie"
        rows.append(row)
    return pd.DataFrame(rows)


def verdict(cells, failures, frames, cfg, paper):
    """The rule (README, fixed before the numbers): the covered cells (frames whose static symmetric distance is
    at least claim.min_static_error) at every SNR; a cell is a win when the interval of P1 - EFGM of the
    symmetric distance over the seeds lies above 0 and EFGM / P1 < 1 / (1 + tie_margin), a loss when it lies
    below 0 and the ratio > 1 + tie_margin, otherwise a tie; graded by studies.verdicts; one band down when P1
    fails significantly less often (exact McNemar over the runs, level 1 - confidence). Returns (verdict,
    details)."""
    c = cells[cells.covered]
    wins, losses, ties = verdicts.tally(c.outcome)
    word = verdicts.grade(wins, losses)
    fe = failures[failures.method == "efgm"].set_index(["snr_db", "seed"]).sort_index()
    ff = failures[failures.method == "fem_p1"].set_index(["snr_db", "seed"]).sort_index()
    b, cc, p = mcnemar(fe.frame > 0, ff.frame > 0)
    alpha = 1 - cfg["claim"]["confidence"]
    fails = "EFGM fails less" if p < alpha and b > cc else "FEM fails less" if p < alpha and cc > b else \
        "no difference shown"
    if fails == "FEM fails less":
        word = verdicts.lower(word)
    per_snr = "; ".join(f"{snr:g} dB: {w} wins, {lo} losses, {t} ties" for snr, g in c.groupby("snr_db", sort=True)
                        for w, lo, t in [verdicts.tally(g.outcome)])
    return word, {"cells": len(c), "wins": wins, "losses": losses, "ties": ties, "runs": len(fe), "per_snr": per_snr,
                  "efgm_failed": int((fe.frame > 0).sum()), "fem_failed": int((ff.frame > 0).sum()),
                  "mcnemar_p": p, "failures": fails}


def perspective(frames, cells, paper, margin):
    """What the verdict means in size: the EFGM - P1 difference relative to P1, the share of the static
    baseline's distance each body removes on the covered frames, and the model-free surface beside them."""
    c = cells[cells.covered & (cells.snr_db == paper)]
    if c.empty or "efgm_msd" not in c:
        return "No frame at the paper's SNR is a large deformation by the rule below."
    e, f, s0, th = c.efgm_msd.mean(), c.fem_msd.mean(), c.static_msd.mean(), c.threshold_msd.mean()
    rel = 100 * (f - e) / f
    text = (f"In size: on the {len(c)} large-deformation frames at {paper:g} dB (means over the seeds) EFGM's symmetric "
            f"surface distance is {abs(rel):.2g} % {'smaller' if rel >= 0 else 'larger'} than P1's ({e:.3g} against "
            f"{f:.3g} mm; the tie margin is {100 * margin:g} %). Both bodies recover only part of the motion: the frame-1 "
            f"shape held still is off by {s0:.3g} mm there, EFGM removes {100 * (1 - e / s0):.2g} % and P1 "
            f"{100 * (1 - f / s0):.2g} % of that distance, and their distance grows with the deformation "
            "(`error_per_frame.png`).")
    if th < min(e, f):
        text += (f" The model-free threshold surface, {th:.3g} mm, is better than both: with these parameters (the "
                 "force scale against the body's stiffness is one untuned choice, `config.toml`) the elastic body "
                 "costs accuracy on these images instead of adding it.")
    return text


def pm(a, b, digits=3):
    return f"{a:.{digits}g} ± {b:.2g}" if np.isfinite(b) else f"{a:.{digits}g}"


def verdict_sentence(word, d):
    return (f"{d['wins']} wins, {d['losses']} losses and {d['ties']} ties over {d['cells']} covered (SNR, frame) "
            f"cells ({d['per_snr'] or 'none covered'}); runs that failed: EFGM {d['efgm_failed']}, P1 {d['fem_failed']} of {d['runs']} (exact McNemar "
            f"p = {d['mcnemar_p']:.2g}: {d['failures']}) -> **{word}**")


def quadrature_section(cfg, quad):
    from studies.lv_tracking.quadrature import chosen_order
    rows = quad.to_dict("records")
    pick = chosen_order(rows, cfg["quadrature"]["tolerance"])
    paper = next((r for r in rows if r["method"] == "efgm" and r["order"] == "paper"), None)
    used = cfg["snake"]["efgm_quadrature_order"]
    lines = ["## Which EFGM quadrature", "",
             "The phantom with the truth's material and a unit endocardial pressure, solved on the tracked bodies' "
             "nodes and scored against the P2 truth (relative L2 error of the nodal displacements; time of "
             "discretize + solve, one run after a warm-up):", "",
             "| method | Gauss points per direction and cell | quadrature points | seconds | relative L2 error |",
             "|---|---|---|---|---|"]
    for r in rows:
        name = "EFGM" if r["method"] == "efgm" else "P1 FEM"
        order = "-" if r["method"] != "efgm" else "the paper's rule (background cells)" if r["order"] == "paper" \
            else r["order"]
        err = f"{r['relative_l2']:.3g}" if np.isfinite(r["relative_l2"]) else f"rejected: {r['rejected']}"
        lines.append(f"| {name} | {order} | {r['points']} | {r['seconds']:.3g} | {err} |")
    tol = 100 * cfg["quadrature"]["tolerance"]
    lines += ["", f"Rule (before the numbers): the cheapest order whose error is within {tol:g} % of the most accurate "
              f"order's. It picks order {pick}; the tracking uses order {used}"
              + (" (the same)." if pick == used else " (configured before this table: the timings are of one run "
                 "on a shared machine, so a close call may go either way between runs)."), ""]
    if paper is not None and np.isfinite(paper["relative_l2"]):
        best = min(r["relative_l2"] for r in rows if r["method"] == "efgm" and r["order"] != "paper"
                   and np.isfinite(r["relative_l2"]))
        lines[-2] = lines[-2] + (f" The paper's rule puts {paper['points']} points in the shell and takes "
                                          f"{paper['seconds']:.3g} s for an error of {paper['relative_l2']:.3g} (the best "
                                          f"mesh-cell order: {best:.3g}).")
    return lines


def write(out, cfg, quick, truth, summary, cells, failures, frames, verdict_, image_rows, paper, truth_seconds,
          quad, timings):
    word, det = verdict_
    st, t, im, sn = truth.stats, cfg["truth"], cfg["image"], cfg["snake"]
    at = summary[summary.snr_db == paper].set_index("method")
    lines = ["# 3D left-ventricle tracking (paper Fig. 4) — generated by `python -m studies.lv_tracking`"
             + (" --quick" if quick else ""), ""]

    def err(m, key="msd"):
        if m not in at.index or not at.loc[m, "frames_scored"]:
            return "no scored frame"
        r = at.loc[m]
        return f"{pm(r[f'{key}_mm'], r[f'{key}_sd_mm'])} mm ({r[f'{key}_voxels']:.2g} voxels)"
    lines += [f"**Claim ({CLAIM}): {word}.** At the paper's {paper:g} dB the symmetric distance between the tracked "
              f"and the true endo- and epicardial surfaces over all frames and seeds (mean ± sd of the per-frame "
              f"values) is EFGM {err('efgm')} and P1 {err('fem_p1')}; holding the frame-1 shape still scores "
              f"{err('static')}, and a model-free threshold surface per frame {err('threshold')}. The paper's "
              f"positional error (tracked boundary nodes to the true surface): EFGM {err('efgm', 'node_error')}, P1 "
              f"{err('fem_p1', 'node_error')}. By the rule below: " + verdict_sentence(word, det) + ".",
              "", perspective(frames, cells, paper, cfg["claim"]["tie_margin"]), ""]
    lines += ["## Errors per method and SNR", "",
              "| SNR (dB) | method | frames scored | failed | stopped at the step cap | symmetric surface distance (mm) "
              "| in-plane voxels | node error (mm) | Hausdorff (mm) |", "|---|---|---|---|---|---|---|---|---|"]
    for _, r in summary.iterrows():
        cap = r.frames_unconverged if r.method in METHODS else "-"
        lines.append(f"| {r.snr_db:g} | {LABEL[r.method]} | {r.frames_scored} | {r.frames_failed} | {cap} | "
                     f"{pm(r.msd_mm, r.msd_sd_mm)} | {r.msd_voxels:.3g} | {pm(r.node_error_mm, r.node_error_sd_mm)} | "
                     f"{r.hausdorff_mm:.3g} |")
    lines += ["", "The bodies are summarised over the frames both scored; the node error of the threshold surface "
              "is over its marching-cubes vertices (denser than the bodies' nodes), so compare it by the symmetric "
              "distance, which integrates both surfaces by area."]
    lines += ["", "## The verdict rule (fixed before the numbers)", "",
              f"The claim is about large deformations, so it covers the frames where the frame-1 shape held still is "
              f"off by at least {cfg['claim']['min_static_error']:g} mm (one in-plane voxel), at every SNR. In each "
              f"covered (SNR, frame) cell the difference P1 − EFGM of the symmetric surface distance is taken seed by "
              f"seed (both methods see the same images) with a {100 * cfg['claim']['confidence']:g} % Student-t "
              f"interval. A win needs the interval above 0 and EFGM's mean distance more than "
              f"{100 * cfg['claim']['tie_margin']:g} % below P1's (ratio < 1 / {1 + cfg['claim']['tie_margin']:g}); a "
              "loss the mirror image; anything else is a tie (the tie margin: consecutive frames of one sequence are "
              "not independent, and a steady small gap between two bodies on identical images is significant but "
              "not a difference in tolerance). With one seed, or none where both succeeded, a cell is a tie unless "
              "only one method failed there: a win for the other. Failures are compared run by run with the exact "
              "McNemar test; when P1 fails significantly less often, the grade drops one band.", "", GRADED_RULE, "",
              f"- {verdict_sentence(word, det)}.", ""]
    fails = failures[failures.frame > 0]
    lines += ["## Failures", ""]
    if fails.empty:
        lines += ["No run failed: no divergence, no surface left the image, no fold (det(I + grad u) > 0 at every "
                  "cell centroid and at the 8 Gauss points of every cell, every frame, both methods).", ""]
    else:
        lines += ["| method | SNR (dB) | seed | first failed frame | reason |", "|---|---|---|---|---|"]
        lines += [f"| {LABEL[r.method]} | {r.snr_db:g} | {r.seed} | {r.frame} | {r.reason} |" for _, r in fails.iterrows()]
        lines += [""]
    cap = summary[summary.method.isin(METHODS)].frames_unconverged.sum()
    lines += [f"Frames that stopped at the step cap ({cfg['snake']['max_iterations']} steps) before moving less than "
              f"{cfg['snake']['tol']:g} mm per step: {int(cap)} over both methods (scored as they stand; "
              "`evolution.csv` has the steps of every frame).", ""]
    lines += quadrature_section(cfg, quad)
    ps = st["peak_strain"]
    lines += ["## The phantom, the ground truth and the images", "",
              f"- Phantom: the Land et al. (2015) LV shell × {cfg['phantom']['scale']:g} (meshfree.scene.lv), "
              f"{len(truth_body_vertices(cfg, quick))} nodes for both tracked bodies (the paper: 1746). Helix fibres "
              f"{cfg['phantom']['helix_endo']:+g}° (endo) to {cfg['phantom']['helix_epi']:+g}° (epi).",
              f"- Ground truth (neither compared model): P2 tetrahedra on a finer mesh of the same shell "
              f"({st['vertices']} vertices, {st['dofs']} dofs), transversely isotropic, E_f = {t['E_fiber']:g} kPa, "
              f"E_cf = {t['E_cross']:g} kPa (ratio of the 2D study), ν = {t['nu']:g}; base held in z, in x and y by a "
              f"{t['base_spring']:g} kPa/mm spring; quasi-static and linear, so the cycle is p(t) u_p + T(t) u_a. "
              f"Active tension peak {st['tension_peak']:.3g} kPa at {st['peak_time']:g} ms (set so the mean mid-wall "
              f"circumferential strain there is {t['target_circumferential']:g}), pressure peak "
              f"{t['pressure_peak']:g} kPa. Strains at that frame (mean over mid-wall points): circumferential "
              f"{ps['circumferential']:.3g}, longitudinal {ps['longitudinal']:.3g}, radial {ps['radial']:.3g} "
              "(the physiological targets are about −0.15…−0.2, −0.1…−0.15, +0.3: this linear, nearly incompressible "
              "model with a base held in z thickens and shortens less than a heart). Cavity volume "
              f"{st['cavity_volume'][0] / 1e3:.3g} ml at frame 1, smallest at frame {st['end_systole_frame']} "
              f"(ejection fraction {100 * st['ejection_fraction']:.3g} %); the wall's own volume changes by "
              f"{100 * st['wall_volume_change']:+.2g} % there (linear kinematics, ν = {t['nu']:g}, and the hydrostatic "
              f"part of the active stress; a real wall keeps its volume within a few per cent). Solve time {st['seconds']:.3g} s; the "
              f"truth and the clean images took {truth_seconds:.3g} s in this run (0 when cached).",
              "- Why the pressure is small: the linear passive model inflates by about "
              f"{100 * st['unit_strain_pressure'][0]:.2g} % circumferential strain per kPa, so a systolic pressure of "
              "12 kPa would balloon it; the stiffening of contracting muscle is not modelled.",
              f"- Images: {' × '.join(map(str, im['shape']))} voxels of {' × '.join(f'{s:g}' for s in im['spacing'])} mm, "
              f"myocardium {im['myocardium']:g}, blood {im['blood']:g}, background {im['background']:g}, partial volume "
              f"by {' × '.join(map(str, im['supersample']))} samples per voxel near the wall; Gaussian noise of sd "
              "σ = contrast / 10^(SNR/20) (per SNR in `images.csv`). The 2D snake study's mean-power definition "
              "(10 log10 of the mean squared intensity over σ²) would call the same noise "
              + ", ".join(f"{r.power_snr_db:.2g}" for r in image_rows.itertuples()) + " dB here: the myocardium fills "
              f"{100 * image_rows.myocardium_fraction.iloc[0]:.2g} % of the field of view, so these images are far "
              "noisier than the 2D study's at the same nominal SNR.",
              f"- Tracking: the elastic body (E = {sn['E']:g} kPa, ν = {sn['nu']:g}, isotropic), GVF force × "
              f"{sn['force_scale']:g} kPa on endo and epi (none within {sn['base_margin']:g} mm of the base), base "
              f"held in z; τ = {sn['tau']:g}, at most {sn['max_iterations']} steps per frame; GVF μ = "
              f"{cfg['gvf']['mu']:g} on the edge map of the image smoothed by {cfg['gvf']['edge_sigma']:g} mm. The "
              "same nodes, surfaces, forces and parameters for EFGM and P1; only the shape functions differ. Tracking time "
              "per sequence (median): " + ", ".join(f"{LABEL[m]} {timings[timings.method == m].tracking_seconds.median():.3g} s"
                                                    for m in METHODS) + " (`timings.csv`).",
              f"- Scores: distances to the true endo and epi surfaces below z = base − {cfg['score']['base_margin']:g} mm "
              "(meshfree.imaging.metrics: exact point-to-triangle distances). The node error is the paper's (each "
              "tracked boundary node to the true surface); the symmetric surface distance counts both directions.",
              ""]
    lines += ["Files: `frames.csv` (the scores of every scored frame, method, SNR and seed), `evolution.csv` (steps "
              "per frame of the elastic bodies, and whether they converged), `summary.csv`, `cells.csv` (the verdict's "
              "cells), `failures.csv`, `truth.csv` (loads, cavity volume per frame), `images.csv`, `timings.csv`, "
              "`quadrature.csv` and `quadrature_timings.csv` (the EFGM rule above), `fig4.png` (slices at frames 1, 4, 7, "
              "10, 13 and at the smallest cavity), `error_per_frame.png`, `paraview/` (the tracked and true surfaces "
              "per frame as `.vtu` with a `.pvd` time series per surface; the clean and the noisy images of the Fig. 4 "
              "frames as `.vti`), `provenance.json`. Parameters: `config.toml`. A whole sequence (every frame's noisy "
              "and clean volume, ~18 MB per noise draw) is written on demand by `python -m studies.lv_tracking.export "
              "OUT [--snr DB] [--seed K]`, with the study's noise draws."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    claims = [{"study": "lv_tracking", "claim": CLAIM, "paper": "qualitative (figure; errors not tabulated)",
               "ours": f"{paper:g} dB: EFGM {err('efgm')}, P1 {err('fem_p1')}, still {err('static')}; "
                       + verdict_sentence(word, det).replace("**", ""), "verdict": word}]
    write_json(claims, out / "claims.json")


def truth_body_vertices(cfg, quick):
    from studies.lv_tracking import tracking
    return tracking.body_scene(cfg, quick).domain.vertices
