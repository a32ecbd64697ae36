"""Shared by the extremes study's modules: the paths it reads, the sentinel values, the sweeps and their
table columns, the failures a run may end with, and the configuration (quick values, value rules)."""

import tomllib
from pathlib import Path

import numpy as np

from meshfree.errors import NumericalError, SceneError
from studies import config as configuration
from studies.output import REPO

HERE = Path(__file__).resolve().parent
CANTILEVER = REPO / "examples" / "cantilever.toml"
SOURCE = "examples/cantilever.toml"
SNAKE_CONFIG = REPO / "studies" / "snake" / "config.toml"
KALMAN_CONFIG = REPO / "studies" / "kalman" / "config.toml"
NA = -1.0                     # "not applicable / not available" in numeric columns
COND_CAP = 1e300              # condition number of a matrix singular to working precision
SWEEPS = ("penalty", "poisson", "cg", "dilation", "min_neighbours", "quadrature", "irregularity", "scale_offset",
          "snake_tau", "kalman")
# failures a run may legitimately end with; anything else (TypeError, IndexError...) is a bug and propagates
FAILURES = (SceneError, NumericalError, np.linalg.LinAlgError, ValueError, RuntimeError, ArithmeticError)
# Workers run in studies.config.worker_environment(): one BLAS thread (results independent of --jobs) and a
# fixed string-hash seed: meshfree.efgm.discretize orders its boundary sample points by iterating a set of
# boundary names, so the point a SingularMomentError names would otherwise change from process to process.

COMMON = ["method", "backend", "failed", "stage", "failure_kind", "reason", "energy_error", "l2_error", "bc_error",
          "deviation_l2", "deviation_energy", "deviation", "system_cond", "moment_cond_max", "n_nodes", "dofs", "mean_neighbours"]
COLUMNS = {
    "penalty": ["alpha_factor", "constraint", "degree"] + COMMON,
    "poisson": ["nu", "degree"] + COMMON,
    "cg": ["nu", "degree", "solver", "cg_iterations", "fallback", "cg_difference"] + COMMON,
    "dilation": ["dilation", "basis", "adaptive"] + COMMON,
    "min_neighbours": ["min_neighbours", "dilation"] + COMMON,
    "quadrature": ["cells_x", "cells_y", "order", "n_quadrature", "points_per_node", "zero_energy_ratio"] + COMMON,
    "irregularity": ["kind", "jitter", "seed", "grading", "hole_radius", "min_node_distance"] + COMMON,
    "scale_offset": ["problem", "scale", "offset"] + COMMON,
    "snake_tau": ["tau", "method", "backend", "failed", "stage", "failure_kind", "reason", "converged",
                  "iterations", "mean_dist", "max_dist", "inverted_fraction", "self_intersecting"],
    "kalman": ["method", "snr_db", "q_factor", "q_ref", "q", "seeds", "failed", "stage", "failure_kind", "reason",
               "filtered_error", "filtered_error_sd", "smoothed_error", "zero_motion_error"],
}
TEXT = {"method", "backend", "stage", "failure_kind", "reason", "constraint", "basis", "kind", "problem", "solver"}


# ============================================================================ configuration
def resolve(table, quick):
    """Copy of a config table with every ``quick_X`` replacing ``X`` when quick (dropped otherwise)."""
    if not isinstance(table, dict):
        return table
    out = {}
    for k, v in table.items():
        if k.startswith("quick_"):
            continue
        out[k] = resolve(table.get(f"quick_{k}", v) if quick else v, quick)
    return configuration.Table(out, table.source, table.path) if isinstance(table, configuration.Table) else out


RULES = {"cantilever.spacing": "positive", "cantilever.error_cell": "positive", "cantilever.error_order": "count",
         "cantilever.cond_max_dofs": "count", "*.kind": ("ratio", "deviation", "absolute"), "*.tolerance": "nonnegative",
         "*.snr_tolerance": "positive", "*.q_tolerance": "positive", "*.absolute": "nonnegative",
         "penalty.alpha_factors": ["nonempty", "positive"], "penalty.fem_degrees": (1, 2),
         "penalty.comfortable": "positive", "poisson.nu": ["nonempty", "poisson"], "poisson.comfortable": "poisson",
         "poisson.quadratic_dilation": "positive", "cg.spacing": "positive", "cg.nu": ["nonempty", "poisson"],
         "cg.comfortable": "poisson", "dilation.values": ["nonempty", "positive"],
         "dilation.bases": ("linear", "quadratic"), "dilation.comfortable.*": "positive",
         "min_neighbours.values": "nonnegative", "min_neighbours.dilations": "positive",
         "min_neighbours.comfortable": "nonnegative", "quadrature.cells_x": ["nonempty", "count"],
         "quadrature.aspect": "positive", "quadrature.orders": "count", "quadrature.comfortable": "count",
         "irregularity.jitter": "nonnegative", "irregularity.seeds": "count", "irregularity.grading": "positive",
         "irregularity.hole_radius": "nonnegative", "scale_offset.scales": "positive",
         "scale_offset.patch_spacing": "positive", "snake_tau.tau": ["nonempty", "positive"],
         "snake_tau.deformation": "nonnegative",
         "snake_tau.comfortable": "positive", "kalman.q_factors": "positive", "kalman.seeds": "count"}


def check_values(raw):
    """RULES, the snake's target one of the snake study's, and each sweep's metric one of the columns the
    shipped configuration names for it."""
    from studies.snake.study import TARGETS
    configuration.check_rules(raw, {**RULES, "snake_tau.target": TARGETS})
    shipped = tomllib.loads((HERE / "config.toml").read_text())
    for sweep, table in raw.items():
        if isinstance(table, dict) and "metric" in table and sweep in shipped:
            configuration.choice(table, "metric", (shipped[sweep]["metric"],))


def load_config(path, quick):
    raw = configuration.load(path, HERE / "config.toml")
    check_values(raw)
    return raw, resolve(raw, quick)
