"""Fibre-orientation fitting study (paper Fig. 2) in numbers: ``python -m studies.fiber_fitting [--quick]``."""

from .study import main

__all__ = ["main"]
