"""The extremes study's generated README.md: conventions, the tolerance rule of each sweep, the ranges
table, findings read from the tables, the failure modes and the set-up."""

import numpy as np
import pandas as pd

from studies.extremes.common import NA, SWEEPS
from studies.output import atomic_write_text


def rule_text(sweep, c):
    """One sentence: the tolerance rule of a sweep's table ``c[sweep]``."""
    t = c[sweep]
    reference = {"penalty": "the exact-constraint solution (EFGM Lagrange, FEM strong Dirichlet)",
                 "dilation": "the solution at the comfortable dilation (" + ", ".join(
                     f"{v:g} {b}" for b, v in c["dilation"]["comfortable"].items()) + ")",
                 "min_neighbours": f"the solution with min_neighbours = {c['min_neighbours']['comfortable']}",
                 "quadrature": f"the solution on cells_x = {c['quadrature']['comfortable']:g} with the same order",
                 "irregularity": "the same method's solution on the regular nodes (worst seed for the jitter)"}
    knob = {"poisson": "nu", "cg": "nu", "snake_tau": "tau"}.get(sweep, "")
    comfortable = t.get("comfortable", "")
    if t["kind"] == "absolute":
        return (f"distance from {reference.get(sweep, 'the reference solution')} at the same spacing, relative to the "
                f"exact solution (larger of L2 and energy), <= {t['tolerance']:g}")
    if t["kind"] == "deviation":
        band = (f"({t['tolerance']:g} x that value + {t.get('absolute', 0.0):g})" if t["tolerance"]
                else f"{t.get('absolute', 0.0):g}")
        extra = "; the evolution converged" if sweep == "snake_tau" else ""
        return f"{t['metric']} within +-{band} of its value at {knob} = {comfortable:g}{extra}"
    return f"{t['metric']} <= {t['tolerance']:g} x its value at {knob} = {comfortable:g} (solver effort, not accuracy)"


def _g(x):
    return "n/a" if x == NA else f"{x:.4g}"


