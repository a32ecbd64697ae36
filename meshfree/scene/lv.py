"""Geometry kind ``lv_ellipsoid``: an open left-ventricle phantom, the truncated prolate ellipsoidal
shell of the Land et al. (2015) cardiac-mechanics benchmark, and its rule-based fibres.

The shell (lengths in mm before ``scale``): endocardium an ellipsoid of semi-axes (7, 7, 17), epicardium
(10, 10, 20), both centred at the origin with the long axis along z and the apex at negative z, cut by
the base plane z = 5; everything is kept at z <= base_z. Every length is multiplied by ``scale``
(default 2.5: endocardium 17.5 / 42.5 mm, epicardium 25 / 50 mm, base at z = 12.5 mm, a wall 7.5 mm thick
at the equator and at the apex, i.e. 5.9 voxels of 1.27 mm in-plane). Boundaries ``endo``, ``epi`` and
``base``; one region, ``myocardium``.

The mesh is built in this process with the gmsh Python API (OpenCASCADE: two unit spheres dilated to the
ellipsoids, epicardium minus endocardium, minus a box above the base plane), one thread, mesh sizes
``mesh_size`` everywhere (no size from points or curvature), 2D algorithm 6 (Frontal-Delaunay), 3D
algorithm 1 (Delaunay), gmsh's own optimiser (not Netgen), linear tetrahedra: the same parameters give the
same vertices and cells on one gmsh version. The default ``mesh_size`` is 3.65 mm x scale / 2.5; with
gmsh 4.8 it gives 1776 vertices and 6331 tetrahedra, the size of the paper's canine left ventricle (1746
nodes), and a mesh volume 0.12 % below the exact shell's (the flat facets are chords of the curved
surfaces). Only OCC and mesh calls that gmsh 4.8 and 4.13 both have are used.

:class:`LVGeometry` is a :class:`meshfree.scene.gmsh_files.GmshGeometry` (the same vertices, cells,
named facets, quadrature and point location) that also knows the analytic shell:

* :meth:`LVGeometry.transmural_coordinate` t (n_points,): 0 on the endocardium, 1 on the epicardium;
  the point lies on the ellipsoid whose semi-axes are interpolated linearly in t between the two;
* :meth:`LVGeometry.cardiac_frame` (n_points, 3, 3), the local frame as columns: circumferential c,
  longitudinal l (apex -> base along the meridian, tangent to the t-ellipsoid), radial r (outward, the
  normalised gradient of t); c = l x r, so (c, l, r) is right-handed;
* :meth:`LVGeometry.fiber_directions`: f = cos(a) c + sin(a) l with the helix angle a varying linearly
  in t from ``helix_endo`` (default +60 degrees) to ``helix_epi`` (default -60 degrees). The helix angle
  is measured from the circumferential direction towards the apex-to-base longitudinal direction: +60 at
  the endocardium is the usual right-handed endocardial helix, -60 at the epicardium the left-handed
  epicardial one; :meth:`LVGeometry.fiber_angles` gives the same directions as (azimuth, elevation), the
  angles :class:`meshfree.scene.materials.Material` takes, and :class:`HelixFibres` is that field as a
  material's fibre field (``fiber = "helix"`` in a scene).
"""

import math

import numpy as np

from ..errors import SceneError
from .gmsh_files import GmshGeometry, gmsh_session
from .materials import direction_angles

# the Land et al. (2015) left ventricle in mm, before scale: (short, long) semi-axes and the base plane
ENDO = (7.0, 17.0)
EPI = (10.0, 20.0)
BASE_Z = 5.0
DEFAULT_SCALE = 2.5
# gmsh characteristic length (mm) at the default scale; scaled with scale when mesh_size is not given.
# Vertices with gmsh 4.8 at scale 2.5: 3.8 mm -> 1660, 3.7 -> 1718, 3.65 -> 1776, 3.6 -> 1866, 3.55 -> 1860
# (the paper's left ventricle has 1746 nodes); 6 mm -> 564, 8 mm -> 326; each meshed in 0.3-0.8 s.
MESH_SIZE_AT_DEFAULT_SCALE = 3.65
HELIX_ENDO, HELIX_EPI = 60.0, -60.0
# the shell is refused when its mesh would have more vertices than this (estimated from the volume): it is
# meshed in this process, without a time limit, at a few thousand vertices per second here (7468 vertices at
# 2 mm in 2.3 s, meshing and reading), so a million would take minutes
MAX_NODES = 1_000_000
# vertices per (volume / mesh_size^3): 1776 vertices at 3.65 mm in 5.05e4 mm^3 -> 1.71; finer meshes have
# fewer (7468 at 2 mm -> 1.18), so the estimate errs on the large side
NODES_PER_CUBE = 1.7

