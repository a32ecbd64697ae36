"""The Kalman study's runs: every model set-up, formulation and SNR, with the baselines beside them.

A *task* is one compared model (table, method, set-up); it runs, for each formulation and SNR, the
process-noise calibration (likelihood summed over calibration seeds), the oracle sweep (true error per q on
oracle seeds: a reference, and the process-noise sensitivity curve; never used for reported errors) and the
evaluation seeds. Noise draws are common to every model, formulation and SNR: seed k gives one standard
normal array, scaled by each SNR's sigma, so EFGM and FEM are compared on the same measurements (paired
ratios). Tasks run in a process pool; results are rows (dicts), merged in a fixed order.
"""

import numpy as np

from . import model as km

NOT_APPLICABLE = -1.0        # the dilation of a FEM row (tables hold numbers only)
ORACLE_OFFSET = 1000          # oracle seeds: seed + 1000 + k (disjoint from evaluation and calibration seeds)


def noise_variance(z, snr_db):
    """sigma^2 = mean(z^2) / 10^(SNR/10)."""
    return float(np.mean(z ** 2) / 10 ** (snr_db / 10))


def standard_noise(seed, shape):
    """The standard normal draws of a seed (frames, measured values), shared by every SNR."""
    return np.random.default_rng(seed).standard_normal(shape)


def measurements(truth_nodes, edge, sigma2, seed):
    """Noisy edge-node displacements (frames, 2 n_edge), node-major (x, y per node), for ``seed``."""
    z = truth_nodes[:, edge, :].reshape(len(truth_nodes), -1)
    return z + np.sqrt(sigma2) * standard_noise(seed, z.shape)


def nodal_errors(estimate, truth):
    """|estimate - truth| per frame and node (frames, n_nodes)."""
    return np.linalg.norm(estimate - truth, axis=2)


def is_paper_variant(variant):
    return all(variant[k] == km.PAPER[k] for k in km.PAPER)


def tasks(cfg, grid, tables=(1, 2)):
    """The compared models to run: Table 2 (anisotropic) on every set-up of the grid (EFGM: dilation x
    interface x position; FEM: position), Table 1 (isotropic) on the paper's set-up only."""
    out = []
    for table in tables:
        if table == 2:
            for position in grid["position"]:
                for dilation in grid["dilation"]:
                    for interface in grid["interface"]:
                        out.append({"table": 2, "method": "efgm", "variant": {"dilation": float(dilation),
                                    "interface": interface, "position": position}})
                out.append({"table": 2, "method": "fem", "variant": dict(km.PAPER, position=position)})
        else:
            out += [{"table": 1, "method": m, "variant": dict(km.PAPER)} for m in ("efgm", "fem")]
    return out


def seeds_for(task, snr_db, grid, n_paper):
    """Evaluation seeds of a cell: ``n_paper`` at the paper's point (the paper's SNR and set-up; for FEM,
    which has no dilation or interface treatment, the paper's SNR and interface position), else
    grid["seeds"] (the first of them: cells of fewer seeds pair with the first seeds of the others)."""
    v = task["variant"]
    paper_snr = np.isclose(snr_db, grid["paper_snr_db"])
    at_paper = paper_snr and (v["position"] == "column" if task["method"] == "fem" else is_paper_variant(v))
    return n_paper if at_paper else min(grid["seeds"], n_paper)


def run_task(cfg, grid, task, truths, n_paper):
    """All cells of one compared model; returns (per-seed rows, cell rows, the first seed's per-frame
    errors (key: formulation) and filtered displacements (key: formulation + "_estimate") at the paper's
    SNR, sensitivity rows)."""
    v = task["variant"]
    truth = truths[v["position"]]
    nodes = km.plate_nodes(cfg)
    edge = km.edge_node_index(cfg, nodes)
    fm = km.FilterModel(cfg, task["method"], task["table"] == 2, variant=v)
    z = truth[:, edge, :].reshape(len(truth), -1)
    noise_free = float(nodal_errors(fm.noise_free(z), truth).mean())
    label = {"table": task["table"], "method": task["method"], "dilation": v["dilation"] if task["method"] == "efgm"
             else NOT_APPLICABLE, "interface": v["interface"] if task["method"] == "efgm" else "none",
             "position": v["position"]}
    paper = is_paper_variant(v)
    base = cfg["seed"]
    per_seed, cells, first, sens = [], [], {}, []
    for snr in grid["snr_db"]:
        sigma2 = noise_variance(z, snr)
        cal = [measurements(truth, edge, sigma2, base - 1 - k) for k in range(grid["calibration_seeds"])]
        oracle_y = [measurements(truth, edge, sigma2, base + ORACLE_OFFSET + k) for k in range(grid["oracle_seeds"])]
        n_eval = seeds_for(task, snr, grid, n_paper)
        smooth = paper                     # the smoother runs at the paper's set-up (baselines, tables)
        for formulation in grid["formulations"]:
            q, _ = fm.calibrate(cal, cfg, sigma2, formulation, grid=grid["q_grid"])
            curve = [float(np.mean([nodal_errors(fm.filter(y, cfg, sigma2, qq, formulation), truth).mean()
                                    for y in oracle_y])) for qq in grid["q_grid"]]
            q_oracle = float(grid["q_grid"][int(np.argmin(curve))])
            if paper and np.isclose(snr, grid["paper_snr_db"]):
                sens += [dict(label, formulation=formulation, q=float(qq), total_mean=c)
                         for qq, c in zip(grid["q_grid"], curve)]
            errs = {"filtered": [], "smoothed": []}
            for k in range(n_eval):
                y = measurements(truth, edge, sigma2, base + k)
                if smooth:
                    f, s = fm.run(y, cfg, sigma2, q, formulation)
                    estimates = {"filtered": f, "smoothed": s}
                else:
                    estimates = {"filtered": fm.filter(y, cfg, sigma2, q, formulation)}
                for kind, est in estimates.items():
                    e = nodal_errors(est, truth)
                    errs[kind].append(float(e.mean()))
                    per_seed.append(dict(label, formulation=formulation, snr_db=float(snr), seed=base + k,
                                         estimate=kind, total_mean=float(e.mean()), total_sd=float(e.std())))
                    if k == 0 and kind == "filtered" and np.isclose(snr, grid["paper_snr_db"]):
                        first[formulation] = e
                        first[f"{formulation}_estimate"] = est
            for kind, values in errs.items():
                if values:
                    cells.append(dict(label, formulation=formulation, snr_db=float(snr), estimate=kind,
                                      q=q, q_oracle=q_oracle, seeds=len(values), mean_error=float(np.mean(values)),
                                      ci95=ci95(values)[1], noise_free=noise_free))
    return per_seed, cells, first, sens


def ci95(values):
    """Mean and 95 % half-width (1.96 standard errors) of per-seed values."""
    v = np.asarray(values, dtype=float)
    half = 1.96 * np.std(v, ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.nan
    return float(np.mean(v)), float(half)


def zero_motion_error(truth):
    """The error of the estimate "the plate does not move": the mean nodal displacement."""
    return float(np.linalg.norm(truth, axis=2).mean())


def measurement_errors(truth, edge, sigma2, seeds):
    """Per-seed mean error of the raw measurements at the edge nodes (the only nodes they cover)."""
    out = []
    for s in seeds:
        y = measurements(truth, edge, sigma2, s).reshape(len(truth), -1, 2)
        out.append(float(np.linalg.norm(y - truth[:, edge, :], axis=2).mean()))
    return out
