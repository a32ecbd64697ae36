"""The ground truth at the compared models' points: the LV tracking study's P2 model, evaluated exactly.

The LV tracking study's truth (studies.lv_tracking.truth) keeps its unit responses on a 1 mm grid for the
image renderer; strains from a trilinear grid are first-order accurate only. Here the same two unit
solutions (unit endocardial pressure, unit active tension) are evaluated with the P2 basis itself, values
and gradients, at the points this study scores: the models' nodes and the strain points. Cached in
results/_cache by the truth's key and the points.
"""

import hashlib
from dataclasses import dataclass

import numpy as np

from meshfree.fields import displacement_gradient
from studies.lv_tracking import truth as tracking_truth
from studies.output import read_npz, write_npz

VERSION = 1


@dataclass
class Exact:
    """Unit responses at points: ``values`` (2, m, 3) and ``gradients`` (2, m, 3, 3) (grad[.., i, j] =
    d u_i / d x_j), i = 0 the unit pressure, 1 the unit tension; ``amplitudes`` (2, F) per frame."""
    values: np.ndarray
    gradients: np.ndarray
    amplitudes: np.ndarray

    def displacement(self, k):
        """(m, 3) at frame k (0-based)."""
        return np.tensordot(self.amplitudes[:, k], self.values, axes=1)

    def gradient(self, k):
        """(m, 3, 3) at frame k."""
        return np.tensordot(self.amplitudes[:, k], self.gradients, axes=1)

    def displacements(self):
        """(F, m, 3) over the cycle."""
        return np.einsum("if,imc->fmc", self.amplitudes, self.values)


def evaluate(tcfg, quick, truth, points, cache_dir):
    """:class:`Exact` at ``points`` (m, 3) for the truth of the LV tracking configuration ``tcfg``."""
    points = np.ascontiguousarray(points, dtype=float)
    digest = hashlib.sha256(points.round(9).tobytes()).hexdigest()[:16]
    key = tracking_truth.cache_key({"truth": truth.key, "points": digest, "version": VERSION,
                                    "code": tracking_truth.source_hash(__file__, tracking_truth.__file__)})
    path = cache_dir / f"lv_exact_{key}.npz"
    m = len(points)
    cached = read_npz(path, {"values": (2, m, 3), "gradients": (2, m, 3, 3)})
    if cached is None:
        model, U = tracking_truth.unit_solutions(tracking_truth.truth_scene(tcfg, quick))
        P = model.interpolation(points)
        G = model.gradient(points)
        values = np.stack([P @ u.reshape(-1, 3) for u in U])
        gradients = np.stack([displacement_gradient(G, u) for u in U])
        cached = {"values": values, "gradients": gradients, "stats": {"points": m}}
        write_npz(path, cached)
    return Exact(cached["values"], cached["gradients"], np.stack([truth.pressure, truth.tension]))
