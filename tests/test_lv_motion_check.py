"""The LV motion study's rule for its reduced-basis size (studies.lv_motion.check.choose) on synthetic check
tables."""

import pandas as pd

from studies.lv_motion.check import choose


def _check_table(rows):
    cols = ["method", "corrections", "modes", "near_complete", "error_excess"]
    return pd.DataFrame([dict(zip(cols, r)) for r in rows])


def test_the_lv_motion_mode_count_rule():
    """The LV motion study's count: per model the smallest count within the allowed excess (the near-complete
    basis never counts), then the larger of the two models'; a model that never meets it gives its largest
    count, flagged; the two basis variants are read apart."""
    t = _check_table([("efgm", True, 2, False, 0.30), ("efgm", True, 8, False, 0.05), ("efgm", True, 32, False, -0.2),
                      ("efgm", True, 357, True, 0.0),
                      ("fem_p1", True, 2, False, 0.08), ("fem_p1", True, 8, False, 0.20), ("fem_p1", True, 357, True, 0.0),
                      ("efgm", False, 2, False, 3.0), ("efgm", False, 32, False, 0.5), ("efgm", False, 357, True, 0.0),
                      ("fem_p1", False, 2, False, 4.0), ("fem_p1", False, 32, False, 0.1),
                      ("fem_p1", False, 357, True, 0.0)])
    counts, met = choose(t, 0.1)
    assert counts == {"": 8, "_modes_only": 32}
    assert met == {"": {"efgm": True, "fem_p1": True}, "_modes_only": {"efgm": False, "fem_p1": True}}
    assert choose(t, 0.01)[0] == {"": 32, "_modes_only": 32}
    assert choose(t, 10.0)[0] == {"": 2, "_modes_only": 2}
