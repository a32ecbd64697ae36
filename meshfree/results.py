"""The result schema and phase timers shared by both backends.

Phase names are fixed so that studies and benchmarks compare like with like:
``geometry`` (nodes, mesh, quadrature points), ``discretize`` (shape functions / function spaces),
``assemble`` (K, f, boundary terms, M and C when needed), ``solve`` and ``post``.
"""

import resource
import sys
import time
from contextlib import contextmanager

import numpy as np

PHASES = ("geometry", "discretize", "assemble", "solve", "post")


class PhaseTimer:
    """Wall-clock seconds per named phase (accumulating)."""

    def __init__(self):
        self.timings = {p: 0.0 for p in PHASES}

    @contextmanager
    def phase(self, name):
        if name not in self.timings:
            raise KeyError(f"unknown phase {name!r}; phases are {PHASES}")
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] += time.perf_counter() - start


def peak_rss_mb():
    """Peak resident set size of this process in MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 if sys.platform != "darwin" else peak / 2 ** 20


def strain_tensor(grads):
    """Tensor strain (n_points, dim, dim) from displacement gradients (n_points, dim, dim) [i, j] = du_i/dx_j."""
    return 0.5 * (grads + np.swapaxes(grads, 1, 2))


class Result:
    """A static solution. ``displacement(points)`` -> (m, dim); ``strain(points)`` -> (m, dim, dim)
    tensor strain; ``stats`` dict with n_nodes, dofs, n_quadrature, nnz, timings, peak_rss_mb, backend and
    solver (what solved the system: :func:`meshfree.solvers.linear.solver_info`).

    ``model`` is the discretised model the solution belongs to, ``U`` the solution vector (dofs,)
    in node-major order (U.reshape(n_nodes, dim)); for EFGM these are nodal *parameters*, not nodal
    displacements: use ``displacement(model.nodes)``.
    """

    def __init__(self, model, U, stats, multipliers=None):
        self.model = model
        self.U = U
        self.stats = stats
        self.multipliers = multipliers

    @property
    def dim(self):
        return self.model.dim

    def __repr__(self):
        s = self.stats
        return (f"<Result {s.get('backend', '?')}: {s.get('n_nodes', '?')} nodes, {s.get('dofs', '?')} dofs, "
                f"scene {getattr(self.model.scene, 'name', '?')!r}>")

    def displacement(self, points):
        """Displacement (m, dim) at points: one point (dim,) or many (m, dim)."""
        from .fields import as_points
        points = as_points(points, self.dim)
        return self.model.interpolation(points) @ self.U.reshape(-1, self.dim)

    def displacement_gradient(self, points):
        """Displacement gradients (m, dim, dim), [i, j] = du_i / dx_j, at one point or many."""
        from .fields import as_points, displacement_gradient
        return displacement_gradient(self.model.gradient(as_points(points, self.dim)), self.U)

    def strain(self, points):
        """Small-strain tensors (m, dim, dim) at one point or many."""
        return strain_tensor(self.displacement_gradient(points))

    def stress(self, points):
        """Cauchy stress tensors (m, dim, dim) at one point or many (the material of each point's region)."""
        from .fields import stress
        return stress(self, points)

    def von_mises(self, points):
        """Von Mises stress (m,) at one point or many (2D: with the out-of-plane stress of plane strain)."""
        from .fields import von_mises
        return von_mises(self, points)

    def to_meshio(self):
        """A meshio.Mesh for ParaView: triangles or tetrahedra with displacement, strain, stress, von Mises,
        region and fibre direction at the vertices (:func:`meshfree.fields.to_meshio`)."""
        from .fields import to_meshio
        return to_meshio(self)

    def strain_energy(self):
        """U^T K U / 2 with the bulk stiffness only (no boundary-condition terms)."""
        return 0.5 * float(self.U @ (self.model.K @ self.U))


def reset_rss_high_water():
    """Reset the kernel's peak-RSS counter of this process (Linux /proc/self/clear_refs); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def rss_high_water_mb():
    """Peak RSS since the last :func:`reset_rss_high_water` (VmHWM, MiB); falls back to :func:`peak_rss_mb`."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return peak_rss_mb()
