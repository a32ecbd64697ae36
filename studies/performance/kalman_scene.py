"""The Kalman study's 66-node scene: state-space build, one filter pass and one filter + RTS smoother
pass, per backend."""

import numpy as np

from studies.output import REPO


# ----------------------------------------------------------------------------- Kalman scene
def bench_kalman(bench):
    """State-space build (Eq. 21-25), one filter pass and one filter + RTS smoother pass (the Kalman study's
    run: one forward pass for both) of the 66-node Kalman scene, per backend."""
    import tomllib as _toml
    from meshfree.tracking import statespace
    from studies.kalman import grid as kg
    from studies.kalman import model as km
    kcfg = _toml.loads((REPO / "studies" / "kalman" / "config.toml").read_text())
    truth, _, _ = km.ground_truth(kcfg, REPO / "results" / "_cache", np.zeros((1, 2)))
    nodes = km.plate_nodes(kcfg)
    edge = km.edge_node_index(kcfg, nodes)
    sigma2 = kg.noise_variance(truth[:, edge, :], kcfg["measurement"]["snr_db"])
    y = kg.measurements(truth, edge, sigma2, kcfg["seed"])
    dt = float(km.frame_times(kcfg)[1])
    out = {}
    for method in ("efgm", "fem"):
        fm = km.FilterModel(kcfg, method, True)
        m = fm.model
        Kt = (m.K + m.Kb).tocsr()
        s_ss, rep, _ = bench.time(lambda: statespace.discretize(m.M, m.C, Kt, dt, process_noise=1.0))
        s_f, rep_f, _ = bench.time(lambda: fm.filter(y, kcfg, sigma2, 1e-3))
        s_fs, rep_fs, _ = bench.time(lambda: fm.run(y, kcfg, sigma2, 1e-3))
        size = (len(m.nodes), m.K.shape[0], m.K.nnz)
        bench.add("kalman_66_nodes", method, *size, "statespace", s_ss, rep)
        bench.add("kalman_66_nodes", method, *size, "filter", s_f, rep_f)
        bench.add("kalman_66_nodes", method, *size, "filter_and_smoother", s_fs, rep_fs)
        out[method] = {"statespace_s": s_ss, "filter_s": s_f, "filter_and_smoother_s": s_fs,
                       "dofs": int(m.K.shape[0])}
    return out
