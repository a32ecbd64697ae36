"""ranges.csv of the extremes study: per method, the contiguous range of each knob around its comfortable
setting over which the method stays within the tolerance config.toml states."""

import numpy as np
import pandas as pd

from studies.extremes.common import NA


def knob_range(values, ok, failed, kinds, comfortable):
    """Contiguous range of the knob around the comfortable value where ok holds.

    values sorted ascending (one per setting). Returns (lo, hi, lo_limited_by, hi_limited_by, reference index)."""
    values = np.asarray(values, dtype=float)
    i0 = int(np.argmin(np.abs(values - comfortable)))
    if not ok[i0]:
        why = f"failure ({kinds[i0]})" if failed[i0] else "tolerance"
        return NA, NA, f"comfortable setting: {why}", f"comfortable setting: {why}", i0

    def limit(j):
        return f"failure ({kinds[j]})" if failed[j] else "tolerance"
    lo = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = i0
    while hi < len(values) - 1 and ok[hi + 1]:
        hi += 1
    return (values[lo], values[hi], "sweep end" if lo == 0 else limit(lo - 1),
            "sweep end" if hi == len(values) - 1 else limit(hi + 1), i0)


def range_rows(df, knob, metrics, comfortable, tol, kind, absolute=0.0, group=None, condition="", sweep="",
               extra_ok=None, reducer="max", reference=None):
    """ranges.csv rows for each method (and ``group`` value) of a sweep table.

    Rows of one knob value are reduced with ``reducer`` (several seeds); a value is within tolerance when no
    run failed, ``extra_ok`` holds and every metric meets the tolerance: ``kind`` "ratio": metric <= tol x
    reference; "deviation": |metric - reference| <= tol x reference + absolute (two-sided); "absolute":
    0 <= metric <= tol (the metric is itself a distance from a reference solution; -1, not measured, fails).
    The reference is the value at the comfortable setting, or ``reference(key)`` (dict metric -> value, None
    if it failed)."""
    out = []
    for key, d in df.groupby(["method", group] if group else "method", sort=True):
        key = key if isinstance(key, tuple) else (key,)
        agg = []
        for v, dv in d.groupby(knob, sort=True):
            failed = bool(dv.failed.any())
            kinds = ", ".join(sorted(set(dv.failure_kind[dv.failed])))
            vals = {m: float(getattr(dv[m], reducer)()) for m in metrics}
            good = True if extra_ok is None else bool(extra_ok(dv))
            agg.append((float(v), failed, kinds, vals, good))
        values = [a[0] for a in agg]
        i0 = int(np.argmin(np.abs(np.asarray(values) - comfortable(key))))
        ref = reference(key) if reference is not None else (None if agg[i0][1] else agg[i0][3])
        ok = []
        for v, failed, kinds, vals, good in agg:
            if failed or ref is None or not good:
                ok.append(False)
            elif kind == "ratio":
                ok.append(all(vals[m] <= tol * ref[m] for m in metrics))
            elif kind == "absolute":
                ok.append(all(0 <= vals[m] <= tol for m in metrics))
            else:
                ok.append(all(abs(vals[m] - ref[m]) <= tol * ref[m] + absolute for m in metrics))
        lo, hi, lo_by, hi_by, _ = knob_range(values, ok, [a[1] for a in agg], [a[2] for a in agg], comfortable(key))
        if kind == "ratio":
            tol_text = f"{' & '.join(metrics)} <= {tol:g} x reference"
        elif kind == "absolute":
            tol_text = f"{' & '.join(metrics)} <= {tol:g}"
        else:
            rel = f"{tol:g} x reference + " if tol else ""
            tol_text = f"|{' & '.join(metrics)} - reference| <= {rel}{absolute:g}"
        cond = condition
        if group:
            cond = (condition + ", " if condition else "") + f"{group}={key[1]:g}"
        out.append({"sweep": sweep, "method": key[0], "condition": cond, "knob": knob, "tolerance": tol_text,
                    "comfortable": float(values[i0]), "reference_value": NA if ref is None else float(ref[metrics[0]]),
                    "range_lo": lo, "range_hi": hi, "lo_limited_by": lo_by, "hi_limited_by": hi_by,
                    "n_within": int(sum(ok)), "n_values": len(values), "n_failed": int(sum(a[1] for a in agg)),
                    "sweep_lo": float(min(values)), "sweep_hi": float(max(values))})
    return out