def _md_table(df, cols):
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            cells.append(_g(v) if isinstance(v, float) else str(v).replace("|", "/"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def findings(tables, cfg):
    """Data-driven sentences per sweep."""
    out = []
    t = tables["penalty"]
    pen = t[(t.constraint == "penalty") & ~t.failed]
    for method, d in pen.groupby("method", sort=True):
        best = d.loc[d.l2_error.idxmin()]
        out.append(f"- penalty, {method}: smallest L2 error {best.l2_error:.3g} at alpha_factor {best.alpha_factor:g}; "
                   f"L2 error {d.l2_error.iloc[0]:.3g} at {d.alpha_factor.iloc[0]:g} and {d.l2_error.iloc[-1]:.3g} at "
                   f"{d.alpha_factor.iloc[-1]:g}; condition of K + K^b {d.system_cond.min():.2g} .. "
                   f"{d.system_cond.max():.2g}.")
    refs = t[(t.constraint != "penalty") & ~t.failed]
    out.append("- penalty references (no alpha): " + "; ".join(
        f"{r.method} L2 {r.l2_error:.3g}, energy {r.energy_error:.3g}, cond {r.system_cond:.2g}" for _, r in refs.iterrows())
        + f". Failed penalty runs: {int(t.failed.sum())} — an over-constraining or ill-conditioned penalty is "
        "silent (the LU residual check in solve_linear passes); only the error shows it.")
    t = tables["poisson"]
    for method, d in t.groupby("method", sort=True):
        d = d.sort_values("nu")
        ok = d[~d.failed]
        if len(ok) >= 2:
            out.append(f"- poisson, {method}: energy error {ok.energy_error.iloc[0]:.3g} at nu = {ok.nu.iloc[0]:g} -> "
                       f"{ok.energy_error.iloc[-1]:.3g} at nu = {ok.nu.iloc[-1]:g} "
                       f"(x{ok.energy_error.iloc[-1] / ok.energy_error.iloc[0]:.3g}); condition "
                       f"{ok.system_cond.iloc[0]:.2g} -> {ok.system_cond.iloc[-1]:.2g}.")
    paper = t[(t.nu == 0.47) & ~t.failed].set_index("method")
    base = t[(t.nu == cfg["poisson"]["comfortable"]) & ~t.failed].set_index("method")
    if len(paper):
        out.append("- poisson at the paper's nu = 0.47: energy error / its value at nu = 0.3: " + ", ".join(
            f"{m} x{paper.energy_error[m] / base.energy_error[m]:.3g}" for m in paper.index if m in base.index) + ".")
    for method, d in tables["cg"].groupby("method", sort=True):
        d = d[~d.failed].sort_values("nu")
        if not len(d):
            continue
        conv = d[~d.fallback.astype(bool)]
        back = d[d.fallback.astype(bool)]
        text = (f"- cg, {method}: CG iterations {int(d.cg_iterations.iloc[0])} at nu = {d.nu.iloc[0]:g}"
                + (f", {int(conv.cg_iterations.iloc[-1])} at nu = {conv.nu.iloc[-1]:g} (the last it converged at)"
                   if len(conv) > 1 else ""))
        lo, hi = (int(back.cg_iterations.min()), int(back.cg_iterations.max())) if len(back) else (0, 0)
        text += (f"; from nu = {back.nu.iloc[0]:g} it stopped unconverged after {lo if lo == hi else f'{lo}-{hi}'} "
                 "iterations and the direct solve took over" if len(back) else "; it never fell back")
        if len(conv) >= 3:                # CG iterations ~ sqrt(condition) ~ (1 - 2 nu)^(-1/2) expected
            slope = np.polyfit(np.log(0.5 - conv.nu.to_numpy(dtype=float)),
                               np.log(conv.cg_iterations.to_numpy(dtype=float)), 1)[0]
            text += f"; fitted iterations ~ (0.5 - nu)^{slope:.2f} where it converged"
        text += f"; largest difference to the direct solution {d.cg_difference.max():.2g}."
        out.append(text)
    for sweep, knob in (("dilation", "dilation"), ("quadrature", "cells_x")):
        for method, d in tables[sweep].groupby("method", sort=True):
            bad = d[d.failed]
            if len(bad):
                by = "; ".join(f"{k} at {knob} {', '.join(f'{v:g}' for v in sorted(g[knob]))}"
                               for k, g in bad.groupby(bad.stage + " " + bad.failure_kind, sort=True))
            else:
                by = "none"
            out.append(f"- {sweep}, {method}: failures: {by}.")
    t = tables["irregularity"]
    for (kind, method), d in t.groupby(["kind", "method"], sort=True):
        bad = d[d.failed]
        if len(bad):
            knob = {"jitter": "jitter", "graded": "grading", "hole": "hole_radius"}[kind]
            out.append(f"- irregularity ({kind}), {method}: " + "; ".join(
                f"{k} at {knob} {', '.join(f'{v:g}' for v in sorted(set(g[knob])))}"
                for k, g in bad.groupby(bad.stage + " " + bad.failure_kind, sort=True)) + ".")
    t = tables["scale_offset"]
    for (problem, method), d in t.groupby(["problem", "method"], sort=True):
        ref = d[(d.scale == 1.0) & (d.offset == 0.0)]
        ok = d[~d.failed]
        if len(ref) and not ref.failed.iloc[0] and len(ok):
            dev = np.maximum(np.abs(ok.energy_error / ref.energy_error.iloc[0] - 1),
                             np.abs(ok.l2_error / ref.l2_error.iloc[0] - 1))
            w = ok.loc[dev.idxmax()]
            out.append(f"- scale_offset, {problem}, {method}: largest relative change of the errors {dev.max():.2g} "
                       f"(scale {w.scale:g}, offset {w.offset:g}; energy {w.energy_error:.4g}, L2 {w.l2_error:.4g} vs "
                       f"{ref.energy_error.iloc[0]:.4g}, {ref.l2_error.iloc[0]:.4g}); system condition "
                       f"{ok.system_cond.min():.2g} .. {ok.system_cond.max():.2g}.")
    t = tables["snake_tau"]
    for method, d in t.groupby("method", sort=True):
        div = d[d.failed]
        nc = d[~d.failed & ~d.converged]
        out.append(f"- snake, {method}: converged for tau in {{{', '.join(f'{v:g}' for v in d[d.converged].tau)}}}; "
                   f"not converged in the iteration limit for {{{', '.join(f'{v:g}' for v in nc.tau)}}}; diverged "
                   f"for {{{', '.join(f'{v:g}' for v in div.tau)}}}.")
    t = tables["kalman"]
    for method, d in t.groupby("method", sort=True):
        d1 = d[d.q_factor == 1.0].sort_values("snr_db")
        worse = d1[d1.filtered_error > d1.zero_motion_error]
        out.append(f"- kalman, {method}: q_ref = {d.q_ref.iloc[0]:g}; filtered error {d1.filtered_error.iloc[-1]:.3g} at "
                   f"{d1.snr_db.iloc[-1]:g} dB -> {d1.filtered_error.iloc[0]:.3g} at {d1.snr_db.iloc[0]:g} dB (zero-motion "
                   f"estimate {d1.zero_motion_error.iloc[0]:.3g}; worse than it at "
                   f"{', '.join(f'{v:g}' for v in worse.snr_db) or 'no'} dB); over q / q_ref in "
                   f"[{d.q_factor.min():g}, {d.q_factor.max():g}] the error varies by "
                   f"x{(d.groupby('snr_db').filtered_error.max() / d.groupby('snr_db').filtered_error.min()).max():.3g} "
                   "at most.")
    return out


def failure_table(tables):
    rows = []
    for sweep in SWEEPS:
        t = tables[sweep]
        bad = t[t.failed]
        for (method, stage, kind), d in bad.groupby(["method", "stage", "failure_kind"], sort=True):
            rows.append({"sweep": sweep, "method": method, "stage": stage, "failure_kind": kind, "runs": len(d),
                         "example": d.reason.iloc[0][:180]})
    return pd.DataFrame(rows, columns=["sweep", "method", "stage", "failure_kind", "runs", "example"])


def write_readme(out, tables, ranges, cfg, quick):
    c = cfg
    lines = [
        "# Stability at the extremes — generated by `python -m studies.extremes`" + (" --quick" if quick else ""),
        "",
        "Every knob swept far past its comfortable range, on both backends where it applies. Accuracy on the "
        "Timoshenko cantilever (`examples/cantilever.toml`, h = 2, exact solution `meshfree.exact.timoshenko_cantilever`, "
        "error quadrature of 0.5-cells with 5 x 5 Gauss points as in `tests/test_cantilever.py`): relative energy-norm "
        "error `energy_error`, relative L2 displacement error `l2_error`, relative L2 error of the displacement on the "
        "clamped edge `bc_error` (boundary-condition error). Rules, fixed before the numbers: each method's range "
        "is judged against the same discretisation at the same spacing with one absolute tolerance for every method "
        f"(the distance from the exact-constraint, comfortable-setting or regular-node solution, <= "
        f"{c['penalty']['tolerance']:g} for the penalty and {c['dilation']['tolerance']:g} for the discretisation knobs; "
        f"the energy error within +-{c['poisson']['absolute']:g} of its value at nu = 0.3 for Poisson's ratio), never "
        "against a multiple of its own error; the table's rules per sweep are listed below it.",
        "",
        "## Conventions",
        "- A failed run is a row with `failed = True`, the `stage` where it failed (discretize, solve, evaluate — the "
        "solution could not be evaluated at the error quadrature points —, evolve, filter), `failure_kind` (the "
        "exception class, or `divergence` for a snake) and `reason` (the message). Detection: `SingularMomentError` "
        "is raised by the MLS moment-matrix check (fewer neighbours than basis functions or cond > limit); "
        "`NumericalError` by `meshfree.solvers.linear.solve_linear` (singular LU factor, NaN/inf, relative residual > 1e-6) and "
        "by the under-integration checks of `meshfree.efgm` (fewer quadrature point-strains than DOFs; a softest mode "
        "of (near) zero strain energy, `solver.zero_energy_ratio`); "
        "`divergence` is `meshfree.imaging.snake.SnakeRun.failure` (NaN or a boundary leaving the image).",
        "- Numeric columns are always finite. **-1 means not applicable / not available** (e.g. the metrics of a failed "
        "run, `alpha_factor` of a non-penalty method, the moment-matrix condition of FEM); every such column is >= 0 "
        "when measured. Text columns are empty when not applicable.",
        "- Condition numbers: `np.linalg.cond` (2-norm, ratio of the extreme singular values of a dense SVD) of the "
        "matrix actually solved — K + K^b (penalty, Nitsche), the saddle-point matrix [[K, s G^T], [s G, 0]] "
        "(Lagrange) with its constraint block scaled by s = ||K||_F / ||G||_F (K ~ E and G ~ 1 have different "
        "units; unscaled, the condition measures the units; the scaling changes only the multipliers), the "
        "free-free block of K (strong Dirichlet, leaving out the unit rows of eliminated dofs); capped at 1e300 "
        f"when singular to working precision; -1 above {cfg['cantilever']['cond_max_dofs']} unknowns. "
        "`moment_cond_max` is the largest condition number of the scaled MLS moment matrix over the EFGM domain "
        "quadrature points (`meshfree.efgm.mls.moment_condition`).",
        "- `deviation_l2`, `deviation_energy`: the L2 and energy norms of the difference between the run's solution "
        "and its sweep's reference solution — the same discretisation at the same spacing, at the reference setting "
        "(penalty: the exact constraint, EFGM Lagrange and FEM strong Dirichlet; dilation, neighbour minimum, "
        "quadrature: the comfortable setting; irregularity: the regular nodes) — each relative to the exact "
        "solution's norm on the error quadrature; `deviation` is the larger of the two; -1 where a sweep has no "
        "reference solution.",
        "- Failures are recorded for SceneError (incl. SingularMomentError), NumericalError, LinAlgError, ValueError "
        "(incl. KalmanError), RuntimeError and ArithmeticError; any other exception is a bug and stops the study.",
        "- Tables hold no timings (`timings.json` does) and are byte-identical across runs with the same seeds.",
        "",
        "## Range over which each method stays within tolerance (`ranges.csv`)",
        "",
        "`range_lo .. range_hi` is the contiguous range of the knob around the comfortable setting (`comfortable`, "
        "whose metric is `reference_value`) where the run did not fail and the metric met the tolerance; "
        "`*_limited_by` says what ended it (the end of the sweep, the tolerance, or a failure). Accuracy is judged "
        "against the same discretisation at the same spacing, with the same absolute tolerance for every method, "
        "not against a multiple of the method's own error (only the CG effort and the Kalman noise sweeps are "
        "ratios). Rules per sweep (config.toml; fixed before the numbers):",
        "",
    ]
    lines += [f"- {sweep}: {rule_text(sweep, c)}" for sweep in ("penalty", "poisson", "cg", "dilation", "min_neighbours",
                                                                  "quadrature", "irregularity", "snake_tau")]
    lines += [f"- scale_offset: energy and L2 errors within {100 * c['scale_offset']['tolerance']:g} % "
              f"(+{c['scale_offset']['absolute']:g}) of the same method's values at scale 1, offset 0 (the problem is "
              "invariant, any change is an artefact).",
              f"- kalman: filtered error <= {c['kalman']['snr_tolerance']:g} x its value at "
              f"{c['kalman']['comfortable_snr']:g} dB (SNR sweep, q = q_ref) and <= {c['kalman']['q_tolerance']:g} x its "
              "value at q = q_ref (process-noise sweep, per SNR): one-sided, since a lower error at a higher SNR is not "
              "a failure.", ""]
    lines += _md_table(ranges, ["sweep", "method", "condition", "knob", "comfortable", "reference_value", "range_lo",
                                "range_hi", "lo_limited_by", "hi_limited_by", "n_within", "n_values", "n_failed"])
    lines += ["", "## Findings (from the tables)", ""] + findings(tables, cfg)
    lines += ["", "## Failure modes detected", ""]
    ft = failure_table(tables)
    lines += _md_table(ft, list(ft.columns)) if len(ft) else ["(none)"]
    lines += [
        "", "## Set-up",
        "- penalty: alpha = alpha_factor x E / h on the clamped edge, EFGM (linear basis, dilation 2) and FEM "
        f"P{'/P'.join(str(d) for d in cfg['penalty']['fem_degrees'])}; references: EFGM Lagrange multipliers and "
        "Nitsche (beta = 100 E/h), FEM strong Dirichlet and Nitsche.",
        "- poisson: plane strain, exact constraints (EFGM Lagrange, FEM strong Dirichlet) so that only the material "
        f"changes; EFGM quadratic at dilation {cfg['poisson']['quadratic_dilation']:g}.",
        f"- cg: plane strain at h = {cfg['cg']['spacing']:g}, penalty clamp (1e3 E/h) on both backends, solved with "
        "`solver.method = \"cg\"` (PETSc CG + GAMG with the rigid-body near-null space; a CG whose smallest residual "
        "falls less than 2x in 200 iterations stops as stalled, and a CG that fails falls back to the direct solve) "
        "and again directly; `solver` = what produced the solution, `cg_iterations` = the CG's iterations whether it "
        "converged or fell back, `cg_difference` = |U_cg - U_direct| / |U_direct|.",
        "- dilation / min_neighbours: EFGM linear (and quadratic) basis, penalty 1e3 E/h; `fixed` = adaptive = false.",
        "- quadrature: EFGM (linear basis, penalty, adaptive supports) on cells_x x cells_x / "
        f"{cfg['quadrature']['aspect']} background cells with `order` Gauss points per direction (the paper's rule "
        "gives 26 x 7 cells and ceil(sqrt(m)) + 2 points here); `points_per_node` = points / nodes; "
        "`zero_energy_ratio` = meshfree.efgm.check_zero_energy's ratio (-1 when the run failed before it). Too "
        "few points for K's rank fail in discretize (the count check); a rank-complete but marginal rule can "
        "lose accuracy with a ratio far above the 1e-9 threshold, which only flags (near) zero-energy modes.",
        "- irregularity: `discretization.jitter` (interior nodes, seeds seed + k), graded nodes x = 48 s^g "
        "(explicit node list, 25 x 7), the regular grid without the nodes inside a disk at (24, 0) (the domain stays "
        "the full rectangle); EFGM adaptive on/off, FEM P1 on a Delaunay mesh of exactly the same nodes "
        "(`fem.mesh = \"nodes\"`). Explicit node lists size supports by the local spacing, so the graded/hole "
        "references (g = 1, radius 0) differ slightly from the generated grid.",
        "- scale_offset: the cantilever with all lengths x scale and both coordinates + offset (constants and "
        "expressions translated consistently; EFGM penalty, FEM P1 Dirichlet) and the linear patch test on "
        "[0, 2] x [0, 1] x scale + offset (EFGM Lagrange and penalty, FEM P1).",
        f"- snake_tau: `studies/snake` run_snake on the {cfg['snake_tau']['target']} target (clean), deformation "
        f"{cfg['snake_tau']['deformation']:g} px, config of studies/snake except tau.",
        "- kalman: `studies/kalman` FilterModel (anisotropic model constraint, Table 2) and ground truth; q_ref "
        "calibrated by likelihood at the paper's SNR on seed - 1 as in that study; the same standard-normal draws "
        f"(seeds 2912 + k, {cfg['kalman']['seeds']} seeds) scaled to every SNR; errors are mean nodal position "
        "errors (plate units); `zero_motion_error` is the error of estimating no motion at all.",
        "",
        "Files: " + ", ".join(f"`{s}.csv`/`{s}.png`" for s in SWEEPS) + ", `ranges.csv`, `failures.csv`, "
        "`provenance.json`, `timings.json` (wall time per case). Parameters: `studies/extremes/config.toml`.",
    ]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
