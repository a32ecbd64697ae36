"""Geometry kinds of the scene contract: node sets, inside tests, boundary quadrature and normals.

:func:`build_geometry` builds every kind: the analytic ones here, ``gmsh`` (a file,
:mod:`meshfree.scene.gmsh_files`) and ``lv_ellipsoid`` (the left-ventricle phantom, :mod:`meshfree.scene.lv`).

Every geometry offers, with points first in every array:

* ``bbox`` -> (lo (dim,), hi (dim,)); ``measure`` (area or volume);
* ``contains(points)`` -> (n,) bool; ``on_boundary(points, name)`` -> (n,) bool;
* ``grid_nodes(h)`` -> (n_nodes, dim), a regular node set of spacing about h that includes the
  boundary; ``jitter_nodes``;
* ``boundary_quadrature(name, h, order)`` -> points (q, dim), weights (q,), outward unit normals
  (q, dim), segment index (q,) (boundary pieces of size about h, used for piecewise-constant
  Lagrange multipliers);
* ``conforming_quadrature(h, order)`` -> (points, weights) exact-geometry cells, or None.
"""

import numpy as np

from ..errors import SceneError
from .domain import _Geometry, divisions
from .quadrature import cell_gauss, gauss_legendre, grid_cells, piecewise_edges, tensor_rule


def build_geometry(spec, dim, source=None):
    kind = spec["kind"]
    if kind == "rectangle" or kind == "box":
        return Box(spec["origin"], spec["size"])
    if kind == "annulus":
        return Annulus(spec["center"], spec["inner_radius"], spec["outer_radius"])
    if kind == "spherical_shell":
        return SphericalShell(spec["center"], spec["inner_radius"], spec["outer_radius"])
    if kind == "gmsh":
        from .gmsh_files import GmshGeometry
        return GmshGeometry(spec["path"], dim, source=source)
    if kind == "lv_ellipsoid":
        from .lv import LVGeometry
        return LVGeometry(spec["scale"], spec["mesh_size"], spec["endo"], spec["epi"], spec["base_z"], source=source)
    raise SceneError(f"unknown geometry kind {kind!r}", key="geometry.kind", source=source)


