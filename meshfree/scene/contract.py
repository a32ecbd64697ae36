"""The scene: a declarative, backend-neutral description of one elasticity problem.

A scene comes from a TOML file (:meth:`Scene.from_toml`) or a Python dict with the same keys
(:meth:`Scene.from_dict`); Python callables are accepted wherever an expression string is. Validation is
strict: unknown keys, missing keys, wrong types and out-of-range values raise :class:`SceneError` naming the
key (dotted path) and the file. Every key, with its type, default and meaning: ``docs/scene_keys.md``
(``mfbench keys``).
"""

import copy
import math
import re
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SceneError
from .expressions import VectorField
from .lv import BASE_Z, DEFAULT_SCALE, ENDO, EPI, HELIX_ENDO, HELIX_EPI, MAX_NODES, HelixFibres, estimated_nodes
from .materials import Material


# The keys of each geometry kind and their types; a key given as (type, default) is optional (a default of
# None is chosen by the geometry: the lv_ellipsoid's mesh size follows its scale).
GEOMETRY_KEYS = {
    "rectangle": {"origin": "vector", "size": "vector"},
    "annulus": {"center": "vector", "inner_radius": "positive", "outer_radius": "positive"},
    "box": {"origin": "vector", "size": "vector"},
    "spherical_shell": {"center": "vector", "inner_radius": "positive", "outer_radius": "positive"},
    "gmsh": {"file": "string"},
    "lv_ellipsoid": {"scale": ("positive", DEFAULT_SCALE), "mesh_size": ("positive", None),
                     "endo": ("vector", list(ENDO)), "epi": ("vector", list(EPI)), "base_z": ("number", BASE_Z)},
}
GEOMETRY_DIM = {"rectangle": 2, "annulus": 2, "box": 3, "spherical_shell": 3, "lv_ellipsoid": 3}
# kinds whose domain is a mesh: the nodes are its vertices, and spacing (optional) describes its edges
MESHED_KINDS = ("gmsh", "lv_ellipsoid")
LOAD_KINDS = ("pressure", "traction", "body_force")
BC_METHODS = ("penalty", "nitsche", "lagrange", "dirichlet")

EFGM_DEFAULTS = {
    "basis": "linear", "weight": "cubic", "support": "circle", "dilation": 2.0,
    "adaptive": True, "min_neighbours": 0, "visibility": False, "interface": "none", "interface_beta": 10.0,
    "condition_limit": 1e10, "max_growth_steps": 12, "growth_factor": 1.2,
}
QUADRATURE_DEFAULTS = {"cells": "paper", "order": "paper", "scheme": "background", "boundary_order": 0,
                       "mesh_cells": True}
FEM_DEFAULTS = {"degree": 1, "mesh": "gmsh"}
OVERRIDE_SHORTCUTS = {
    "spacing": "discretization.spacing", "nodes": "discretization.nodes",
    "jitter": "discretization.jitter", "seed": "discretization.seed",
    "degree": "discretization.fem.degree",
    **{k: f"discretization.efgm.{k}" for k in EFGM_DEFAULTS},
    **{f"quadrature_{k}": f"discretization.efgm.quadrature.{k}" for k in QUADRATURE_DEFAULTS},
}