BOUNDARIES = ("endo", "epi", "base")
REGION = "myocardium"
_MESH_OPTIONS = {"Mesh.MeshSizeFromPoints": 0, "Mesh.MeshSizeFromCurvature": 0, "Mesh.MeshSizeExtendFromBoundary": 1,
                 "Mesh.Algorithm": 6, "Mesh.Algorithm3D": 1, "Mesh.Optimize": 1, "Mesh.OptimizeNetgen": 0,
                 "Mesh.ElementOrder": 1}


def default_mesh_size(scale):
    """The default gmsh characteristic length (mm) of the shell at ``scale``: about 1746 vertices at any scale."""
    return MESH_SIZE_AT_DEFAULT_SCALE * float(scale) / DEFAULT_SCALE


def cap_volume(a, b, z):
    """Volume of the part z' <= z of the ellipsoid x^2/a^2 + y^2/a^2 + z'^2/b^2 <= 1 (-b <= z <= b):
    pi a^2 [(z + b) - (z^3 + b^3) / (3 b^2)]."""
    z = min(max(z, -b), b)
    return math.pi * a * a * ((z + b) - (z ** 3 + b ** 3) / (3.0 * b * b))


def shell_volume(endo, epi, base_z):
    """Analytic volume of the truncated shell: epicardial cap minus endocardial cap below base_z
    (semi-axes (short, long) already scaled)."""
    return cap_volume(epi[0], epi[1], base_z) - cap_volume(endo[0], endo[1], base_z)


def estimated_nodes(endo, epi, base_z, mesh_size):
    """The number of mesh vertices a mesh size gives, about (from :data:`NODES_PER_CUBE`)."""
    return NODES_PER_CUBE * shell_volume(endo, epi, base_z) / mesh_size ** 3


