"""The extremes study's cases (one per independent run, in table order), the runner of each sweep, the
worker entry point and the table a sweep's rows become."""

import time
import tomllib

import numpy as np
import pandas as pd

import meshfree
from meshfree.errors import NumericalError
from studies.extremes.common import COLUMNS, FAILURES, KALMAN_CONFIG, NA, SNAKE_CONFIG, TEXT
from studies.extremes.measure import blank_row, failure, measure, measure_cantilever
from studies.extremes.scenes import cantilever_scene, graded_nodes, holed_nodes, patch_exact, patch_scene


# ============================================================================ cases
def method_name(backend_name, degree=None, basis=None, constraint=None):
    name = "efgm" if backend_name == "efgm" else f"fem_p{degree}"
    if basis:
        name += f"_{basis}"
    if constraint:
        name += f"_{constraint}"
    return name


def build_cases(cfg, truth=None):
    """All independent cases: dicts with 'sweep', 'label' and parameters (order = table order)."""
    cases = []
    p = cfg["penalty"]
    for af in p["alpha_factors"]:
        cases.append({"sweep": "penalty", "backend": "efgm", "constraint": "penalty", "alpha_factor": af})
        for deg in p["fem_degrees"]:
            cases.append({"sweep": "penalty", "backend": "fem", "degree": deg, "constraint": "penalty", "alpha_factor": af})
    for con in ("lagrange", "nitsche"):
        cases.append({"sweep": "penalty", "backend": "efgm", "constraint": con, "alpha_factor": NA})
    for deg in p["fem_degrees"]:
        for con in ("dirichlet", "nitsche"):
            cases.append({"sweep": "penalty", "backend": "fem", "degree": deg, "constraint": con, "alpha_factor": NA})
    for nu in cfg["poisson"]["nu"]:
        for be, deg, basis in (("efgm", NA, "linear"), ("efgm", NA, "quadratic"), ("fem", 1, None), ("fem", 2, None)):
            cases.append({"sweep": "poisson", "backend": be, "degree": deg, "basis": basis, "nu": nu})
    for nu in cfg["cg"]["nu"]:
        for be, deg in (("efgm", NA), ("fem", 1)):
            cases.append({"sweep": "cg", "backend": be, "degree": deg, "nu": nu})
    d = cfg["dilation"]
    for basis in d["bases"]:
        for adaptive in (False, True):
            for dil in d["values"]:
                cases.append({"sweep": "dilation", "backend": "efgm", "basis": basis, "adaptive": adaptive, "dilation": dil})
    m = cfg["min_neighbours"]
    for dil in m["dilations"]:
        for mn in m["values"]:
            cases.append({"sweep": "min_neighbours", "backend": "efgm", "dilation": dil, "min_neighbours": mn})
    qd = cfg["quadrature"]
    for order in qd["orders"]:
        for cx in qd["cells_x"]:
            cases.append({"sweep": "quadrature", "backend": "efgm", "order": order, "cells_x": cx,
                          "cells_y": quadrature_cells(cfg, cx)[1]})
    ir = cfg["irregularity"]
    variants = (("efgm", True), ("efgm", False), ("fem", None))
    for j in ir["jitter"]:
        for k in range(ir["seeds"] if j > 0 else 1):
            for be, adaptive in variants:
                cases.append({"sweep": "irregularity", "kind": "jitter", "jitter": j, "seed": cfg["seed"] + k,
                              "backend": be, "adaptive": adaptive})
    for g in ir["grading"]:
        for be, adaptive in variants:
            cases.append({"sweep": "irregularity", "kind": "graded", "grading": g, "backend": be, "adaptive": adaptive})
    for r in ir["hole_radius"]:
        for be, adaptive in variants:
            cases.append({"sweep": "irregularity", "kind": "hole", "hole_radius": r, "backend": be, "adaptive": adaptive})
    so = cfg["scale_offset"]
    for s in so["scales"]:
        for off in so["offsets"]:
            for be, con in (("efgm", "penalty"), ("fem", "dirichlet")):
                cases.append({"sweep": "scale_offset", "problem": "cantilever", "scale": s, "offset": off,
                              "backend": be, "constraint": con})
            for be, con in (("efgm", "lagrange"), ("efgm", "penalty"), ("fem", "dirichlet")):
                cases.append({"sweep": "scale_offset", "problem": "patch", "scale": s, "offset": off,
                              "backend": be, "constraint": con})
    for method in ("efgm", "fem_p1"):
        for tau in cfg["snake_tau"]["tau"]:
            cases.append({"sweep": "snake_tau", "method": method, "tau": tau})
    for method in ("efgm", "fem"):
        cases.append({"sweep": "kalman", "method": method, "truth": truth})
    for i, c in enumerate(cases):
        c["index"] = i
        c["label"] = "/".join(f"{k}={v}" for k, v in c.items() if k not in ("truth", "index"))
    return cases


