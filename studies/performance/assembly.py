"""Stiffness assembly of the cantilever, shape functions included, against dolfinx P1 at equal DOFs
(EFGM in one thread; also with the library's default threads, reported)."""

import numpy as np

from meshfree import efgm
from meshfree.efgm import workers
from meshfree.scene import materials

from .common import cantilever


# ----------------------------------------------------------------------------- assembly vs dolfinx
def efgm_model(spacing):
    return efgm.discretize(cantilever(spacing))


def bench_assembly(spacings, bench, threads=1):
    import fem_reference
    from fem_reference import compat
    out = {}
    for h in spacings:
        scene = cantilever(h)
        m = efgm.discretize(scene)
        qpts, qw = m.quadrature
        c = materials.stiffness_at(scene, qpts)
        case = f"assembly_h{h:g}"
        dofs = m.dofs
        s_shape, r1, (Phi, grads) = bench.time(lambda: m.shape(qpts), dofs)
        s_k, r2, K = bench.time(lambda: efgm.stiffness_matrix(grads, c, qw), dofs)
        s_both, r3, _ = bench.time(lambda: efgm.stiffness_matrix(m.shape(qpts)[1], c, qw), dofs)
        s_all, r4, _ = bench.time(lambda: efgm.discretize(scene), dofs)
        if threads > 1:                      # reported: the target compares one thread with dolfinx
            with workers.using_threads(threads):
                s_thr, r7, K_thr = bench.time(lambda: efgm.stiffness_matrix(m.shape(qpts)[1], c, qw), dofs)
            bench.add(case, f"efgm_{threads}_threads", m.n_nodes, dofs, K.nnz, "stiffness_with_shape", s_thr, r7)
        for phase, sec, rep in (("shape_functions", s_shape, r1), ("stiffness_from_gradients", s_k, r2),
                                ("stiffness_with_shape", s_both, r3), ("discretize_all", s_all, r4)):
            bench.add(case, "efgm", m.n_nodes, dofs, K.nnz, phase, sec, rep)
        fm = fem_reference.discretize(scene)
        f_k, r5, KF = bench.time(lambda: compat.assemble_matrix(fm.forms["K"]), fm.dofs)
        f_all, r6, _ = bench.time(lambda: fem_reference.discretize(scene), fm.dofs)
        bench.add(case, "fem", fm.n_nodes, fm.dofs, KF.nnz, "stiffness", f_k, r5)
        bench.add(case, "fem", fm.n_nodes, fm.dofs, KF.nnz, "discretize_all", f_all, r6)
        out[f"h={h:g}"] = {"efgm_dofs": dofs, "fem_dofs": fm.dofs, "efgm_quadrature_points": len(qw),
                           "fem_cells": fm.n_cells, "efgm_nnz": K.nnz, "fem_nnz": KF.nnz,
                           "efgm_stiffness_with_shape_s": s_both, "fem_stiffness_s": f_k,
                           "ratio_stiffness_with_shape": s_both / f_k, "ratio_stiffness_only": s_k / f_k,
                           "ratio_discretize_all": s_all / f_all}
        if threads > 1:
            out[f"h={h:g}"].update(threads=threads, ratio_stiffness_with_shape_threads=s_thr / f_k,
                                   threads_speedup=s_both / s_thr,
                                   threads_bit_identical=bool(np.array_equal(K.data, K_thr.data)
                                                              and np.array_equal(K.indices, K_thr.indices)))
    return out
