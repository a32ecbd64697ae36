"""3D LV motion recovery and strain from boundary data: a reduced-order Kalman filter with EFGM and with P1
tetrahedra on the LV phantom (paper Figs. 8-10). Run ``python -m studies.lv_motion [--quick]``."""

from studies.lv_motion.study import main

__all__ = ["main"]
