"""Two-material Kalman motion recovery (paper Tables 1-2): ``python -m studies.kalman [--quick]``."""

from .study import main

__all__ = ["main"]