class LVGeometry(GmshGeometry):
    """The truncated prolate ellipsoidal shell (see the module docstring). Lengths in mm: ``endo`` and
    ``epi`` are (short, long) semi-axes and ``base_z`` the base plane before ``scale``; ``mesh_size``
    (after scaling) defaults to :func:`default_mesh_size`. Attributes ``endo_axes``, ``epi_axes``
    ((short, long), scaled), ``base_z`` (scaled), ``mesh_size``."""

    def __init__(self, scale=DEFAULT_SCALE, mesh_size=None, endo=ENDO, epi=EPI, base_z=BASE_Z, source=None):
        self.dim = 3
        self.source = source
        self.scale = float(scale)
        self.endo_axes = (self.scale * float(endo[0]), self.scale * float(endo[1]))
        self.epi_axes = (self.scale * float(epi[0]), self.scale * float(epi[1]))
        self.base_z = self.scale * float(base_z)
        self.mesh_size = default_mesh_size(scale) if mesh_size is None else float(mesh_size)
        self.path = f"lv_ellipsoid (scale {self.scale:g}, mesh_size {self.mesh_size:g})"
        self._mesh()
        self._prepare()

    def _fail(self, message):
        raise SceneError(f"{message} ({self.path})", key="geometry", source=self.source)

    # ------------------------------------------------------------------ meshing
    def _mesh(self):
        with gmsh_session("lv_ellipsoid") as gmsh:
            saved = {k: gmsh.option.getNumber(k) for k in ("Mesh.MeshSizeMin", "Mesh.MeshSizeMax", *_MESH_OPTIONS)}
            try:
                self._build(gmsh)
                self._extract(gmsh)
            except SceneError:
                raise
            except Exception as exc:
                raise SceneError(f"gmsh failed to mesh the shell: {exc} ({self.path})", key="geometry.mesh_size",
                                 source=self.source) from None
            finally:
                for k, v in saved.items():            # mesh options are global in gmsh: leave them as found
                    gmsh.option.setNumber(k, v)

    def _build(self, gmsh):
        occ = gmsh.model.occ
        (a0, b0), (a1, b1) = self.endo_axes, self.epi_axes
        epi = occ.addSphere(0.0, 0.0, 0.0, 1.0)
        occ.dilate([(3, epi)], 0.0, 0.0, 0.0, a1, a1, b1)
        endo = occ.addSphere(0.0, 0.0, 0.0, 1.0)
        occ.dilate([(3, endo)], 0.0, 0.0, 0.0, a0, a0, b0)
        shell, _ = occ.cut([(3, epi)], [(3, endo)])
        w = 1.1 * a1
        cap = occ.addBox(-w, -w, self.base_z, 2 * w, 2 * w, 1.1 * b1 + abs(self.base_z))
        occ.cut(shell, [(3, cap)])
        occ.synchronize()
        h = self.mesh_size
        gmsh.option.setNumber("Mesh.MeshSizeMin", h)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        for k, v in _MESH_OPTIONS.items():
            gmsh.option.setNumber(k, v)
        gmsh.model.mesh.generate(3)
        # name the surfaces by the analytic surface their mesh nodes lie on (the OCC bounding boxes of the
        # dilated spheres are those of their control points, too loose to tell them apart)
        groups = {name: [] for name in BOUNDARIES}
        for _, tag in gmsh.model.getEntities(2):
            _, x, _ = gmsh.model.mesh.getNodes(2, tag, includeBoundary=True)
            x = np.asarray(x, dtype=float).reshape(-1, 3)
            rho2, z = x[:, 0] ** 2 + x[:, 1] ** 2, x[:, 2]
            residual = [np.abs(rho2 / a0 ** 2 + z ** 2 / b0 ** 2 - 1.0).max() * b0,
                        np.abs(rho2 / a1 ** 2 + z ** 2 / b1 ** 2 - 1.0).max() * b1,
                        np.abs(z - self.base_z).max()]
            groups[BOUNDARIES[int(np.argmin(residual))]].append(tag)
        for k, name in enumerate(BOUNDARIES):
            if not groups[name]:
                self._fail(f"the meshed shell has no {name} surface")
            gmsh.model.addPhysicalGroup(2, groups[name], k + 1)
            gmsh.model.setPhysicalName(2, k + 1, name)
        gmsh.model.addPhysicalGroup(3, [tag for _, tag in gmsh.model.getEntities(3)], 1)
        gmsh.model.setPhysicalName(3, 1, REGION)

    # ------------------------------------------------------------------ the analytic shell
    @property
    def analytic_volume(self):
        """Volume of the exact truncated shell (mm^3); :attr:`measure` is the mesh's."""
        return shell_volume(self.endo_axes, self.epi_axes, self.base_z)

    def _axes(self, t):
        (a0, b0), (a1, b1) = self.endo_axes, self.epi_axes
        return a0 + t * (a1 - a0), b0 + t * (b1 - b0)

    def transmural_coordinate(self, points):
        """t (n_points,) with the point on the ellipsoid of semi-axes a(t) = a_endo + t (a_epi - a_endo),
        b(t) likewise: 0 on the endocardium, 1 on the epicardium, < 0 in the cavity, > 1 outside.
        F(t) = rho^2 / a(t)^2 + z^2 / b(t)^2 - 1 decreases in t, so its root is found by bisection (64
        halvings of a bracket: to the last bits of t), vectorised over the points."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        rho2, z2 = p[:, 0] ** 2 + p[:, 1] ** 2, p[:, 2] ** 2
        (a0, b0), (a1, b1) = self.endo_axes, self.epi_axes
        t_min = max(-a0 / (a1 - a0), -b0 / (b1 - b0))          # where a semi-axis reaches zero

        def F(t):
            a, b = self._axes(t)
            return rho2 / (a * a) + z2 / (b * b) - 1.0
        lo = np.full(len(p), 0.999 * t_min)
        hi = np.ones(len(p))
        for _ in range(64):                                    # widen the bracket for points beyond the epicardium
            out = F(hi) > 0
            if not out.any():
                break
            lo[out], hi[out] = hi[out], 2.0 * hi[out] + 1.0
        for _ in range(64):
            mid = 0.5 * (lo + hi)
            right = F(mid) > 0
            lo = np.where(right, mid, lo)
            hi = np.where(right, hi, mid)
        return 0.5 * (lo + hi)

    def cardiac_frame(self, points):
        """The local cardiac frame (n_points, 3, 3), columns circumferential c, longitudinal l, radial r:
        r the outward normal of the t-ellipsoid through the point (the normalised gradient of t, which is
        parallel to (x / a^2, y / a^2, z / b^2)), l the unit tangent of its meridian pointing from the apex
        to the base (+z), c = l x r (the direction of increasing azimuth). On the long axis the meridian
        is taken in the xz plane (azimuth 0)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return self._frame(p, self.transmural_coordinate(p))

    def _frame(self, p, t):
        a, b = self._axes(t)
        rho = np.hypot(p[:, 0], p[:, 1])
        phi = np.arctan2(p[:, 1], p[:, 0])
        e_rho = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], 1)
        e_z = np.array([0.0, 0.0, 1.0])
        n_rho, n_z = rho / (a * a), p[:, 2] / (b * b)           # the normal in the meridian plane
        size = np.hypot(n_rho, n_z)
        centre = size == 0                      # the ellipsoids' centre (in the cavity) has no normal: r = e_z
        size[centre] = 1.0
        n_rho, n_z = n_rho / size, n_z / size
        n_z[centre] = 1.0
        r = n_rho[:, None] * e_rho + n_z[:, None] * e_z
        l = -n_z[:, None] * e_rho + n_rho[:, None] * e_z         # noqa: E741 - the cardiac frame's name
        c = np.cross(l, r)
        return np.stack([c, l, r], axis=2)

    def helix_angle_at(self, points, helix_endo=HELIX_ENDO, helix_epi=HELIX_EPI, t=None):
        """The rule's helix angle (n_points,) in degrees: linear in t, t clipped to [0, 1] (the flat mesh
        facets lie just inside the endocardial ellipsoid's cavity and the epicardial one, t slightly
        beyond [0, 1] at their quadrature points). ``t``: the transmural coordinates, if known."""
        t = self.transmural_coordinate(points) if t is None else t
        return helix_endo + np.clip(t, 0.0, 1.0) * (helix_epi - helix_endo)

    def fiber_directions(self, points, helix_endo=HELIX_ENDO, helix_epi=HELIX_EPI):
        """Unit fibre directions (n_points, 3): f = cos(a) c + sin(a) l, a = :meth:`helix_angle_at`."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        t = self.transmural_coordinate(p)
        frame = self._frame(p, t)
        a = np.deg2rad(self.helix_angle_at(p, helix_endo, helix_epi, t=t))
        return np.cos(a)[:, None] * frame[:, :, 0] + np.sin(a)[:, None] * frame[:, :, 1]

    def fiber_angles(self, points, helix_endo=HELIX_ENDO, helix_epi=HELIX_EPI):
        """The fibre directions as (azimuth, elevation) in degrees (n_points, 2), the angles of
        :func:`meshfree.scene.materials.fiber_rotation`: its first column is :meth:`fiber_directions`."""
        return direction_angles(self.fiber_directions(points, helix_endo, helix_epi))

    def measured_helix_angle(self, points, directions):
        """Helix angle (n_points,) in degrees, in [-90, 90], of fibre directions (n_points, 3) at points:
        the angle from c towards l of the direction's projection on the (c, l) plane (a fibre has no sign)."""
        frame = self.cardiac_frame(points)
        d = np.asarray(directions, dtype=float)
        fc, fl = np.einsum("ni,ni->n", d, frame[:, :, 0]), np.einsum("ni,ni->n", d, frame[:, :, 1])
        flip = fc < 0
        fc, fl = np.where(flip, -fc, fc), np.where(flip, -fl, fl)
        return np.rad2deg(np.arctan2(fl, fc))


class HelixFibres:
    """The helix fibres of an :class:`LVGeometry` as the fibre field of a material: ``field(points, t)`` returns
    (azimuth, elevation) in degrees (n_points, 2) (:meth:`LVGeometry.fiber_angles`; ``t``, the time, is
    ignored). A class rather than a closure, so that a scene that holds it can be pickled."""

    def __init__(self, geometry, helix_endo=HELIX_ENDO, helix_epi=HELIX_EPI):
        self.geometry = geometry
        self.helix_endo, self.helix_epi = float(helix_endo), float(helix_epi)

    def __call__(self, points, t=0.0):
        return self.geometry.fiber_angles(points, self.helix_endo, self.helix_epi)
