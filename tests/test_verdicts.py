"""The graded verdict rule and the tie rule of studies/verdicts.py on constructed cases."""

import math

import pytest

from studies import verdicts
from studies.verdicts import grade, outcome, summary, tally


@pytest.mark.parametrize("wins,losses,expected", [
    (10, 0, "holds"), (8, 2, "holds"), (4, 1, "holds"),                 # 80 % is the edge of holds
    (7, 3, "mostly holds"), (6, 4, "mostly holds"), (3, 2, "mostly holds"),
    (11, 9, "mixed"), (5, 5, "mixed"), (9, 11, "mixed"),
    (4, 6, "mostly does not hold"), (3, 7, "mostly does not hold"), (2, 3, "mostly does not hold"),
    (2, 8, "does not hold"), (1, 9, "does not hold"), (0, 5, "does not hold"), (1, 4, "does not hold"),
    (0, 0, "undecided")])
def test_grade_bands(wins, losses, expected):
    assert grade(wins, losses) == expected


def test_one_win_and_nine_wins_are_not_alike():
    assert grade(1, 9) == "does not hold" and grade(9, 1) == "holds"


def test_grade_is_symmetric_under_swapping_wins_and_losses():
    mirror = {"holds": "does not hold", "mostly holds": "mostly does not hold", "mixed": "mixed"}
    mirror.update({v: k for k, v in mirror.items()})
    for n in range(1, 31):
        for w in range(n + 1):
            assert grade(n - w, w) == mirror[grade(w, n - w)], (w, n)


def test_grade_rejects_negative_counts():
    with pytest.raises(ValueError):
        grade(-1, 3)


@pytest.mark.parametrize("ratio,margin,expected", [
    (0.5, 0.1, "win"), (1 / 1.1 - 1e-9, 0.1, "win"), (1 / 1.1, 0.1, "tie"), (1.0, 0.1, "tie"),
    (1.1, 0.1, "tie"), (1.1 + 1e-9, 0.1, "loss"), (3.0, 0.1, "loss"),
    (0.0, 0.1, "win"), (math.inf, 0.1, "loss"), (math.nan, 0.1, None), (None, 0.1, None),
    (0.8, 0.3, "tie"), (0.7, 0.3, "win"), (1.0, 0.0, "tie"), (0.999, 0.0, "win")])
def test_tie_rule(ratio, margin, expected):
    assert outcome(ratio, margin) == expected


def test_tie_margin_must_be_finite_and_nonnegative():
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError):
            outcome(1.0, bad)


def test_ties_are_left_out_of_the_share():
    cases = ["win", "tie", "tie", "loss", "win", "win", None, "win"]       # 4 wins, 1 loss, 2 ties, 1 undecided
    assert tally(cases) == (4, 1, 2)
    assert summary(cases) == ("holds", "4 of 5 decided cases (2 ties left out)")
    assert summary(["tie", "tie"]) == ("undecided", "0 of 0 decided cases (2 ties left out)")
    assert summary(["loss"]) == ("does not hold", "0 of 1 decided cases")


def test_rule_text_names_every_band():
    for word in ("80 %", "60 %", "40 %", "20 %", "holds", "mostly holds", "mixed", "mostly does not hold",
                 "does not hold", "ties", "undecided"):
        assert word in verdicts.RULE_TEXT


def test_lower_drops_one_band_and_stops_at_the_bottom():
    from studies.verdicts import lower
    assert [lower(g) for g in ("holds", "mostly holds", "mixed", "mostly does not hold", "does not hold",
                               "undecided")] == ["mostly holds", "mixed", "mostly does not hold", "does not hold",
                                                 "does not hold", "undecided"]
