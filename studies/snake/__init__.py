"""Annulus GVF-snake segmentation study (paper Fig. 3): ``python -m studies.snake [--quick]``."""

from .study import main

__all__ = ["main"]
