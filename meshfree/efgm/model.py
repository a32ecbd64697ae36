"""The discretised EFGM model of a scene (:class:`EFGMModel`): its nodes, support sizes and
quadrature, shape functions at any point, and the static system; and the support sizes a scene asks
for (:func:`support_radii`, the paper's adaptive influence domain).

Degrees of freedom are node-major: dof = node * dim + component, so U.reshape(n_nodes, dim).
"""

import numpy as np

import contextlib

from ..errors import SceneError, SingularMomentError
from .assembly import _pattern_positions
from .boundary import assemble_loads
from .mls import adaptive_shape_functions, local_spacing, shape_functions


class EFGMModel:
    """Discretised EFGM model of a scene.

    Attributes: ``nodes`` (n, dim); ``K``, ``f``; ``M``, ``C`` (None for static scenes); ``Kb``, ``Rb``
    (penalty and/or Nitsche terms, zero if none); ``G``, ``g`` (Lagrange constraints G U = g, None if
    none); ``radius`` support sizes; ``quadrature`` (points, weights); ``stats``.
    """

    backend = "efgm"

    def __init__(self, scene, nodes, radius, node_bits, timer):
        self.scene = scene
        self.dim = scene.dim
        self.nodes = nodes
        self.radius = radius
        self.node_bits = node_bits
        self.timer = timer
        e = scene.discretization["efgm"]
        self._sf = dict(basis=e["basis"], weight=e["weight"], support=e["support"],
                        condition_limit=max(e["condition_limit"], 1e12))
        self.K = self.f = self.M = self.C = self.G = self.g = None

    @property
    def n_nodes(self):
        return len(self.nodes)

    @property
    def dofs(self):
        return self.n_nodes * self.dim

    def _labels(self, points, labels=None):
        if self.node_bits is None:
            return {}
        labels = self.scene.region_index(points) if labels is None else np.asarray(labels)
        return {"point_labels": labels, "node_bits": self.node_bits}

    def shape(self, points, derivatives=True, values=True, labels=None):
        """(Phi, grads) at points; see :func:`meshfree.efgm.mls.shape_functions`. With visibility, each point
        sees the nodes of its region (``labels``, default :meth:`Scene.region_index`: a side at interfaces)."""
        points = np.asarray(points, dtype=float)
        try:
            return shape_functions(self.nodes, points, self.radius, derivatives=derivatives, values=values,
                                       **self._sf, **self._labels(points, labels))
        except SingularMomentError:
            outside = np.nonzero(~self.scene.domain.contains(points))[0] if points.ndim == 2 else []
            if len(outside):                 # the cause, rather than the support it leads to
                raise ValueError(f"point {points[outside[0]]} lies outside the domain ({len(outside)} of "
                                 f"{len(points)} points)") from None
            raise

    def display_mesh(self):
        """(points, cells) shown in ParaView: the gmsh mesh of a gmsh scene, else a Delaunay triangulation
        (tetrahedralisation) of the nodes, simplices outside the domain dropped (display only)."""
        from ..fields import delaunay_display_cells
        dom = self.scene.domain
        if hasattr(dom, "vertices") and hasattr(dom, "cells"):
            return np.asarray(dom.vertices), np.asarray(dom.cells)
        return self.nodes, delaunay_display_cells(dom, self.nodes)

    def interpolation(self, points):
        """CSR (m, n_nodes): displacement at points = Phi @ U.reshape(n_nodes, dim)."""
        return self.shape(points, derivatives=False)[0]

    def gradient(self, points):
        """List of dim CSR (m, n_nodes): d/dx_k of the field at points."""
        return self.shape(points)[1]

    def system(self):
        """(K + K^b, f + R^b) of Eq. 9 (static part)."""
        return (self.K + self.Kb).tocsr(), self.f + self.Rb

    @contextlib.contextmanager
    def system_in_place(self):
        """Context manager giving (K + K^b, f + R^b) as :meth:`system` does, without a copy of K when
        K^b's pattern lies within K's (penalty and Nitsche terms couple nodes whose supports meet on the
        boundary, which K couples too): K^b is added into K's own arrays, and the entries it changed are
        restored bit for bit on exit. At 2e6 DOFs the copy is 2 GB of fresh memory. K's rows are sorted
        in place first (the PETSc hand-over needs that anyway)."""
        pos = _pattern_positions(self.K, self.Kb)
        if pos is None:
            yield self.system()
            return
        saved = self.K.data[pos]                      # fancy indexing: a copy of the changed entries
        self.K.data[pos] += self.Kb.data
        try:
            yield self.K, self.f + self.Rb
        finally:
            self.K.data[pos] = saved

    def load_vector(self, t=0.0):
        """External force vector R (dofs,) at time t (loads may depend on t)."""
        return assemble_loads(self.scene, self, t)


def support_radii(scene, nodes, sample_points, node_bits=None, n_shape=0, values=True, sample_labels=None):
    """Node support sizes for a scene: dilation x local node spacing (the scene spacing for generated
    node sets, the distance to the (2 dim)-th nearest node for explicit ones), grown adaptively by
    :func:`meshfree.efgm.mls.adaptive_radii` (the paper's adaptive influence domain). With ``n_shape`` > 0,
    returns (radius, Phi, grads): the shape functions at the first n_shape sample points, or None (see
    :func:`meshfree.efgm.mls.adaptive_shape_functions`; Phi None also with ``values=False``). With visibility,
    ``sample_labels`` gives the sample points' regions (default :meth:`Scene.region_index`)."""
    e = scene.discretization["efgm"]
    if isinstance(scene.discretization["nodes"], np.ndarray):
        spacing = local_spacing(nodes)
    else:
        spacing = np.full(len(nodes), scene.discretization["spacing"])
    if sample_labels is None and node_bits is not None:
        sample_labels = scene.region_index(sample_points)
    labels = {} if node_bits is None else {"point_labels": sample_labels, "node_bits": node_bits}
    if e["min_neighbours"] > len(nodes):
        raise SceneError(f"asks for {e['min_neighbours']} neighbours per point, more than the {len(nodes)} nodes",
                         key="discretization.efgm.min_neighbours", source=scene.source)
    try:
        out = adaptive_shape_functions(nodes, sample_points, e["dilation"] * spacing, n_shape, basis=e["basis"],
                                           weight=e["weight"], support=e["support"], adaptive=e["adaptive"],
                                           min_neighbours=e["min_neighbours"], condition_limit=e["condition_limit"],
                                           growth_factor=e["growth_factor"], max_growth_steps=e["max_growth_steps"],
                                           values=values, **labels)
        return out if n_shape else out[0]
    except SingularMomentError as exc:
        raise SingularMomentError(exc.message, point=exc.point, n_neighbours=exc.n_neighbours,
                                  key="discretization.efgm.dilation", source=scene.source) from None


def node_region_bits(scene, nodes):
    """Bitmask (n,) of the regions each node belongs to; nodes on an interface belong to both sides."""
    eps = 1e-6 * scene.discretization["spacing"]
    bits = np.zeros(len(nodes), dtype=np.int64)
    offsets = [np.zeros(scene.dim)]
    for k in range(scene.dim):
        for s in (-1, 1):
            o = np.zeros(scene.dim)
            o[k] = s * eps
            offsets.append(o)
    for o in offsets:
        p = nodes + o
        inside = scene.domain.contains(p)
        bits[inside] |= np.left_shift(1, scene.region_index(p[inside]))
    return bits
