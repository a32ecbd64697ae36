"""Linear solvers on the cantilever's EFGM system (MUMPS, the library's CG + GAMG, PETSc's default GAMG,
SuperLU when small) and what the zero-energy check adds to the solve phase."""

import numpy as np

import meshfree
from meshfree import solvers

from .assembly import efgm_model
from .common import cantilever


# ----------------------------------------------------------------------------- linear solvers
def petsc_cg_gamg(A, b, rtol=1e-10):
    """Plain CG + GAMG (PETSc defaults, no near-null space); returns x or None on failure."""
    from meshfree.solvers.petsc import petsc_solve

    def configure(ksp, M, PETSc):
        ksp.setOperators(M)
        ksp.setType("cg")
        ksp.getPC().setType("gamg")
        ksp.setTolerances(rtol=rtol, atol=0.0, max_it=20000)

    return petsc_solve(A, b, configure, accept=lambda reason: reason > 0)


def solver_methods(A, b, splu_max, nodes):
    """The library's two paths (MUMPS; CG + GAMG with the rigid-body modes and SSOR-smoothed levels, as
    meshfree.efgm uses above AMG_MIN_NNZ), CG + GAMG with PETSc's defaults, and SuperLU when small."""
    import scipy.sparse.linalg as spla
    methods = {"mumps": lambda: solvers.mumps_solve(A, b), "cg_gamg_rigid": lambda: solvers.amg_cg_solve(A, b, nodes, 1e-10),
               "petsc_cg_gamg": lambda: petsc_cg_gamg(A, b)}
    if A.shape[0] <= splu_max:
        methods["splu"] = lambda: spla.splu(A.tocsc()).solve(b)
        methods["splu_mmd_symmetric"] = lambda: spla.splu(
            A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True)).solve(b)
    return methods


SOLVER_COLUMNS = ("mumps", "cg_gamg_rigid", "petsc_cg_gamg", "splu")


def bench_solvers(spacings, bench, splu_max):
    out = {}
    for h in spacings:
        m = efgm_model(h)
        A, b = m.system()
        case = f"solver_h{h:g}"
        res = {}
        for name, f in solver_methods(A, b, splu_max, m.nodes).items():
            sec, rep, x = bench.time(f, m.dofs)
            r = np.inf if x is None else float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
            bench.add(case, "efgm", m.n_nodes, m.dofs, A.nnz, f"solve_{name}", sec, rep)
            res[name] = {"seconds": sec, "relative_residual": r}
        out[f"h={h:g}"] = res
    return out


def bench_zero_energy_check(spacings, bench):
    """What the zero-energy check costs (:func:`meshfree.efgm.check_zero_energy`: two inverse-iteration
    steps with the direct solve's factorisation and the difference energy over K's entries): the solve
    phase of meshfree.solve on the cantilever with the check (default) and without
    (``solver.zero_energy_ratio = 0``), interleaved in one run; medians."""
    out = {}
    for h in spacings:
        scenes = {"checked": cantilever(h), "unchecked": cantilever(h).with_overrides(solver__zero_energy_ratio=0)}
        phase = {k: [] for k in scenes}

        def run(k):
            r = meshfree.solve(scenes[k])
            phase[k].append(r.stats["timings"]["solve"])
            return r
        timed = bench.time_interleaved({k: (lambda k=k: run(k)) for k in scenes})
        r = timed["checked"][2]
        sec = {k: float(np.median(v[1:])) for k, v in phase.items()}      # the warm-up run left out
        for k, v in sec.items():
            bench.add(f"zero_energy_check_h{h:g}", "efgm", r.stats["n_nodes"], r.stats["dofs"], r.stats["nnz"],
                      f"solve_{k}", v, len(phase[k]) - 1)
        out[f"h={h:g}"] = {"dofs": r.stats["dofs"], "solver": r.stats["solver"]["solver"],
                           "ratio": r.stats["zero_energy_ratio"], "solve_checked_s": sec["checked"],
                           "solve_unchecked_s": sec["unchecked"],
                           "overhead_percent": 100 * (sec["checked"] / sec["unchecked"] - 1)}
    return out
