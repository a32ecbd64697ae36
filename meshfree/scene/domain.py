"""What every geometry kind offers (the base class of :mod:`.geometry` and :mod:`.gmsh_files`):
sample points, jittered nodes, regions; and :func:`divisions`, the number of grid divisions of a length
at a spacing, which both backends use so that their grids share nodes.
"""

import numpy as np

from ..errors import SceneError


def divisions(length, h):
    return max(1, int(round(length / h)))


class _Geometry:
    region_names = ()

    def sample_points(self, n, seed=12345):
        """Deterministic pseudo-random points inside the domain (about n of them)."""
        rng = np.random.default_rng(seed)
        lo, hi = self.bbox
        pts = lo + rng.random((4 * n, len(lo))) * (hi - lo)
        return pts[self.contains(pts)][:n]

    def jitter_nodes(self, nodes, h, fraction, seed):
        """Perturb interior nodes by up to ``fraction * h`` per axis (seeded); boundary nodes stay."""
        rng = np.random.default_rng(seed)
        on_b = np.zeros(len(nodes), bool)
        for name in self.boundary_names:
            on_b |= self.on_boundary(nodes, name)
        moved = nodes + rng.uniform(-fraction * h, fraction * h, nodes.shape)
        ok = ~on_b & self.contains(moved) & ~np.any([self.on_boundary(moved, b) for b in self.boundary_names], 0)
        out = nodes.copy()
        out[ok] = moved[ok]
        return out

    def in_region(self, points, name):
        raise SceneError(f"geometry has no named region {name!r}", key="regions")
