"""Which EFGM volume quadrature the tracked body uses: accuracy per second on the phantom.

The phantom (the tracked bodies' nodes) with the truth's material, base conditions and a unit endocardial
pressure is solved by EFGM with 1, 2 and 3 Gauss points per direction in each mesh tetrahedron (1, 8 and 27
points per cell) and by P1 on the same nodes; each is scored by the relative L2 error of the nodal
displacements against the P2 truth's unit-pressure response, and timed (discretize + solve, one run each
after a warm-up solve of the coarse phantom by each backend).
Rule, fixed before the numbers: the cheapest order whose error is within ``quadrature.tolerance`` of the
most accurate order's is the one to use; the README says whether the configured order is that one. The
paper's rule (background cells over the bounding box, n_t^1.5 of them, n_Q = ceil(sqrt(m)) + 2 points per
direction for m nodes in a cell, the points outside the mesh dropped) is the variant beside them: it
integrates across the mesh's cells, not on them.
"""

import time

import numpy as np

import meshfree
from meshfree.errors import NumericalError
from studies.lv_tracking import truth as truth_module


def phantom_scene(cfg, quick, order=None):
    """The phantom under a unit pressure; ``order``: Gauss points per direction in each mesh cell, or "paper"
    for the paper's rule (background cells, n_t^1.5 of them, n_Q = ceil(sqrt(m)) + 2 points per direction)."""
    t, ph = cfg["truth"], cfg["phantom"]
    raw = truth_module.phantom_raw(cfg, truth_module.pick(ph, "mesh_size", quick), t["E_fiber"], t["E_cross"], t["nu"])
    raw["constraints"][0]["method"] = "penalty"   # the same base condition for both backends (EFGM's default)
    if order == "paper":
        quad = {"scheme": "background", "cells": "paper", "order": "paper", "mesh_cells": False}
    else:
        quad = {"order": int(order or 2)}
    raw["discretization"] = {"efgm": {"quadrature": quad}}
    return meshfree.Scene.from_dict(raw)


def quadrature_rows(cfg, quick, truth):
    """One row per method and order: quadrature points, seconds, relative L2 error at the nodes."""
    rows = []
    reference = None
    meshfree.backend("efgm").solve(phantom_scene(cfg, True, 1))        # warm-up: imports and first-call costs
    meshfree.backend("fem_p1").solve(phantom_scene(cfg, True, 1))
    for method, orders in (("efgm", list(cfg["quadrature"]["orders"]) + ["paper"]), ("fem_p1", [None])):
        for order in orders:
            scene = phantom_scene(cfg, quick, order)
            nodes = scene.domain.vertices
            if reference is None:
                reference = truth.unit_displacement(0, nodes)
            start = time.perf_counter()
            try:
                result = meshfree.backend(method).solve(scene)
            except NumericalError as exc:
                rows.append({"method": method, "order": str(order or 0), "points": 0, "seconds": np.nan,
                             "relative_l2": np.nan, "rejected": str(exc)[:120]})
                continue
            seconds = time.perf_counter() - start
            u = result.displacement(nodes)
            err = float(np.linalg.norm(u - reference) / np.linalg.norm(reference))
            rows.append({"method": method, "order": str(order or 0), "points": int(result.stats.get("n_quadrature", 0)),
                         "seconds": seconds, "relative_l2": err, "rejected": ""})
    return rows


def chosen_order(rows, tolerance):
    """The cheapest EFGM order whose error is within ``tolerance`` (relative) of the smallest EFGM error."""
    ok = [r for r in rows if r["method"] == "efgm" and r["order"] != "paper" and np.isfinite(r["relative_l2"])]
    if not ok:
        return None
    best = min(r["relative_l2"] for r in ok)
    good = [r for r in ok if r["relative_l2"] <= best * (1 + tolerance)]
    return int(min(good, key=lambda r: r["seconds"])["order"])
