"""Cost per DOF of one EFGM solve, everything included, 2D and 3D: each size in its own process after
a warm-up, first and repeated solves, peak memory; the 3D sizes again with CG at every size; the
spread (flatness) over the sizes; the machine's memory write rates."""

import json
import subprocess
import sys
from pathlib import Path

import meshfree
from studies.output import REPO

from .common import CANTILEVER


# ----------------------------------------------------------------------------- cost per DOF
WORKER = """
import json, sys, time
import numpy as np
import meshfree
from meshfree.results import reset_rss_high_water
def scene_at(h):
    return meshfree.Scene.from_toml({path!r}).with_overrides(spacing=h, **{overrides!r})
scene, small = scene_at({h!r}), scene_at({warm_h!r})
meshfree.solve(small)                          # warm-up at a small size: imports, first calls
try:                                           # PETSc's initialisation (~0.35 s), which a warm-up small enough
    from petsc4py import PETSc                 # for SuperLU (the 3D block at h = 0.5) skips
except ImportError:
    pass
def reference(n=3):                            # the small solve again: this process's speed of the moment
    out = []
    for _ in range(n):
        t = time.perf_counter()
        dofs = meshfree.solve(small).stats["dofs"]
        out.append(time.perf_counter() - t)
    return dofs, out
ref_dofs, ref = reference()
repeats = {reps}                               # solves after the first one at this size
runs, peak = [], None
reset_rss_high_water()
loaded = set(sys.modules)
for i in range(1 + repeats):
    t = time.perf_counter()
    r = meshfree.solve(scene)
    runs.append(dict(r.stats["timings"], total=time.perf_counter() - t))
    if i == 0:                                 # modules the first solve imported: one-time costs it paid
        first_imports = sorted(set(sys.modules) - loaded)
    stats = {{k: r.stats[k] for k in ("n_nodes", "dofs", "nnz", "n_quadrature", "solver")}}
    del r                                      # freed before the next solve: one solve's memory at a time
    if peak is None:
        # VmHWM: peak RSS of this process image (ru_maxrss would include the forking parent's peak)
        peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] / 1024.0
after = reference()[1]                         # recorded only: after a large solve it can run slower
median = lambda rs: {{k: float(np.median([x[k] for x in rs])) for k in rs[0]}}
print(json.dumps({{"timings": median(runs[1:]), "timings_first": runs[0], **stats, "peak_rss_mb": peak,
                  "first_solve_imports": first_imports,
                  "repeats": len(runs) - 1, "reference": {{"dofs": ref_dofs, "total": float(np.median(ref)),
                                                         "total_after": float(np.median(after))}}}}))
"""


def bench_scaling(spacings, bench, scene=CANTILEVER, large_repeats=3, warmup_spacing=1.0, overrides=None, tag=""):
    """Cost per DOF of one EFGM solve of the scene file ``scene`` at each spacing, everything included,
    each size in its own process. Every process
    first solves the problem once at ``warmup_spacing`` (small) and imports petsc4py, so that one-time
    costs (imports, PETSc initialisation, first calls: ~1 s, 2x the discretize phase at 3e5 DOFs when
    timed cold) are not charged to any size; each record lists the modules its first timed solve
    imported (``first_solve_imports``, empty when the warm-up covered them). Then it solves at its size
    once ("first": a user's single solve, which touches fresh memory) and again, ``bench.repeats``
    times up to ``single_above_dofs`` DOFs and ``large_repeats`` times above ("repeated": the median; memory recycled within the process, as in a time loop or a sweep:
    a flatness figure rests on every size's median, not on one sample of the largest). Both are
    recorded at every size, so the two flatness figures each compare like with like. Each process also
    times the small solve 3 times before its runs (the reference: median), so that each size's cost can
    be divided by its own process's reference, a ratio measured in one process, which the host's speed
    drift between processes (minutes apart) does not move. It times it 3 times after them too
    (``total_after``, recorded, not used): after a 1.2e6-DOF solve the small one ran up to 30 % slower in
    the same process, which would flatter the large sizes. ``overrides`` (scene keys, e.g.
    ``{"solver__method": "cg"}``) apply to every solve of the process; ``tag`` marks its benchmark cases."""
    out = []
    scene = Path(scene) if Path(scene).is_absolute() else REPO / scene
    name = meshfree.Scene.from_toml(scene).name
    for h in spacings:
        at = meshfree.Scene.from_toml(scene).with_overrides(spacing=h)
        dofs = len(at.node_positions()) * at.dim
        reps = bench.repeats if dofs <= bench.single_above else large_repeats
        code = WORKER.format(path=str(scene), h=float(h), warm_h=float(warmup_spacing), reps=reps,
                             overrides=dict(overrides or {}))
        proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
        if proc.returncode != 0:
            out.append({"spacing": h, "error": proc.stderr.strip().splitlines()[-1:]})
            continue
        rec = json.loads(proc.stdout.strip().splitlines()[-1])
        case = f"scaling_{name}{tag}_h{h:g}"
        for suffix, key, n in (("", "timings", rec["repeats"]), ("_first", "timings_first", 1)):
            for phase, sec in rec[key].items():
                bench.add(case + suffix, "efgm", rec["n_nodes"], rec["dofs"], rec["nnz"], phase, sec, n)
        rec["spacing"] = h
        rec["us_per_dof"] = {k: 1e6 * v / rec["dofs"] for k, v in rec["timings"].items()}
        rec["us_per_dof_first"] = {k: 1e6 * v / rec["dofs"] for k, v in rec["timings_first"].items()}
        rec["reference_us_per_dof"] = 1e6 * rec["reference"]["total"] / rec["reference"]["dofs"]
        out.append(rec)
    return out