class Box(_Geometry):
    """Rectangle (2D; boundaries left/right/bottom/top) or box (3D; xmin/xmax/ymin/ymax/zmin/zmax)."""

    def __init__(self, origin, size):
        self.lo = np.asarray(origin, dtype=float)
        self.size = np.asarray(size, dtype=float)
        self.hi = self.lo + self.size
        self.dim = len(self.lo)
        names2 = ("left", "right", "bottom", "top")
        names3 = ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")
        self.boundary_names = names2 if self.dim == 2 else names3
        self._faces = {n: (k // 2, k % 2) for k, n in enumerate(self.boundary_names)}  # (axis, side)
        # relative to the size, plus a few ulps of the coordinates: at an offset of 1e8 and a size of
        # 1e-2 an offset-relative tolerance would swallow the whole box
        self._tol = 1e-10 * float(np.max(self.size)) + 16 * float(np.spacing(np.max(np.abs(np.concatenate(
            [self.lo, self.hi])))))

    @property
    def bbox(self):
        return self.lo.copy(), self.hi.copy()

    @property
    def measure(self):
        return float(np.prod(self.size))

    def contains(self, points):
        p = np.asarray(points, dtype=float)
        return np.all((p >= self.lo - self._tol) & (p <= self.hi + self._tol), axis=1)

    def on_boundary(self, points, name):
        axis, side = self._faces[name]
        p = np.asarray(points, dtype=float)
        value = self.hi[axis] if side else self.lo[axis]
        return np.abs(p[:, axis] - value) <= self._tol * 10

    def grid_nodes(self, h):
        axes = [np.linspace(self.lo[k], self.hi[k], divisions(self.size[k], h) + 1) for k in range(self.dim)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel(order="F") for m in mesh], axis=1)

    def boundary_quadrature(self, name, h, order):
        axis, side = self._faces[name]
        others = [k for k in range(self.dim) if k != axis]
        counts = [divisions(self.size[k], h) for k in others]
        ref, rw = tensor_rule(order, self.dim - 1)
        cell_size = np.array([self.size[k] / c for k, c in zip(others, counts)])
        grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
        corners = np.stack([g.ravel() for g in grids], 1) * cell_size + self.lo[others]
        pts_o = (corners[:, None, :] + ref[None] * cell_size).reshape(-1, self.dim - 1)
        n_seg = len(corners)
        pts = np.empty((len(pts_o), self.dim))
        pts[:, others] = pts_o
        pts[:, axis] = self.hi[axis] if side else self.lo[axis]
        w = np.tile(rw * np.prod(cell_size), n_seg)
        normal = np.zeros(self.dim)
        normal[axis] = 1.0 if side else -1.0
        seg = np.repeat(np.arange(n_seg), len(rw))
        return pts, w, np.tile(normal, (len(pts), 1)), seg

    def conforming_quadrature(self, h, order, planes=None):
        """Gauss cells of size about h. ``planes`` (one list of coordinates per axis): the box is first cut
        at them and each piece is divided into cells of about h, so that no cell straddles a plane."""
        if planes is not None and any(len(p) for p in planes):
            return cell_gauss(*grid_cells([piecewise_edges(self.lo[k], self.hi[k], h, planes[k])
                                           for k in range(self.dim)]), order)
        counts = np.array([divisions(s, h) for s in self.size])
        size = self.size / counts
        grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
        corners = np.stack([g.ravel() for g in grids], 1) * size + self.lo
        return cell_gauss(corners, np.broadcast_to(size, corners.shape), order)


class _RadialShell(_Geometry):
    """Region between two concentric circles (2D) or spheres (3D); boundaries inner and outer."""

    boundary_names = ("inner", "outer")

    def __init__(self, center, inner_radius, outer_radius):
        self.center = np.asarray(center, dtype=float)
        self.ri, self.ro = float(inner_radius), float(outer_radius)
        self._tol = 1e-10 * self.ro + 16 * float(np.spacing(self.ro + np.max(np.abs(self.center))))

    @property
    def bbox(self):
        return self.center - self.ro, self.center + self.ro

    def _radius(self, points):
        return np.linalg.norm(np.asarray(points, dtype=float) - self.center, axis=1)

    def contains(self, points):
        r = self._radius(points)
        return (r >= self.ri - self._tol) & (r <= self.ro + self._tol)

    def on_boundary(self, points, name):
        r = self._radius(points)
        return np.abs(r - (self.ri if name == "inner" else self.ro)) <= 1e-9 * self.ro + 10 * self._tol


class Annulus(_RadialShell):
    """Annulus (2D) between inner_radius and outer_radius; boundaries inner and outer."""

    dim = 2

    @property
    def measure(self):
        return np.pi * (self.ro ** 2 - self.ri ** 2)

    def grid_nodes(self, h):
        nr = divisions(self.ro - self.ri, h)
        out = []
        for k, r in enumerate(np.linspace(self.ri, self.ro, nr + 1)):
            nt = max(8, divisions(2 * np.pi * r, h))
            t = (np.arange(nt) + 0.5 * (k % 2)) * 2 * np.pi / nt
            out.append(self.center + r * np.stack([np.cos(t), np.sin(t)], 1))
        return np.concatenate(out)

    def boundary_quadrature(self, name, h, order):
        r = self.ri if name == "inner" else self.ro
        nt = max(8, divisions(2 * np.pi * r, h))
        x, w = gauss_legendre(order)
        t = ((np.arange(nt)[:, None] + x[None]) * 2 * np.pi / nt).ravel()
        e_r = np.stack([np.cos(t), np.sin(t)], 1)
        weights = np.tile(w * 2 * np.pi / nt * r, nt)
        normal = -e_r if name == "inner" else e_r
        return self.center + r * e_r, weights, normal, np.repeat(np.arange(nt), order)

    def conforming_quadrature(self, h, order):
        nr = divisions(self.ro - self.ri, h)
        nt = max(8, divisions(np.pi * (self.ri + self.ro), h))
        ref, rw = tensor_rule(order, 2)
        ir, it = np.meshgrid(np.arange(nr), np.arange(nt), indexing="ij")
        dr, dt = (self.ro - self.ri) / nr, 2 * np.pi / nt
        r = (self.ri + (ir.ravel()[:, None] + ref[None, :, 0]) * dr).ravel()
        t = ((it.ravel()[:, None] + ref[None, :, 1]) * dt).ravel()
        w = np.tile(rw, nr * nt) * dr * dt * r
        return self.center + r[:, None] * np.stack([np.cos(t), np.sin(t)], 1), w


class SphericalShell(_RadialShell):
    """Spherical shell (3D) between inner_radius and outer_radius; boundaries inner and outer."""

    dim = 3

    @property
    def measure(self):
        return 4 / 3 * np.pi * (self.ro ** 3 - self.ri ** 3)

    def grid_nodes(self, h):
        """Concentric layers of Fibonacci-sphere points (about h apart on each layer)."""
        nr = divisions(self.ro - self.ri, h)
        golden = np.pi * (3 - np.sqrt(5))
        out = []
        for k, r in enumerate(np.linspace(self.ri, self.ro, nr + 1)):
            n = max(12, int(round(4 * np.pi * r * r / (h * h))))
            i = np.arange(n) + 0.5
            z = 1 - 2 * i / n
            rho = np.sqrt(1 - z * z)
            phi = golden * i + 0.7 * k
            out.append(self.center + r * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1))
        return np.concatenate(out)

    @staticmethod
    def _sphere_rule(r, h, order):
        """Gauss points on the unit sphere for cells about h wide at radius r: bands of equal polar
        angle, each cut into azimuthal cells about as long as the band is wide (fewer near the poles),
        Gauss points in (cos(theta), phi) so that the area is exact. Cells of equal cos(theta) would be
        ~sqrt(2 h r) long at the poles, far longer than h: under-integrated polar caps there, an error
        that grows as h shrinks. Returns unit vectors (q, 3), areas on the unit sphere (q,), cell ids."""
        nt = max(4, divisions(np.pi * r, h))
        theta = np.linspace(0.0, np.pi, nt + 1)
        u_hi, u_lo = np.cos(theta[:-1]), np.cos(theta[1:])
        widest = np.maximum(np.sin(theta[:-1]), np.sin(theta[1:]))      # the band's longest parallel
        nphi = np.maximum(3, np.round(2 * np.pi * r * widest / h).astype(np.int64))
        band = np.repeat(np.arange(nt), nphi)                           # one entry per cell
        cell_phi = np.arange(len(band)) - np.repeat(np.cumsum(nphi) - nphi, nphi)
        du, dp = (u_hi - u_lo)[band], 2 * np.pi / nphi[band]
        ref, rw = tensor_rule(order, 2)
        u = (u_lo[band][:, None] + ref[None, :, 0] * du[:, None]).ravel()
        p = ((cell_phi[:, None] + ref[None, :, 1]) * dp[:, None]).ravel()
        s = np.sqrt(np.clip(1 - u * u, 0, None))
        e_r = np.stack([s * np.cos(p), s * np.sin(p), u], 1)
        return e_r, (rw[None, :] * (du * dp)[:, None]).ravel(), np.repeat(np.arange(len(band)), len(rw))

    def boundary_quadrature(self, name, h, order):
        r = self.ri if name == "inner" else self.ro
        e_r, area, seg = self._sphere_rule(r, h, order)
        normal = -e_r if name == "inner" else e_r
        return self.center + r * e_r, area * r * r, normal, seg

    def conforming_quadrature(self, h, order):
        """Radial layers about h thick, each with the cells of :meth:`_sphere_rule` at its middle radius."""
        nr = divisions(self.ro - self.ri, h)
        dr = (self.ro - self.ri) / nr
        x, wx = gauss_legendre(order)
        pts, wts = [], []
        for i in range(nr):
            e_r, area, _ = self._sphere_rule(self.ri + (i + 0.5) * dr, h, order)
            r = self.ri + (i + x) * dr                                  # (order,) radii of the layer
            pts.append((r[:, None, None] * e_r[None]).reshape(-1, 3))
            wts.append((wx[:, None] * dr * r[:, None] ** 2 * area[None]).ravel())
        return self.center + np.concatenate(pts), np.concatenate(wts)