# Largest elastic modulus a scene takes: far above any material (1e12 Pa is diamond's order) in any unit
# system the studies use, and far enough below the float limit (1.8e308) that stiffness and penalty
# products stay finite (E = 1e308 overflowed K to inf and broke the FEM form compilation).
MAX_MODULUS = 1e100
# Smallest: the mirror image of MAX_MODULUS. E = 1e-300 gave displacements of inf (exit 0), and a modulus
# as small as 5e-324 is a subnormal whose stiffness matrix is numerically zero.
MIN_MODULUS = 1e-100
# Lengths (sizes, radii, spacing) lie in [MIN_LENGTH, MAX_LENGTH]: squared and cubed lengths (areas, volumes,
# moment matrices) stay normal floats. A rectangle of size 1e-300 crashed the node grid.
MIN_LENGTH, MAX_LENGTH = 1e-50, 1e50
# A node grid finer than this many nodes (extent / spacing per direction) is refused before it is built:
# 1e7 nodes is ten times the largest 2D benchmark and needs ~50 GB at the default dilation.
MAX_GRID_NODES = 10_000_000
# The support radius search grows the radius by growth_factor at most this many times (it used to accept
# 1e9 steps, which with growth_factor 1 + 1e-10 never ended).
MAX_GROWTH_STEPS = 100


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class _Reader:
    """Helpers that read one table of the raw scene dict and name offending keys."""

    def __init__(self, source):
        self.source = source

    def fail(self, key, message):
        raise SceneError(message, key=key, source=self.source)

    def table(self, parent, key, path, required=False):
        if key not in parent:
            if required:
                self.fail(path, "missing table")
            return {}
        value = parent[key]
        if not isinstance(value, dict):
            self.fail(path, f"must be a table, got {type(value).__name__}")
        return value

    def array_of_tables(self, parent, key):
        value = parent.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, "must be an array of tables ([[...]])")
        return value

    def no_unknown(self, table, allowed, path):
        for k in table:
            if k not in allowed:
                hint = f"; allowed: {', '.join(sorted(allowed))}" if allowed else ""
                self.fail(f"{path}.{k}" if path else k, f"unknown key{hint}")

    def get(self, table, key, path, kind, required=False, default=None, choices=None):
        full = f"{path}.{key}" if path else key
        if key not in table:
            if required:
                self.fail(full, "missing key")
            return default
        v = table[key]
        if kind == "number" and not _is_number(v):
            self.fail(full, f"must be a finite number, got {v!r}")
        if kind == "positive" and not (_is_number(v) and v > 0):
            self.fail(full, f"must be a positive number, got {v!r}")
        if kind in ("int", "natural") and not (isinstance(v, int) and not isinstance(v, bool)):
            self.fail(full, f"must be an integer, got {v!r}")
        if kind == "natural" and v < 0:
            self.fail(full, f"must be an integer >= 0, got {v!r}")
        if kind == "bool" and not isinstance(v, bool):
            self.fail(full, f"must be true or false, got {v!r}")
        if kind == "string" and not isinstance(v, str):
            self.fail(full, f"must be a string, got {v!r}")
        if kind == "vector" and not (isinstance(v, (list, tuple)) and all(_is_number(x) for x in v)):
            self.fail(full, f"must be a list of numbers, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(full, f"must be one of {', '.join(map(str, choices))}; got {v!r}")
        return v


def apply_overrides(raw, overrides, source=None):
    """A copy of the scene tables ``raw`` with ``overrides`` ({dotted path, '__' path or shortcut: value})
    set; a whole-number part indexes an array of tables (``materials.0.nu`` or ``materials[0].nu``). SceneError when a path
    crosses a value that is not a table or an index that is not in the array."""
    raw = copy.deepcopy(raw)
    for key, value in overrides.items():
        path = OVERRIDE_SHORTCUTS.get(key, re.sub(r"\[(\d+)\]", r".\1", key.replace("__", ".")))
        table = raw
        parts = path.split(".")
        for depth, p in enumerate(parts):
            last = depth == len(parts) - 1
            if isinstance(table, list):             # materials.0.nu: an item of an array of tables
                if not p.isdigit() or int(p) >= len(table):
                    raise SceneError(f"override path: {p!r} is not an index of this array (0..{len(table) - 1})",
                                     key=path, source=source)
                p = int(p)
            elif not isinstance(table, dict):
                raise SceneError("override path crosses a value that is not a table", key=path, source=source)
            if last:
                table[p] = value
            else:
                table = table.setdefault(p, {}) if isinstance(table, dict) else table[p]
    return raw


class Scene:
    """A validated scene. Attributes: ``name, dim, plane, geometry, regions, materials, loads,
    constraints, dynamics, discretization`` (normalised dicts) plus ``raw`` (the input dict) and
    ``source`` (file path or None).

    ``materials`` maps region name -> :class:`meshfree.scene.materials.Material`; ``regions`` is a list of
    ``{"name", "box"}`` in priority order (a point belongs to the first region whose box contains it,
    else to the implicit region ``all``).
    """

    READER = _Reader            # reads and checks each key (meshfree.scene.reference records what it reads)

    def __init__(self, raw, source=None):
        self.raw = raw
        self.source = str(source) if source is not None else None
        self._parse(raw)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_toml(cls, path):
        """The scene of a TOML file (:meth:`read_toml`, then checked)."""
        return cls(cls.read_toml(path), source=Path(path))

    @staticmethod
    def read_toml(path):
        """The tables of a TOML scene file, unchecked; SceneError naming the file if it cannot be read."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise SceneError(f"cannot read scene file: {exc.strerror}", source=str(path)) from None
        except UnicodeDecodeError as exc:
            raise SceneError(f"not a UTF-8 text file (byte {exc.start}): a scene is TOML text",
                             source=str(path)) from None
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SceneError(f"invalid TOML: {exc}", source=str(path)) from None
        except RecursionError:            # tomllib recurses once per nested array or inline table
            raise SceneError("invalid TOML: arrays or tables nested too deeply", source=str(path)) from None

    @classmethod
    def from_dict(cls, d, source=None):
        if not isinstance(d, dict):
            raise SceneError(f"a scene must be a dict, got {type(d).__name__}", source=source)
        return cls(copy.deepcopy(d), source=source)

    def check_static(self):
        """SceneError (key constraints) for a scene without constraints: a static solve needs them to fix
        the rigid-body motions (K is singular without; the solve used to fail as 'ill-conditioned')."""
        if not self.constraints:
            raise SceneError("a static solve needs [[constraints]] that fix the rigid-body motions; this scene "
                             "has none", key="constraints", source=self.source)

    def with_overrides(self, **overrides):
        """A new scene with keys replaced. Keys are dotted paths ('discretization.efgm.dilation')
        given with '__' for '.', or shortcuts (spacing, dilation, basis, degree, quadrature_order...)."""
        if not overrides:
            return self
        return Scene(apply_overrides(self.raw, overrides, self.source), source=self.source)

    # ------------------------------------------------------------------ parsing
    def _parse(self, raw):
        rd = self.READER(self.source)
        top_keys = {"name", "description", "dim", "plane", "constants", "geometry", "regions", "materials",
                    "loads", "constraints", "dynamics", "discretization", "solver", "exact"}
        rd.no_unknown(raw, top_keys, "")
        self.name = rd.get(raw, "name", "", "string", required=True)
        self.description = rd.get(raw, "description", "", "string", default="")
        self.dim = rd.get(raw, "dim", "", "int", required=True, choices=(2, 3))
        if self.dim == 3 and "plane" in raw:
            rd.fail("plane", "only meaningful for dim = 2")
        self.plane = rd.get(raw, "plane", "", "string", default="strain", choices=("strain", "stress"))
        consts = rd.table(raw, "constants", "constants")
        for k, v in consts.items():
            if not _is_number(v) or not k.isidentifier():
                rd.fail(f"constants.{k}", "constants must be finite numbers with identifier names")
        self.constants = dict(consts)
        self._parse_geometry(rd, raw)
        self._parse_regions(rd, raw)
        self._parse_materials(rd, raw)
        self._parse_loads(rd, raw)
        self._parse_constraints(rd, raw)
        self._parse_dynamics(rd, raw)
        self._parse_discretization(rd, raw)
        exact = rd.table(raw, "exact", "exact")
        rd.no_unknown(exact, {"displacement"}, "exact")
        self.exact = None                   # the exact displacement, when the scene knows it (mfbench compare)
        if "displacement" in exact:
            self.exact = VectorField(exact["displacement"], self.dim, self.constants, key="exact.displacement",
                                     source=self.source)
        solver = rd.table(raw, "solver", "solver")
        rd.no_unknown(solver, {"method", "tolerance", "zero_energy_ratio"}, "solver")
        self.solver = {"method": rd.get(solver, "method", "solver", "string", default="auto",
                                        choices=("auto", "direct", "cg")),
                       "tolerance": rd.get(solver, "tolerance", "solver", "positive", default=1e-10),
                       # EFGM: the threshold of meshfree.efgm.check_zero_energy (0 turns the check off)
                       "zero_energy_ratio": rd.get(solver, "zero_energy_ratio", "solver", "number", default=1e-9)}
        if self.solver["zero_energy_ratio"] < 0:
            rd.fail("solver.zero_energy_ratio", "must be >= 0 (0 turns the check off)")

    def _parse_geometry(self, rd, raw):
        g = rd.table(raw, "geometry", "geometry", required=True)
        kind = rd.get(g, "kind", "geometry", "string", required=True, choices=tuple(GEOMETRY_KEYS))
        spec = GEOMETRY_KEYS[kind]
        rd.no_unknown(g, set(spec) | {"kind"}, "geometry")
        geo = {"kind": kind}
        for key, typ in spec.items():
            typ, default, required = (*typ, False) if isinstance(typ, tuple) else (typ, None, True)
            geo[key] = rd.get(g, key, "geometry", typ, required=required, default=copy.deepcopy(default))
        if kind in GEOMETRY_DIM and GEOMETRY_DIM[kind] != self.dim:
            rd.fail("geometry.kind", f"{kind} is a {GEOMETRY_DIM[kind]}D geometry but dim = {self.dim}")
        for key in ("origin", "size", "center"):
            if key in geo and len(geo[key]) != self.dim:
                rd.fail(f"geometry.{key}", f"must have {self.dim} components")
        if "size" in geo and min(geo["size"]) <= 0:
            rd.fail("geometry.size", "all sizes must be positive")
        for key in ("size", "inner_radius", "outer_radius"):
            for v in np.atleast_1d(geo.get(key, [])):
                self._check_length(rd, f"geometry.{key}", float(v))
        for key in ("origin", "center"):
            if key in geo and max(abs(float(v)) for v in geo[key]) > MAX_LENGTH:
                rd.fail(f"geometry.{key}", f"coordinates must be at most {MAX_LENGTH:g} in magnitude")
        if "inner_radius" in geo and geo["inner_radius"] >= geo["outer_radius"]:
            rd.fail("geometry.inner_radius", "must be smaller than outer_radius")
        if kind == "gmsh":
            path = Path(geo["file"])
            if not path.is_absolute() and self.source:
                path = Path(self.source).parent / path
            if not path.exists():
                rd.fail("geometry.file", f"file not found: {path}")
            if path.suffix not in (".geo", ".msh"):
                rd.fail("geometry.file", "must be a .geo or .msh file")
            geo["path"] = str(path)
        if kind == "lv_ellipsoid":
            self._check_lv(rd, geo)
        self.geometry = geo
        from .geometry import build_geometry  # deferred: geometry imports gmsh only when needed
        self.domain = build_geometry(geo, self.dim, source=self.source)

    def _check_lv(self, rd, geo):
        for key in ("endo", "epi"):
            if len(geo[key]) != 2 or min(geo[key]) <= 0:
                rd.fail(f"geometry.{key}", "must be two positive semi-axes [short, long] (mm, before scale)")
            for v in geo[key]:
                self._check_length(rd, f"geometry.{key}", v * geo["scale"])
        (a0, b0), (a1, b1) = geo["endo"], geo["epi"]
        if not (a1 > a0 and b1 > b0):
            rd.fail("geometry.epi", f"both semi-axes must exceed the endocardium's {geo['endo']}, got {geo['epi']}")
        if not -b0 < geo["base_z"] < b0:
            rd.fail("geometry.base_z", f"the base plane must cut the cavity: -{b0:g} < base_z < {b0:g} (mm, before "
                    f"scale), got {geo['base_z']!r}")
        s = geo["scale"]
        endo, epi, base = (a0 * s, b0 * s), (a1 * s, b1 * s), geo["base_z"] * s
        h = geo["mesh_size"]
        if h is not None:
            if h > epi[1]:
                rd.fail("geometry.mesh_size", f"{h!r} is longer than the ventricle ({epi[1]:g} mm)")
            n = estimated_nodes(endo, epi, base, h)
            if n > MAX_NODES:
                rd.fail("geometry.mesh_size", f"{h!r} gives about {n:.3g} mesh vertices (more than {MAX_NODES:.0e}); "
                        "raise it")

    def _parse_regions(self, rd, raw):
        self.regions = []
        names = set()
        for i, r in enumerate(rd.array_of_tables(raw, "regions")):
            path = f"regions[{i}]"
            rd.no_unknown(r, {"name", "box"}, path)
            name = rd.get(r, "name", path, "string", required=True)
            if name in names or name == "all":
                rd.fail(f"{path}.name", f"duplicate or reserved region name {name!r}")
            names.add(name)
            box = r.get("box")
            if box is None:
                if self.geometry["kind"] in MESHED_KINDS:
                    if name in self.domain.region_names:
                        self.regions.append({"name": name, "box": None})
                        continue
                    known = ", ".join(map(repr, self.domain.region_names)) or "none"
                    kind = self.geometry["kind"]
                    where = (f"physical group {name!r} of dimension {self.dim} in the gmsh file" if kind == "gmsh"
                             else f"region {name!r} in the {kind}")
                    rd.fail(f"{path}.name", f"no {where} (known: {known}); or give the region a box")
                rd.fail(f"{path}.box", "missing key")
            ok = (isinstance(box, list) and len(box) == self.dim
                  and all(isinstance(b, list) and len(b) == 2 and all(_is_number(x) for x in b) and b[0] < b[1]
                          for b in box))
            if not ok:
                rd.fail(f"{path}.box", f"must be {self.dim} pairs [min, max] with min < max")
            self.regions.append({"name": name, "box": np.array(box, dtype=float)})
        # a region must cover part of the domain
        probe = self.domain.sample_points(4000)
        labels = self.region_index(probe)
        for k, r in enumerate(self.regions):
            if not np.any(labels == k):
                rd.fail(f"regions[{k}].box", f"region {r['name']!r} covers no part of the domain")
        self._covers_all = bool(np.any(labels == len(self.regions)))

    @property
    def region_names(self):
        return [r["name"] for r in self.regions] + ["all"]

    def region_index(self, points):
        """Region index of each point (n_points,): position in ``region_names`` (last = 'all')."""
        points = np.asarray(points, dtype=float)
        labels = np.full(len(points), len(self.regions), dtype=np.int64)
        for k in reversed(range(len(self.regions))):
            r = self.regions[k]
            if r["box"] is None:
                inside = self.domain.in_region(points, r["name"])
            else:
                b = r["box"]
                tol = 1e-12 * (1 + np.abs(b).max())
                inside = np.all((points >= b[:, 0] - tol) & (points <= b[:, 1] + tol), axis=1)
            labels[inside] = k
        return labels

    def _parse_materials(self, rd, raw):
        mats = rd.array_of_tables(raw, "materials")
        if not mats:
            rd.fail("materials", "missing: at least one [[materials]] table is required")
        self.materials = {}
        for i, m in enumerate(mats):
            path = f"materials[{i}]"
            region = rd.get(m, "region", path, "string", default="all")
            if region not in self.region_names:
                rd.fail(f"{path}.region", f"unknown region {region!r}; known: {', '.join(self.region_names)}")
            if region in self.materials:
                rd.fail(f"{path}.region", f"region {region!r} has two materials")
            model = rd.get(m, "model", path, "string", required=True,
                           choices=("isotropic", "transversely_isotropic"))
            spec = {"model": model, "region": region}
            if model == "isotropic":
                rd.no_unknown(m, {"region", "model", "E", "nu", "density"}, path)
                spec["E"] = rd.get(m, "E", path, "number", required=True)
                self._check_modulus(rd, f"{path}.E", spec["E"])
            else:
                allowed = {"region", "model", "E_fiber", "E_cross", "nu", "density", "shear_modulus"}
                allowed |= {"fiber_angle"} if self.dim == 2 else {"fiber", "helix_endo", "helix_epi"}
                rd.no_unknown(m, allowed, path)
                for key in ("E_fiber", "E_cross"):
                    spec[key] = rd.get(m, key, path, "number", required=True)
                    self._check_modulus(rd, f"{path}.{key}", spec[key])
                g = rd.get(m, "shear_modulus", path, "positive")
                if g is not None:
                    self._check_modulus(rd, f"{path}.shear_modulus", g)
                    spec["shear_modulus"] = g
                key = "fiber_angle" if self.dim == 2 else "fiber"
                if key not in m:
                    rd.fail(f"{path}.{key}", "missing key (fibre orientation in degrees)")
                value = m[key]
                ncomp = 1 if self.dim == 2 else 2
                if self.dim == 3 and isinstance(value, str) and value == "helix":
                    spec["_fiber_field"] = self._helix_field(rd, m, path)
                else:
                    for k in ("helix_endo", "helix_epi"):
                        if k in m:
                            rd.fail(f"{path}.{k}", "only with fiber = 'helix'")
                    spec["_fiber_field"] = VectorField(value, ncomp, self.constants, key=f"{path}.{key}",
                                                       source=self.source)
            spec["nu"] = rd.get(m, "nu", path, "number", required=True)
            if not -1 < spec["nu"] < 0.5:
                rd.fail(f"{path}.nu", f"Poisson's ratio must lie in (-1, 0.5), got {spec['nu']}")
            dens = rd.get(m, "density", path, "positive")
            if dens is not None:
                spec["density"] = dens
            mat = Material(spec, self.dim, self.plane)
            if mat.is_anisotropic:
                c = mat.stiffness(self.domain.sample_points(50))
                if np.min(np.linalg.eigvalsh(c)) <= 0:
                    rd.fail(f"{path}", "material matrix is not positive definite for these moduli")
            self.materials[region] = mat
        for k, name in enumerate(self.region_names):
            covered = k < len(self.regions) or self._covers_all
            if covered and name not in self.materials:
                rd.fail("materials", f"region {name!r} has no material")

    def _helix_field(self, rd, m, path):
        """The rule-based helix fibres of an lv_ellipsoid (:meth:`meshfree.scene.lv.LVGeometry.fiber_angles`)
        as a field of (azimuth, elevation) in degrees."""
        if self.geometry["kind"] != "lv_ellipsoid":
            rd.fail(f"{path}.fiber", f"'helix' follows the wall of geometry kind lv_ellipsoid, not "
                    f"{self.geometry['kind']}; give [azimuth, elevation] expressions")
        angles = []
        for k, default in (("helix_endo", HELIX_ENDO), ("helix_epi", HELIX_EPI)):
            a = rd.get(m, k, path, "number", default=default)
            if not -90 <= a <= 90:
                rd.fail(f"{path}.{k}", f"a helix angle lies in [-90, 90] degrees, got {a!r}")
            angles.append(float(a))
        return VectorField(HelixFibres(self.domain, *angles), 2, key=f"{path}.fiber", source=self.source)

    # A gmsh file sets its own mesh size; the scene's spacing only scales the EFGM supports and the penalty and
    # Nitsche parameters (alpha, beta ~ E / h), so it must describe that mesh: within this factor of the
    # median edge length of its cells (default: the median itself).
    GMSH_SPACING_FACTOR = 2.0

    def _gmsh_spacing(self, rd, spacing):
        dom = self.domain
        x = np.asarray(dom.vertices)[np.asarray(dom.cells)]
        k = x.shape[1]
        edges = [np.linalg.norm(x[:, i] - x[:, j], axis=1) for i in range(k) for j in range(i + 1, k)]
        median = float(np.median(np.concatenate(edges)))
        if spacing is None:
            return median
        f = self.GMSH_SPACING_FACTOR
        if not median / f <= spacing <= median * f:
            if self.geometry["kind"] == "lv_ellipsoid":
                mesh, sets = "the lv_ellipsoid", "geometry.mesh_size sets its mesh size (refine it there)"
            else:
                mesh, sets = self.geometry["file"], "a gmsh file sets its own mesh size (refine it there)"
            rd.fail("discretization.spacing", f"{spacing:g} does not describe the mesh of {mesh}, whose "
                    f"median edge length is {median:.4g}: {sets}, and "
                    f"spacing only scales the EFGM supports and the penalty / Nitsche parameters; give a value within "
                    f"a factor {f:g} of {median:.4g}, or leave spacing out")
        return spacing

    @staticmethod
    def _check_modulus(rd, key, value):
        if not MIN_MODULUS <= value <= MAX_MODULUS:
            rd.fail(key, f"must lie in [{MIN_MODULUS:g}, {MAX_MODULUS:g}], got {value!r}")

    @staticmethod
    def _check_length(rd, key, value, what="length"):
        if not MIN_LENGTH <= abs(value) <= MAX_LENGTH:
            rd.fail(key, f"{what} must lie in [{MIN_LENGTH:g}, {MAX_LENGTH:g}] in magnitude, got {value!r}")

    def _boundary(self, rd, table, path):
        b = rd.get(table, "boundary", path, "string", required=True)
        if b not in self.domain.boundary_names:
            rd.fail(f"{path}.boundary", f"unknown boundary {b!r}; known: {', '.join(self.domain.boundary_names)}")
        return b

    def _parse_loads(self, rd, raw):
        self.loads = []
        for i, ld in enumerate(rd.array_of_tables(raw, "loads")):
            path = f"loads[{i}]"
            kind = rd.get(ld, "kind", path, "string", required=True, choices=LOAD_KINDS)
            allowed = {"kind", "value", "boundary"} if kind != "body_force" else {"kind", "value", "region"}
            rd.no_unknown(ld, allowed, path)
            if "value" not in ld:
                rd.fail(f"{path}.value", "missing key")
            item = {"kind": kind}
            if kind == "body_force":
                region = rd.get(ld, "region", path, "string", default=None)
                if region is not None and region not in self.region_names:
                    rd.fail(f"{path}.region", f"unknown region {region!r}")
                item["region"] = region
            else:
                item["boundary"] = self._boundary(rd, ld, path)
            ncomp = 1 if kind == "pressure" else self.dim
            item["field"] = VectorField(ld["value"], ncomp, self.constants, key=f"{path}.value", source=self.source)
            self.loads.append(item)

    def _parse_constraints(self, rd, raw):
        self.constraints = []
        for i, c in enumerate(rd.array_of_tables(raw, "constraints")):
            path = f"constraints[{i}]"
            rd.no_unknown(c, {"boundary", "value", "components", "method", "alpha", "alpha_factor", "beta"}, path)
            item = {"boundary": self._boundary(rd, c, path)}
            comps = c.get("components", list(range(self.dim)))
            if (not isinstance(comps, list) or not comps or len(set(comps)) != len(comps)
                    or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k < self.dim for k in comps)):
                rd.fail(f"{path}.components", f"must be a non-empty list of distinct indices in 0..{self.dim - 1}")
            item["components"] = sorted(comps)
            value = c.get("value", 0.0)
            field = VectorField(value, self.dim, self.constants, key=f"{path}.value", source=self.source) \
                if not (isinstance(value, list) and len(value) == len(comps) and len(comps) < self.dim) \
                else None
            if field is None:  # value given only for the constrained components
                full = [0.0] * self.dim
                for k, v in zip(item["components"], value):
                    full[k] = v
                field = VectorField(full, self.dim, self.constants, key=f"{path}.value", source=self.source)
            item["field"] = field
            # None = the backend's natural method: penalty for EFGM (the paper), strong Dirichlet for FEM
            item["method"] = rd.get(c, "method", path, "string", default=None, choices=BC_METHODS)
            if "alpha" in c and "alpha_factor" in c:
                rd.fail(f"{path}.alpha", "give alpha or alpha_factor, not both")
            item["alpha"] = rd.get(c, "alpha", path, "positive")
            item["alpha_factor"] = rd.get(c, "alpha_factor", path, "positive")
            item["beta"] = rd.get(c, "beta", path, "positive", default=None)
            if item["method"] not in (None, "penalty") and (item["alpha"] is not None or item["alpha_factor"] is not None):
                rd.fail(f"{path}.alpha", f"alpha only applies to method = 'penalty', not {item['method']!r}")
            if item["method"] != "nitsche" and item["beta"] is not None:
                rd.fail(f"{path}.beta", "beta only applies to method = 'nitsche'")
            if item["method"] in (None, "penalty") and item["alpha"] is None and item["alpha_factor"] is None:
                item["alpha_factor"] = 1e3
            if item["method"] == "nitsche" and item["beta"] is None:
                item["beta"] = 100.0
            self.constraints.append(item)

    def _parse_dynamics(self, rd, raw):
        d = rd.table(raw, "dynamics", "dynamics")
        if not d:
            self.dynamics = None
            return
        rd.no_unknown(d, {"rayleigh", "dt", "density"}, "dynamics")
        ray = d.get("rayleigh", [0.0, 0.0])
        if not (isinstance(ray, list) and len(ray) == 2 and all(_is_number(v) and v >= 0 for v in ray)):
            rd.fail("dynamics.rayleigh", "must be [lambda1, lambda2] with non-negative numbers")
        density = rd.get(d, "density", "dynamics", "positive")
        for name, mat in self.materials.items():
            if mat.density is None and density is None:
                rd.fail("dynamics", f"material of region {name!r} has no density and no dynamics.density default")
        self.dynamics = {"rayleigh": [float(v) for v in ray], "dt": rd.get(d, "dt", "dynamics", "positive"),
                         "density": density}

    def _parse_discretization(self, rd, raw):
        d = rd.table(raw, "discretization", "discretization", required=True)
        rd.no_unknown(d, {"spacing", "nodes", "jitter", "seed", "efgm", "fem"}, "discretization")
        meshed = self.geometry["kind"] in MESHED_KINDS
        spacing = rd.get(d, "spacing", "discretization", "number", required=not meshed)
        if meshed:
            spacing = self._gmsh_spacing(rd, spacing)
        if spacing <= 0:
            rd.fail("discretization.spacing", f"must be > 0, got {spacing}")
        self._check_length(rd, "discretization.spacing", spacing, "the spacing")
        lo, hi = self.domain.bbox
        estimate = float(np.prod(np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 0.0) / spacing + 1.0))
        if not meshed and isinstance(d.get("nodes", "grid"), str) and estimate > MAX_GRID_NODES:
            rd.fail("discretization.spacing", f"{spacing!r} gives about {estimate:.3g} grid nodes (more than "
                    f"{MAX_GRID_NODES:.0e}): far more than this machine can solve; raise the spacing")
        nodes = d.get("nodes", "grid")
        if isinstance(nodes, str):
            if nodes not in ("grid", "jittered"):
                rd.fail("discretization.nodes", "must be 'grid', 'jittered' or a list of node coordinates")
        else:
            try:
                arr = np.asarray(nodes, dtype=float) if isinstance(nodes, (list, np.ndarray)) else None
            except (TypeError, ValueError):              # ragged lists, strings
                arr = None
            if arr is None or arr.ndim != 2 or arr.shape[1] != self.dim or len(arr) < self.dim + 1 \
                    or not np.all(np.isfinite(arr)):
                rd.fail("discretization.nodes", f"must be a list of at least {self.dim + 1} "
                        f"[{'x, y' if self.dim == 2 else 'x, y, z'}] points of finite numbers")
            extent = float(np.ptp(arr, axis=0).max())
            pairs = cKDTree(arr).query_pairs(max(extent, 1e-300) * 1e-9, output_type="ndarray")
            if len(pairs):
                i, j = sorted(int(k) for k in pairs[np.lexsort(pairs.T[::-1])[0]])
                rd.fail(f"discretization.nodes[{j}]", f"coincides with node {i} (closer than 1e-9 of the node set's "
                        f"extent; {len(pairs)} such pairs): coincident nodes make the MLS moment matrices singular")
            nodes = arr
        jitter = rd.get(d, "jitter", "discretization", "number", default=0.0)
        if not 0 <= jitter < 0.5:
            rd.fail("discretization.jitter", "must be in [0, 0.5) (fraction of spacing)")
        seed = rd.get(d, "seed", "discretization", "natural", default=0)
        e = rd.table(d, "efgm", "discretization.efgm")
        rd.no_unknown(e, set(EFGM_DEFAULTS) | {"quadrature"}, "discretization.efgm")
        ep = "discretization.efgm"
        efgm = dict(EFGM_DEFAULTS)
        efgm["basis"] = rd.get(e, "basis", ep, "string", default="linear", choices=("linear", "quadratic"))
        efgm["weight"] = rd.get(e, "weight", ep, "string", default="cubic", choices=("cubic", "quartic"))
        efgm["support"] = rd.get(e, "support", ep, "string", default="circle", choices=("circle", "rectangle"))
        efgm["dilation"] = rd.get(e, "dilation", ep, "positive", default=EFGM_DEFAULTS["dilation"])
        efgm["adaptive"] = rd.get(e, "adaptive", ep, "bool", default=True)
        efgm["visibility"] = rd.get(e, "visibility", ep, "bool", default=False)
        efgm["interface"] = rd.get(e, "interface", ep, "string", default="none", choices=("none", "nitsche"))
        efgm["interface_beta"] = rd.get(e, "interface_beta", ep, "positive", default=EFGM_DEFAULTS["interface_beta"])
        if efgm["interface"] != "none":
            self._check_interfaces(rd, efgm)
        efgm["min_neighbours"] = rd.get(e, "min_neighbours", ep, "natural", default=0)
        efgm["condition_limit"] = rd.get(e, "condition_limit", ep, "positive", default=1e10)
        efgm["max_growth_steps"] = rd.get(e, "max_growth_steps", ep, "natural", default=12)
        if efgm["max_growth_steps"] > MAX_GROWTH_STEPS:
            rd.fail(f"{ep}.max_growth_steps", f"must be at most {MAX_GROWTH_STEPS}, got {efgm['max_growth_steps']}")
        efgm["growth_factor"] = rd.get(e, "growth_factor", ep, "positive", default=1.2)
        if efgm["growth_factor"] <= 1:
            rd.fail(f"{ep}.growth_factor", "must be > 1")
        q = rd.table(e, "quadrature", f"{ep}.quadrature")
        qp = f"{ep}.quadrature"
        rd.no_unknown(q, set(QUADRATURE_DEFAULTS), qp)
        quad = dict(QUADRATURE_DEFAULTS)
        cells = q.get("cells", "paper")
        if not (cells in ("paper", "paper_literal") or (isinstance(cells, int) and not isinstance(cells, bool) and cells > 0)
                or (isinstance(cells, list) and len(cells) == self.dim
                    and all(isinstance(c, int) and c > 0 for c in cells))):
            rd.fail(f"{qp}.cells", "must be 'paper', a positive integer or one per dimension")
        quad["cells"] = cells
        order = q.get("order", "paper")
        if not (order == "paper" or (isinstance(order, int) and not isinstance(order, bool) and 1 <= order <= 20)):
            rd.fail(f"{qp}.order", "must be 'paper' or an integer 1..20 (Gauss points per direction)")
        quad["order"] = order
        quad["scheme"] = rd.get(q, "scheme", qp, "string", default="background", choices=("background", "conforming"))
        quad["boundary_order"] = rd.get(q, "boundary_order", qp, "natural", default=0)
        quad["mesh_cells"] = rd.get(q, "mesh_cells", qp, "bool", default=True)
        efgm["quadrature"] = quad
        f = rd.table(d, "fem", "discretization.fem")
        rd.no_unknown(f, set(FEM_DEFAULTS), "discretization.fem")
        fem = {"degree": rd.get(f, "degree", "discretization.fem", "int", default=1, choices=(1, 2)),
               "mesh": rd.get(f, "mesh", "discretization.fem", "string", default="gmsh", choices=("gmsh", "nodes"))}
        self.discretization = {"spacing": float(spacing), "nodes": nodes, "jitter": float(jitter), "seed": seed,
                               "efgm": efgm, "fem": fem}

    def _check_interfaces(self, rd, efgm):
        key = "discretization.efgm.interface"
        if not efgm["visibility"]:
            rd.fail(key, "needs visibility = true: without it both sides of a material interface share one "
                         "approximation, which has no jump to couple")
        if not hasattr(self.domain, "interface_quadrature") and self.geometry["kind"] not in ("rectangle", "box"):
            rd.fail(key, "needs a gmsh geometry (the interfaces are then the mesh facets between cells of two "
                         "regions) or a rectangle / box with box regions")
        if len(self.materials) < 2:
            rd.fail(key, "needs at least two regions with their own materials")

    # ------------------------------------------------------------------ queries
    @property
    def is_dynamic(self):
        return self.dynamics is not None

    @property
    def is_anisotropic(self):
        return any(m.is_anisotropic for m in self.materials.values())

    @property
    def E_max(self):
        return max(m.E_max for m in self.materials.values())

    def node_positions(self):
        """Node set of the scene (n_nodes, dim): explicit list, geometry grid, or jittered grid."""
        d = self.discretization
        if isinstance(d["nodes"], np.ndarray):
            return d["nodes"].copy()
        nodes = self.domain.grid_nodes(d["spacing"])
        if d["nodes"] == "jittered" or d["jitter"] > 0:
            nodes = self.domain.jitter_nodes(nodes, d["spacing"], d["jitter"] or 0.25, d["seed"])
        return nodes

    def density_at(self, points, labels=None):
        """Mass density at points (n_points,); ``labels`` their region indices if known (default
        :meth:`region_index`)."""
        labels = self.region_index(points) if labels is None else np.asarray(labels)
        rho = np.empty(len(points))
        for k, name in enumerate(self.region_names):
            mask = labels == k
            if np.any(mask):
                m = self.materials[name]
                rho[mask] = m.density if m.density is not None else self.dynamics["density"]
        return rho

    def __repr__(self):
        return (f"<Scene {self.name!r}: {self.dim}D {self.geometry['kind']}, {len(self.materials)} material(s), "
                f"{len(self.loads)} load(s), {len(self.constraints)} constraint(s), spacing "
                f"{self.discretization['spacing']:g}>")

    def summary(self):
        """JSON-friendly description of the scene parameters (for provenance)."""
        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items() if not k.startswith("_")}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            if isinstance(v, np.ndarray):
                return v.tolist() if v.size <= 64 else f"<array {v.shape}>"
            if callable(v):
                return f"<callable {getattr(v, '__name__', type(v).__name__)}>"
            return v
        return clean(self.raw)