def ranges_table(tables, cfg):
    rows = []

    def judged(table, knob, sweep, comfortable, **kw):
        c = cfg[sweep]
        return range_rows(table, knob, [c["metric"]], comfortable, c["tolerance"], c["kind"],
                          absolute=c.get("absolute", 0.0), sweep=sweep, **kw)
    p = cfg["penalty"]
    pen = tables["penalty"][tables["penalty"].constraint == "penalty"]
    rows += judged(pen, "alpha_factor", "penalty", lambda k: p["comfortable"],
                   condition="cantilever h=2, reference: the exact constraint (EFGM Lagrange, FEM Dirichlet)")
    rows += judged(tables["poisson"], "nu", "poisson", lambda k: cfg["poisson"]["comfortable"], condition="plane strain")
    g = cfg["cg"]
    rows += judged(tables["cg"], "nu", "cg", lambda k: g["comfortable"],
                   condition=f"plane strain, penalty, h={g['spacing']:g}, solver.method = cg")
    d = cfg["dilation"]
    comf = {f"efgm_{b}_{a}": d["comfortable"][b] for b in d["comfortable"] for a in ("adaptive", "fixed")}
    rows += judged(tables["dilation"], "dilation", "dilation", lambda k: comf[k[0]],
                   condition="reference: the comfortable dilation")
    rows += judged(tables["min_neighbours"], "min_neighbours", "min_neighbours",
                   lambda k: cfg["min_neighbours"]["comfortable"], condition="adaptive, reference: no minimum")
    qd = cfg["quadrature"]
    rows += judged(tables["quadrature"], "cells_x", "quadrature", lambda k: qd["comfortable"],
                   condition=f"cells_y = cells_x / {qd['aspect']}, reference: cells_x = {qd['comfortable']:g}")
    t = tables["irregularity"]
    for kind, knob, comfortable in (("jitter", "jitter", 0.0), ("graded", "grading", 1.0), ("hole", "hole_radius", 0.0)):
        rows += judged(t[t.kind == kind], knob, "irregularity", lambda k, c=comfortable: c,
                       condition=kind + (" (worst seed)" if kind == "jitter" else "") + ", reference: regular nodes")
    so = cfg["scale_offset"]
    t = tables["scale_offset"]
    metrics = ["energy_error", "l2_error"]
    for problem in ("cantilever", "patch"):
        tp = t[t.problem == problem]
        base = tp[(tp.scale == 1.0) & (tp.offset == 0.0)].set_index("method")

        def reference(key, base=base):      # the same method at scale 1, offset 0
            if key[0] not in base.index or bool(base.loc[key[0], "failed"]):
                return None
            return {mm: float(base.loc[key[0], mm]) for mm in metrics}
        for s in sorted(set(tp.scale)):
            rows += range_rows(tp[tp.scale == s], "offset", metrics, lambda k: 0.0, so["tolerance"], so["kind"],
                               absolute=so["absolute"], sweep="scale_offset", condition=f"{problem}, scale={s:g}",
                               reference=reference)
        rows += range_rows(tp[tp.offset == 0.0], "scale", metrics, lambda k: 1.0, so["tolerance"], so["kind"],
                           absolute=so["absolute"], sweep="scale_offset", condition=f"{problem}, offset=0",
                           reference=reference)
    st = cfg["snake_tau"]
    rows += judged(tables["snake_tau"], "tau", "snake_tau", lambda k: st["comfortable"],
                   condition=f"{st['target']}, d={st['deformation']:g} px, converged",
                   extra_ok=lambda dv: bool(dv.converged.all()))
    kc = cfg["kalman"]
    t = tables["kalman"]
    rows += range_rows(t[t.q_factor == 1.0], "snr_db", [kc["metric"]], lambda k: kc["comfortable_snr"],
                       kc["snr_tolerance"], kc["kind"], sweep="kalman", condition="q = q_ref", reducer="mean")
    rows += range_rows(t, "q_factor", [kc["metric"]], lambda k: 1.0, kc["q_tolerance"], kc["kind"], group="snr_db",
                       sweep="kalman", reducer="mean")
    return pd.DataFrame(rows)