# ============================================================================ running one case
def run_penalty(cfg, case):
    be, con, af = case["backend"], case["constraint"], case["alpha_factor"]
    extra = {"alpha_factor": af} if con == "penalty" else {}
    fem = {"degree": case["degree"]} if be == "fem" else None
    h = cfg["cantilever"]["spacing"]
    scene = cantilever_scene(h, method=con, constraint=extra, fem=fem)
    exact = "lagrange" if be == "efgm" else "dirichlet"           # the same discretisation, exact constraint
    reference = (f"penalty/{be}/{case.get('degree', NA)}", cantilever_scene(h, method=exact, fem=fem))
    row = {"alpha_factor": af, "constraint": con, "degree": case.get("degree", NA),
           "method": method_name(be, case.get("degree"), constraint=con)}
    return [dict(row, **measure_cantilever(cfg, scene, be, reference=reference))]


def run_poisson(cfg, case):
    be, nu = case["backend"], case["nu"]
    if be == "efgm":
        efgm = {"basis": case["basis"]}
        if case["basis"] == "quadratic":
            efgm["dilation"] = cfg["poisson"]["quadratic_dilation"]
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method="lagrange", plane="strain", nu=nu, efgm=efgm)
    else:
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method="dirichlet", plane="strain", nu=nu,
                                 fem={"degree": case["degree"]})
    row = {"nu": nu, "degree": case["degree"], "method": method_name(be, case["degree"], case["basis"])}
    return [dict(row, **measure_cantilever(cfg, scene, be))]


def run_cg(cfg, case):
    """The plane-strain cantilever solved by CG (``solver.method = "cg"``) and by the direct solve: the CG
    run's metrics, what ran (the solver that produced the solution, the CG's iterations whether it converged
    or fell back, the fallback) and |U_cg - U_direct| / |U_direct|."""
    be, nu = case["backend"], case["nu"]
    fem = {"degree": case["degree"]} if be == "fem" else None
    scene = cantilever_scene(cfg["cg"]["spacing"], plane="strain", nu=nu, fem=fem)
    row = {"nu": nu, "degree": case["degree"], "method": method_name(be, case["degree"]), "solver": "",
           "cg_iterations": NA, "fallback": False, "cg_difference": NA}
    out = measure_cantilever(cfg, scene.with_overrides(solver__method="cg"), be, keep=True)
    result = out.pop("result", None)
    if result is not None:
        ran = result.stats["solver"]
        row.update(solver=ran["solver"], fallback=bool(ran["fallback"]),
                   cg_iterations=int(ran["fallback_iterations"] if ran["fallback"] else ran["iterations"]))
        try:
            direct = meshfree.backend(be).solve(scene.with_overrides(solver__method="direct"))
        except FAILURES as exc:
            return [failure(dict(row, **out), "solve", exc)]
        row["cg_difference"] = float(np.linalg.norm(result.U - direct.U) / np.linalg.norm(direct.U))
    return [dict(row, **out)]


