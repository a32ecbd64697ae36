"""3D left-ventricle tracking through a synthetic image sequence (paper Fig. 4):
``python -m studies.lv_tracking [--quick]``."""

from .study import main

__all__ = ["main"]
