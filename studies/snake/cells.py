"""Per-cell statistics of the snake study and the verdict rule of the Fig. 3 claim.

A cell is (variant, target, noise level, deformation); its runs are the noise draws (seeds). Only noisy
cells have several draws: clean images are deterministic, their single runs are in results.csv. Intervals
are Student-t intervals of the mean over the draws (n - 1 degrees of freedom: with 5 draws the normal 1.96
would be 30 % too narrow). EFGM and FEM run on the same images, so their difference is taken draw by draw.
"""

import pandas as pd

from studies import verdicts
from studies.verdicts import mcnemar, t_interval  # noqa: F401 - used here and by the report

CELL = ["variant", "target", "noise_db", "deformation"]
SCORES = ["mean_dist", "hausdorff", "dice"]
BODIES = ["efgm", "fem_p1"]


def noisy(runs):
    return runs[runs.noise_db.astype(str) != "clean"]


def cell_table(runs, confidence):
    """One row per noisy cell and elastic body: runs, failed (any reason), folded and degenerate runs, and the
    mean and half-width of each score."""
    rows = []
    body = noisy(runs[runs.method.isin(BODIES)])
    for key, g in body.groupby(CELL + ["method"], sort=False):
        row = dict(zip(CELL + ["method"], key), runs=len(g), failed=int(g.failed.sum()), folded=int(g.folded.sum()),
                   degenerate=int(g.degenerate.sum()))
        for s in SCORES:
            row[s], row[f"{s}_ci"] = t_interval(g[s], confidence)
        rows.append(row)
    return pd.DataFrame(rows)


def side(mean, half):
    """'EFGM better' when the interval of FEM - EFGM lies above 0, 'FEM better' below 0, else 'unresolved'."""
    return "EFGM better" if mean - half > 0 else "FEM better" if mean + half < 0 else "unresolved"


def paired_table(runs, confidence):
    """One row per noisy cell: FEM - EFGM of the symmetric mean distance, draw by draw, with its interval and
    side; the failed and degenerate runs of each method; the scikit-image baseline's score of the outer
    boundary on the same images."""
    sk = noisy(runs[runs.method == "skimage_outer"]).set_index(["target", "noise_db", "deformation", "seed"])
    rows = []
    for key, g in noisy(runs[runs.method.isin(BODIES)]).groupby(CELL, sort=False):
        e = g[g.method == "efgm"].set_index("seed")
        f = g[g.method == "fem_p1"].set_index("seed")
        both = e.index.intersection(f.index)
        mean, half = t_interval(f.loc[both, "mean_dist"] - e.loc[both, "mean_dist"], confidence)
        row = dict(zip(CELL, key), draws=len(both), efgm_mean_dist=float(e.loc[both, "mean_dist"].mean()),
                   fem_mean_dist=float(f.loc[both, "mean_dist"].mean()), fem_minus_efgm=mean, fem_minus_efgm_ci=half,
                   side=side(mean, half), efgm_failed=int(e.loc[both, "failed"].sum()),
                   fem_failed=int(f.loc[both, "failed"].sum()), efgm_degenerate=int(e.loc[both, "degenerate"].sum()),
                   fem_degenerate=int(f.loc[both, "degenerate"].sum()))
        idx = [(key[1], key[2], key[3], s) for s in both]
        if all(i in sk.index for i in idx):                   # the same images whatever the variant
            row["skimage_outer_mean_dist"], row["skimage_outer_mean_dist_ci"] = t_interval(sk.loc[idx, "mean_dist"],
                                                                                         confidence)
        rows.append(row)
    return pd.DataFrame(rows)


def covered(table, claim):
    """The rows of a table that the claim covers: its noise level, deformations >= its minimum."""
    return table[(table.noise_db.astype(str) == str(claim["noise_db"]))
                 & (table.deformation >= claim["min_deformation"])]


def verdict(paired, runs, claim, variant):
    """The rule (README, written before the numbers), the graded rule every study that counts cases uses
    (:mod:`studies.verdicts`). Accuracy: each covered cell is a win when the interval of FEM - EFGM of
    the symmetric mean distance lies above 0 (EFGM better), a loss when it lies below 0 (FEM better), a tie
    when it contains 0; the share of wins among the decided cells grades the claim. Robustness: the exact
    McNemar test of the paired failures over all covered runs at level 1 - confidence; when FEM fails
    significantly less, the grade drops one band (:func:`studies.verdicts.lower`). Returns (verdict, details)."""
    cells = covered(paired[paired.variant == variant], claim)
    body = covered(runs[(runs.variant == variant) & runs.method.isin(BODIES)], claim)
    e = body[body.method == "efgm"].set_index(["target", "deformation", "seed"]).sort_index()
    f = body[body.method == "fem_p1"].set_index(["target", "deformation", "seed"]).sort_index()
    both = e.index.intersection(f.index)
    b, c, p = mcnemar(e.loc[both, "failed"], f.loc[both, "failed"])
    alpha = 1 - claim["confidence"]
    fails = "EFGM fails less" if p < alpha and b > c else "FEM fails less" if p < alpha and c > b else \
        "no difference shown"
    counts = {s: int((cells.side == s).sum()) for s in ("EFGM better", "FEM better", "unresolved")}
    word = verdicts.grade(counts["EFGM better"], counts["FEM better"])
    if fails == "FEM fails less":
        word = verdicts.lower(word)
    return word, {"cells": len(cells), **counts, "pairs": len(both), "efgm_failed": int(e.loc[both, "failed"].sum()),
                  "fem_failed": int(f.loc[both, "failed"].sum()), "efgm_only_succeeded": b, "fem_only_succeeded": c,
                  "mcnemar_p": p, "failures": fails}