def run_dilation(cfg, case):
    h = cfg["cantilever"]["spacing"]
    efgm = {"basis": case["basis"], "adaptive": case["adaptive"], "dilation": case["dilation"]}
    scene = cantilever_scene(h, efgm=efgm)
    comfortable = cfg["dilation"]["comfortable"][case["basis"]]
    reference = (f"dilation/{case['basis']}/{case['adaptive']}", cantilever_scene(h, efgm=dict(efgm, dilation=comfortable)))
    row = {"dilation": case["dilation"], "basis": case["basis"], "adaptive": case["adaptive"],
           "method": f"efgm_{case['basis']}_{'adaptive' if case['adaptive'] else 'fixed'}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def run_min_neighbours(cfg, case):
    h = cfg["cantilever"]["spacing"]
    efgm = {"dilation": case["dilation"], "min_neighbours": case["min_neighbours"], "adaptive": True}
    scene = cantilever_scene(h, efgm=efgm)
    comfortable = int(cfg["min_neighbours"]["comfortable"])
    reference = (f"min_neighbours/{case['dilation']:g}", cantilever_scene(h, efgm=dict(efgm, min_neighbours=comfortable)))
    row = {"min_neighbours": case["min_neighbours"], "dilation": case["dilation"],
           "method": f"efgm_dilation_{case['dilation']:g}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def quadrature_cells(cfg, cells_x):
    return [cells_x, max(1, cells_x // cfg["quadrature"]["aspect"])]


def run_quadrature(cfg, case):
    h = cfg["cantilever"]["spacing"]
    cells = [case["cells_x"], case["cells_y"]]
    scene = cantilever_scene(h, efgm={"quadrature": {"cells": cells, "order": case["order"]}})
    ref_cells = quadrature_cells(cfg, int(cfg["quadrature"]["comfortable"]))
    reference = (f"quadrature/{case['order']}",
                 cantilever_scene(h, efgm={"quadrature": {"cells": ref_cells, "order": case["order"]}}))
    n_q = int(np.prod(cells)) * case["order"] ** 2                 # every cell lies inside the rectangle
    row = {"cells_x": case["cells_x"], "cells_y": case["cells_y"], "order": case["order"], "n_quadrature": n_q,
           "points_per_node": n_q / len(scene.node_positions()), "method": f"efgm_order_{case['order']}"}
    return [dict(row, **measure_cantilever(cfg, scene, "efgm", reference=reference))]


def run_irregularity(cfg, case):
    h = cfg["cantilever"]["spacing"]
    ir = cfg["irregularity"]
    kind, be = case["kind"], case["backend"]
    row = {"kind": kind, "jitter": case.get("jitter", 0.0), "seed": case.get("seed", NA) if kind == "jitter" else NA,
           "grading": case.get("grading", 1.0), "hole_radius": case.get("hole_radius", 0.0)}

    def nodes_of(jitter=0.0, grading=1.0, hole_radius=0.0):
        if kind == "jitter":
            return {"jitter": jitter, "seed": case["seed"]} if jitter else {}
        if kind == "graded":
            return {"nodes": graded_nodes(grading).tolist()}
        return {"nodes": holed_nodes(h, ir["hole_center"], hole_radius).tolist()}

    def scene_with(kw):
        if be == "efgm":
            return cantilever_scene(h, efgm={"adaptive": case["adaptive"]}, **kw)
        return cantilever_scene(h, method="dirichlet", fem={"degree": 1, "mesh": "nodes"}, **kw)
    kw = nodes_of(case.get("jitter", 0.0), case.get("grading", 1.0), case.get("hole_radius", 0.0))
    scene = scene_with(kw)
    row["method"] = ("efgm_adaptive" if case["adaptive"] else "efgm_fixed") if be == "efgm" else "fem_p1_delaunay"
    reference = (f"irregularity/{kind}/{row['method']}", scene_with(nodes_of()))        # the regular nodes
    nodes = scene.node_positions()
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(nodes).query(nodes, k=2)
    row["min_node_distance"] = float(dist[:, 1].min())
    return [dict(row, **measure_cantilever(cfg, scene, be, reference=reference))]


def run_scale_offset(cfg, case):
    s, off, be, con = case["scale"], case["offset"], case["backend"], case["constraint"]
    row = {"problem": case["problem"], "scale": s, "offset": off, "method": method_name(be, 1, constraint=con)}
    if case["problem"] == "cantilever":
        scene = cantilever_scene(cfg["cantilever"]["spacing"], method=con, scale=s, offset=off, fem={"degree": 1})
        return [dict(row, **measure_cantilever(cfg, scene, be, s, off))]
    so, c = cfg["scale_offset"], cfg["cantilever"]
    scene = patch_scene(so["patch_spacing"], con, s, off)
    quad = scene.domain.conforming_quadrature(so["patch_spacing"] * s / 2, c["error_order"])
    bpts, bw, _, _ = scene.domain.boundary_quadrature("left", so["patch_spacing"] * s / 2, c["error_order"])
    return [dict(row, **measure(scene, be, patch_exact(off), quad, (bpts, bw), c["cond_max_dofs"]))]


def run_snake_tau(cfg, case):
    from meshfree.imaging import gvf, snake
    from studies.snake import study as snake_study
    scfg = tomllib.loads(SNAKE_CONFIG.read_text())
    scfg["snake"]["tau"] = case["tau"]
    st = cfg["snake_tau"]
    clean, tin, tout = snake_study.target_geometry(scfg, st["target"])
    f = gvf.edge_map(clean, scfg["gvf"]["edge_sigma"])
    gx, gy = gvf.gvf(f, scfg["gvf"]["mu"])
    mag = np.hypot(gx, gy).max()
    row = blank_row()
    row.update(tau=case["tau"], method=case["method"], backend="efgm" if case["method"] == "efgm" else "fem",
               converged=False, iterations=NA, mean_dist=NA, max_dist=NA, inverted_fraction=NA, self_intersecting=False)
    try:
        out = snake_study.run_snake(scfg, case["method"], st["deformation"], gx / mag, gy / mag)
    except FAILURES as exc:
        return [failure(row, "solve", exc)]
    run, cin, cout, jac = out[:4]            # (run, inner, outer, jacobians[, element quality])
    row.update(converged=bool(run.converged), iterations=int(run.iterations))
    if run.failure is not None:
        row.update(failed=True, stage="evolve", failure_kind="divergence", reason=f"SnakeRun.failure: {run.failure}")
        return [row]
    score, _, _ = snake_study.score_contours(scfg, {"inner": cin, "outer": cout}, {"inner": tin, "outer": tout})
    row.update(mean_dist=score["mean_dist"], max_dist=score["hausdorff"], inverted_fraction=float(np.mean(jac <= 0)),
               self_intersecting=bool(snake.polygon_self_intersects(cin) or snake.polygon_self_intersects(cout)
                                      or snake.polygons_cross(cin, cout)))
    return [row]


def run_kalman(cfg, case):
    """One method: model, q_ref calibrated by likelihood at the paper's SNR (seed - 1, as studies/kalman),
    then every SNR x q-factor with the same noise draws (seeds kalman.seed + k) at every SNR."""
    from studies.kalman import grid as kg
    from studies.kalman import model as km
    kc = cfg["kalman"]
    kcfg = tomllib.loads(KALMAN_CONFIG.read_text())
    truth = case["truth"]
    nodes = km.plate_nodes(kcfg)
    edge = km.edge_node_index(kcfg, nodes)
    z = truth[:, edge, :]
    fm = km.FilterModel(kcfg, case["method"], True)
    paper = kcfg["measurement"]["snr_db"]
    s2_paper = kg.noise_variance(z, paper)
    q_ref, _ = fm.calibrate(kg.measurements(truth, edge, s2_paper, kcfg["seed"] - 1), kcfg, s2_paper)
    zero = float(kg.nodal_errors(np.zeros_like(truth), truth).mean())
    rows = []
    for snr in kc["snr_db"]:
        s2 = kg.noise_variance(z, snr)
        ys = [kg.measurements(truth, edge, s2, kcfg["seed"] + k) for k in range(kc["seeds"])]
        for fac in kc["q_factors"]:
            row = blank_row()
            row.update(method=case["method"], snr_db=snr, q_factor=fac, q_ref=q_ref, q=q_ref * fac, seeds=kc["seeds"],
                       filtered_error=NA, filtered_error_sd=NA, smoothed_error=NA, zero_motion_error=zero)
            try:
                filt, smooth = zip(*(fm.run(y, kcfg, s2, q_ref * fac) for y in ys))
                ef = [float(kg.nodal_errors(x, truth).mean()) for x in filt]
                es = [float(kg.nodal_errors(x, truth).mean()) for x in smooth]
                if not np.all(np.isfinite(ef + es)):
                    raise NumericalError("non-finite state estimate")
                row.update(filtered_error=float(np.mean(ef)), filtered_error_sd=float(np.std(ef)),
                           smoothed_error=float(np.mean(es)))
            except FAILURES as exc:
                failure(row, "filter", exc)
            rows.append(row)
    return rows


RUNNERS = {"penalty": run_penalty, "poisson": run_poisson, "cg": run_cg, "dilation": run_dilation,
           "min_neighbours": run_min_neighbours, "quadrature": run_quadrature, "irregularity": run_irregularity,
           "scale_offset": run_scale_offset,
           "snake_tau": run_snake_tau, "kalman": run_kalman}


def run_case(cfg, case):
    """Worker entry point: (case index, sweep, rows, seconds)."""
    start = time.perf_counter()
    rows = RUNNERS[case["sweep"]](cfg, case)
    return case["index"], case["sweep"], rows, time.perf_counter() - start


# ============================================================================ tables
def finalize(sweep, rows):
    """DataFrame with the sweep's columns; missing numbers -> NA, missing text -> ''; asserts no NaN."""
    cols = COLUMNS[sweep]
    df = pd.DataFrame(rows)
    for c in cols:
        if c not in df:
            df[c] = "" if c in TEXT else NA
        elif c in TEXT:
            df[c] = df[c].fillna("").astype(str)
        elif df[c].dtype == object:
            df[c] = df[c].where(df[c].notna(), NA)
        else:
            df[c] = df[c].fillna(NA)
    df = df[cols]
    num = df.select_dtypes(include=[np.number])
    if not np.all(np.isfinite(num.to_numpy(dtype=float))):
        raise AssertionError(f"{sweep}: non-finite numbers in the table")
    return df