def bench_scaling_one_solver(scaling, spacings, bench, scene, warmup_spacing, method="cg"):
    """The 3D cost per DOF with one solver at every size: the sizes of ``scaling`` (a bench_scaling run
    with the default "auto" policy) whose solve did not run ``method`` again with ``solver.method`` =
    ``method`` (CG + aggregation, what "auto" picks from AMG_TRY_NNZ_3D nonzeros), the others as they
    were: the scaling of one algorithm, apart from the policy's switch of solver. Reported, not judged."""
    ran = {r["spacing"]: r for r in scaling if "error" not in r}
    redo = [h for h in spacings if h in ran and not ran[h]["solver"]["solver"].startswith(method)]
    again = {r["spacing"]: r for r in bench_scaling(redo, bench, scene, warmup_spacing=warmup_spacing,
                                                     overrides={"solver__method": method}, tag=f"_{method}")}
    return [again.get(h, ran.get(h)) for h in spacings if h in again or h in ran]


def flatness(scaling, key="us_per_dof"):
    """Spread of the total cost per DOF (``key``: repeated solves, or ``us_per_dof_first``) over the
    sizes: max / min and the +-% about their mid-range; the same for the cost per DOF divided by each
    process's reference cost per DOF (``normalised_*``)."""
    ok = [r for r in scaling if "error" not in r]
    if not ok:
        return None
    v = [r[key]["total"] for r in ok]
    rel = [r[key]["total"] / r["reference_us_per_dof"] for r in ok]
    lo, hi = min(v), max(v)
    return {"min_us_per_dof": lo, "max_us_per_dof": hi, "max_over_min": hi / lo,
            "plus_minus_percent": 100 * (hi - lo) / (hi + lo),
            "normalised_max_over_min": max(rel) / min(rel),
            "normalised_plus_minus_percent": 100 * (max(rel) - min(rel)) / (max(rel) + min(rel))}


MEMORY_PROBE = """
import json, time, numpy as np
n = {n}
def fill():
    a = np.empty(n)
    t = time.perf_counter()
    a.fill(1.0)
    return a, 8 * n / 1e9 / (time.perf_counter() - t)
a, f1 = fill()
b, f2 = fill()                 # more fresh memory while the first block is alive
del a, b
c, r1 = fill()                 # memory this process has just freed
del c
d, r2 = fill()
print(json.dumps({{"fresh_gb_per_s": min(f1, f2), "recycled_gb_per_s": float(np.median([r1, r2])), "gb": 8 * n / 1e9}}))
"""


def memory_touch(gib=1.0):
    """Write rates (GB/s) of this machine for memory new to a process and for memory it has just freed,
    measured in a fresh process: the cost a solve pays per byte of its peak on first touch. On a VM that
    hands freed memory back to its host (free page reporting), new memory can be 10x slower."""
    code = MEMORY_PROBE.format(n=int(gib * (1 << 30)) // 8)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])
