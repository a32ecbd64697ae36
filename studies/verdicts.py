"""The graded verdict rule shared by every study that counts cases, and the tie rule for ratios.

A claim is tested on cases (a problem at a target accuracy, a field at a node count...). Each case is a
win (the claim holds there), a loss, or a tie (the two sides differ by less than the case's margin; see
:func:`outcome`). Ties are left out of the fraction; the verdict grades the share of wins among the
decided cases (:func:`grade`):

====================  ==========================
share of wins         verdict
====================  ==========================
>= 80 %               holds
60 % to under 80 %    mostly holds
over 40 % to 60 %     mixed
over 20 % to 40 %     mostly does not hold
<= 20 %               does not hold
no decided case       undecided
====================  ==========================

The bands are symmetric: swapping wins and losses swaps "holds" with "does not hold" and "mostly holds"
with "mostly does not hold". :data:`RULE_TEXT` states the rule in one paragraph for a study's report, to
be printed before its numbers.
"""

import math

import numpy as np
from scipy import stats

HOLDS, MOSTLY, MIXED, MOSTLY_NOT, NOT, UNDECIDED = ("holds", "mostly holds", "mixed", "mostly does not hold",
                                                     "does not hold", "undecided")
GRADES = (HOLDS, MOSTLY, MIXED, MOSTLY_NOT, NOT, UNDECIDED)

RULE_TEXT = ("Verdict rule (the same in every study that counts cases, `studies/verdicts.py`; fixed before the "
             "numbers): each case is a win, a loss or a tie (the two sides within the case's tie margin); ties "
             "are left out, and the share of wins among the decided cases grades the claim: **holds** at 80 % "
             "or more, **mostly holds** from 60 % to under 80 %, **mixed** above 40 % and below 60 %, **mostly "
             "does not hold** above 20 % up to 40 %, **does not hold** at 20 % or less, **undecided** when no "
             "case is decided.")


def grade(wins, losses):
    """The verdict for ``wins`` and ``losses`` decided cases (ties already left out): one of GRADES."""
    wins, losses = int(wins), int(losses)
    if wins < 0 or losses < 0:
        raise ValueError(f"case counts must be >= 0, got {wins} wins and {losses} losses")
    n = wins + losses
    if n == 0:
        return UNDECIDED
    # compare integers (5 * wins against 4 * n for 80 %) so that a share on a band edge is not at the
    # mercy of rounding
    if 5 * wins >= 4 * n:
        return HOLDS
    if 5 * wins >= 3 * n:
        return MOSTLY
    if 5 * wins > 2 * n:
        return MIXED
    if 5 * wins > n:
        return MOSTLY_NOT
    return NOT


def lower(verdict):
    """The next band down ("holds" -> "mostly holds", ..., "does not hold" stays): a claim whose side is
    worse on a second, stated criterion (e.g. it fails significantly more often) loses one band."""
    bands = GRADES[:-1]
    if verdict not in bands:
        return verdict
    return bands[min(bands.index(verdict) + 1, len(bands) - 1)]


def outcome(ratio, margin):
    """"win", "loss" or "tie" of a case whose cost (or error) ratio claimed side / other side is ``ratio``:
    a win below 1 / (1 + margin), a loss above 1 + margin, a tie in between (both ends included). ``ratio``
    0 is a win (only the claimed side reached the target), inf a loss, NaN (neither side) is None."""
    if margin < 0 or not math.isfinite(margin):
        raise ValueError(f"the tie margin must be a finite number >= 0, got {margin!r}")
    if ratio is None or math.isnan(ratio):
        return None
    if ratio < 1.0 / (1.0 + margin):
        return "win"
    if ratio > 1.0 + margin:
        return "loss"
    return "tie"


def tally(outcomes):
    """(wins, losses, ties) of a sequence of :func:`outcome` values (None, a case neither side decided, is
    not counted)."""
    outcomes = list(outcomes)
    return outcomes.count("win"), outcomes.count("loss"), outcomes.count("tie")


def summary(outcomes):
    """(verdict, text) of a sequence of :func:`outcome` values: the grade and "W of N decided cases (T ties)"."""
    wins, losses, ties = tally(outcomes)
    text = f"{wins} of {wins + losses} decided cases"
    if ties:
        text += f" ({ties} {'tie' if ties == 1 else 'ties'} left out)"
    return grade(wins, losses), text


def t_interval(values, confidence):
    """(mean, half-width) of the Student-t interval of the mean of at least 2 values."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        raise ValueError("an interval needs at least 2 values")
    return float(np.mean(v)), float(stats.t.ppf(0.5 + confidence / 2, len(v) - 1) * np.std(v, ddof=1) / np.sqrt(len(v)))


def mcnemar(efgm_failed, fem_failed):
    """Exact McNemar test on paired failures: (b = EFGM succeeded where FEM failed, c = the reverse,
    two-sided p of b against c under equal failure rates; 1 when no pair is discordant)."""
    e, f = np.asarray(efgm_failed, bool), np.asarray(fem_failed, bool)
    b, c = int(np.sum(~e & f)), int(np.sum(e & ~f))
    return b, c, (float(stats.binomtest(b, b + c, 0.5).pvalue) if b + c else 1.0)
