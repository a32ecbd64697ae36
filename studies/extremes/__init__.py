"""Stability at the extremes: every knob swept far past its comfortable range, on both backends where
it applies. ``python -m studies.extremes [--quick] [--jobs N]``; see study.py (and the modules it names) and
config.toml."""

from .study import main

__all__ = ["main"]
