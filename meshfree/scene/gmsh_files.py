"""Geometry kind ``gmsh``: a domain given by a gmsh ``.geo`` or ``.msh`` file.

:class:`GmshGeometry` reads the file with the gmsh Python API (``.geo`` files are parsed and meshed,
with the mesh sizes written in the file, in a child Python process that hands over a binary ``.msh``
file, see :func:`open_gmsh_file`; ``.msh`` files are read as they are), always with one thread so
that the mesh is bit-reproducible, and offers what the analytic geometries of :mod:`meshfree.scene.geometry`
offer:

* ``boundary_names``: the physical groups of dimension ``dim - 1``, by name (an unnamed group is
  called by its tag, e.g. ``"3"``); at least one is required;
* ``region_names``: the physical groups of dimension ``dim`` (optional);
* ``bbox``, ``measure``, ``contains(points)``, ``on_boundary(points, name)``, ``in_region(points, name)``;
* ``grid_nodes(h)`` returns the mesh vertices and ignores ``h`` (the node density is the mesh's);
* ``boundary_quadrature(name, h, order)``: Gauss points on every boundary facet of the group
  (``h`` ignored, one segment per facet, normals pointing out of the adjacent cell);
* ``cell_quadrature(order)`` and ``conforming_quadrature(h, order)``: collapsed Gauss rules
  (:func:`meshfree.scene.quadrature.simplex_rule`) on the mesh simplices.

Only linear simplices (triangles in 2D, tetrahedra in 3D) are accepted. Every problem with the file
(unreadable, no elements, missing boundary groups) raises :class:`SceneError` with key
``geometry.file``.

:func:`gmsh_session` is the one place where gmsh is initialised; the FEM backend uses it too.
"""

import itertools
import math
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import SceneError
from .domain import _Geometry
from .quadrature import gauss_legendre, simplex_rule


_SESSION_DEPTH = 0
_SIMPLEX_TYPES = {2: 2, 3: 4}   # gmsh element type of the linear triangle / tetrahedron
_FACET_TYPES = {2: 1, 3: 2}     # linear line / triangle


def _import_gmsh():
    try:
        import gmsh
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ImportError("the gmsh Python module is required for gmsh geometries and the FEM backend "
                          "(Debian: apt-get install python3-gmsh)") from exc
    return gmsh


@contextmanager
def gmsh_session(model_name="mfbench"):
    """Initialise gmsh (quiet, one thread, no user configuration files), add a fresh model, and
    finalise on exit. Nested sessions reuse the running gmsh and only add/remove their model."""
    global _SESSION_DEPTH
    gmsh = _import_gmsh()
    outer = _SESSION_DEPTH > 0 or (hasattr(gmsh, "isInitialized") and gmsh.isInitialized())
    if not outer:
        try:
            gmsh.initialize([], readConfigFiles=False, interruptible=False)
        except TypeError:  # gmsh < 4.10 has no 'interruptible' and installs no signal handler
            gmsh.initialize([], readConfigFiles=False)
    _SESSION_DEPTH += 1
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        for d in ("1D", "2D", "3D"):
            gmsh.option.setNumber(f"Mesh.MaxNumThreads{d}", 1)
        gmsh.model.add(model_name)
        gmsh.model.setCurrent(model_name)
        yield gmsh
    finally:
        _SESSION_DEPTH -= 1
        if outer:
            try:
                gmsh.model.remove()
            except Exception:  # pragma: no cover
                pass
        else:
            gmsh.finalize()


# A .geo file is parsed and meshed in a child Python process that writes a binary .msh file: gmsh's
# .geo parser (4.8 at least) keeps unconsumed tokens after a syntax error, which would corrupt every
# later parse in this process. Reading .msh files in-process is safe.
_GEO_TO_MSH = r"""
import sys
import gmsh
src, dst, dim = sys.argv[1], sys.argv[2], int(sys.argv[3])
try:
    gmsh.initialize([], readConfigFiles=False, interruptible=False)
except TypeError:
    gmsh.initialize([], readConfigFiles=False)
gmsh.option.setNumber("General.Terminal", 0)
gmsh.option.setNumber("General.NumThreads", 1)
for d in ("1D", "2D", "3D"):
    gmsh.option.setNumber("Mesh.MaxNumThreads" + d, 1)
try:
    gmsh.open(src)
    if not len(gmsh.model.mesh.getElements(dim)[0]):
        gmsh.model.mesh.generate(dim)
    gmsh.option.setNumber("Mesh.SaveAll", 1)
    gmsh.option.setNumber("Mesh.Binary", 1)
    gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
    gmsh.write(dst)
except MemoryError:
    sys.stderr.write("MemoryError")
    sys.exit(2)
except Exception as exc:
    sys.stderr.write(str(exc).strip() or "gmsh error")
    sys.exit(2)
gmsh.finalize()
"""


def _fail_file(path, message, source):
    raise SceneError(f"{message} ({path})", key="geometry.file", source=source)


# A scene is data: loading one must not run anything. A .geo file is a program in gmsh's language, which can
# reach the system and the file system; these commands are refused before gmsh sees the file (a deny list of
# gmsh's commands and option categories that run programs, write, rename or delete files, or talk to other
# processes; everything else in the language only builds geometry and meshes).
GEO_FORBIDDEN = frozenset({
    "System", "SystemCall", "NonBlockingSystemCall", "Shell", "OnelabRun", "OnelabAction",
    "SendToServer", "CreateDir", "DeleteFile", "RenameFile", "Save", "Print", "Sleep", "SetEnv", "Plugin",
    "Solver",
    # options whose value is a file gmsh writes (General.SaveOptions = 1 writes the options file at exit)
    "SaveOptions", "SaveSession", "OptionsFileName", "SessionFileName", "ErrorFileName", "LogFileName",
    "WatchFilePattern",
})
# commands that read another file: allowed only for a literal path inside the scene file's folder
GEO_READERS = {"Include": (".geo",), "Merge": (".geo", ".msh", ".step", ".stp", ".brep", ".iges", ".igs", ".stl"),
               "MergeWithBoundingBox": (".geo", ".msh", ".step", ".stp", ".brep", ".iges", ".igs", ".stl"),
               "ShapeFromFile": (".step", ".stp", ".brep", ".iges", ".igs", ".stl")}
_GEO_TOKENS = re.compile(r'(?P<comment>//[^\n]*|/\*.*?\*/)|(?P<string>"(?:\\.|[^"\\\n])*")|(?P<name>[A-Za-z_]\w*)'
                         r'|(?P<redirect>>>?)|(?P<open>\()|(?P<close>\))|(?P<nl>\n)|(?P<other>.)', re.S)
# the child that meshes a .geo file gets at most this much time and address space (a 'For i In {1:1e15}' loop
# or a mesh size of 1e-5 used to hang the solve); MFBENCH_GMSH_TIMEOUT / MFBENCH_GMSH_MEMORY_MB override them
GMSH_TIMEOUT_S = 600.0
GMSH_MEMORY_MB = 8192


def _geo_tokens(text):
    """(kind, value, line) of a .geo text without comments and white space."""
    line = 1
    for m in _GEO_TOKENS.finditer(text):
        kind, value = m.lastgroup, m.group()
        if kind not in ("comment", "nl") and not (kind == "other" and value.isspace()):
            yield kind, value, line
        line += value.count("\n")


def check_geo_file(path, folder=None, source=None, _seen=None):
    """SceneError (key geometry.file, naming the file and line) if the .geo file at ``path``, or a file it
    includes, uses a command of GEO_FORBIDDEN, writes a Printf to a file, or reads a file (Include, Merge,
    ShapeFromFile) other than a literal path inside ``folder`` (default: the file's own folder); also if a
    gmsh option file (``FILE.opt``, which gmsh reads with FILE) lies beside one of them."""
    path = Path(path).resolve()
    folder = Path(folder).resolve() if folder is not None else path.parent
    seen = set() if _seen is None else _seen
    if path in seen:
        return
    seen.add(path)
    if Path(str(path) + ".opt").exists():
        _fail_file(path, f"a gmsh option file {path.name}.opt lies beside it, which gmsh would run with it; "
                   "remove it", source)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        _fail_file(path, f"cannot read the file: {exc.strerror}", source)
    tokens = list(_geo_tokens(text))
    for i, (kind, value, line) in enumerate(tokens):
        where = f"{path.name}, line {line}"
        if kind != "name":
            continue
        if value in GEO_FORBIDDEN:
            _fail_file(path, f"{where}: gmsh command or option '{value}' can reach the system or the file system; a "
                       "scene file may not run commands", source)
        if value == "Printf":                             # Printf("...", ...) > "file" writes a file
            depth, j = 0, i + 1
            while j < len(tokens):
                depth += {"open": 1, "close": -1}.get(tokens[j][0], 0)
                if depth == 0 and tokens[j][0] == "close":
                    break
                j += 1
            if j + 1 < len(tokens) and tokens[j + 1][0] == "redirect":
                _fail_file(path, f"{where}: Printf to a file; a scene file may not write files", source)
        if value in GEO_READERS:
            nxt = tokens[i + 1] if i + 1 < len(tokens) else None
            after = tokens[i + 2] if i + 2 < len(tokens) else None
            if nxt is None or nxt[0] != "string" or (after is not None and after[0] in ("name", "open")):
                _fail_file(path, f"{where}: {value} needs a literal file name (\"file.geo\")", source)
            target = (path.parent / nxt[1][1:-1]).resolve()
            if folder != target.parent and folder not in target.parents:
                _fail_file(path, f"{where}: {value} of {nxt[1]} reaches outside the scene's folder {folder}", source)
            if target.suffix.lower() not in GEO_READERS[value]:
                _fail_file(path, f"{where}: {value} of {nxt[1]}: only {', '.join(GEO_READERS[value])} files", source)
            if not target.is_file():
                _fail_file(path, f"{where}: {value} of {nxt[1]}: file not found", source)
            if target.suffix.lower() == ".geo":
                check_geo_file(target, folder, source, seen)
            elif Path(str(target) + ".opt").exists():
                _fail_file(target, f"a gmsh option file {target.name}.opt lies beside it; remove it", source)


def _limits():
    timeout = float(os.environ.get("MFBENCH_GMSH_TIMEOUT", GMSH_TIMEOUT_S))
    memory = int(float(os.environ.get("MFBENCH_GMSH_MEMORY_MB", GMSH_MEMORY_MB)))
    return timeout, memory


def _geo_to_msh(src, dst, dim, source=None):
    src = Path(src).resolve()          # the child runs in the file's folder (its includes are relative to it)
    check_geo_file(src, source=source)
    timeout, memory = _limits()

    def limit_memory():                # in the child, before gmsh starts: a failed allocation ends the child
        resource.setrlimit(resource.RLIMIT_AS, (memory << 20, memory << 20))

    try:
        proc = subprocess.run([sys.executable, "-c", _GEO_TO_MSH, str(src), str(dst), str(int(dim))],
                              capture_output=True, text=True, cwd=str(Path(src).parent), timeout=timeout,
                              preexec_fn=limit_memory, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        _fail_file(src, f"gmsh did not finish meshing the file in {timeout:g} s (an endless loop, or a mesh size "
                   "far too small?; MFBENCH_GMSH_TIMEOUT sets the limit)", source)
    if proc.returncode != 0 or not Path(dst).is_file():
        lines = [ln for ln in (proc.stderr or "").strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else "unknown error"
        # gmsh reports an allocation its address-space limit refused as bad_alloc, MemoryError, a signal,
        # or (gmsh 4.13) an exception without a message
        if proc.returncode < 0 or last in ("gmsh error", "unknown error") or \
                any(w in last for w in ("MemoryError", "bad_alloc", "std::bad_alloc")):
            last = (f"the gmsh child ended ({last if lines else f'signal {-proc.returncode}'}); it may have hit its "
                    f"{memory} MB memory limit (MFBENCH_GMSH_MEMORY_MB sets it): a mesh size far too small?")
        _fail_file(src, f"gmsh cannot read or mesh the file: {last[:300]}", source)


def _check_msh(path, source):
    """SceneError unless ``path`` starts like a gmsh mesh file ($MeshFormat): gmsh would parse any other
    text it is given, a .geo program included."""
    try:
        with open(path, "rb") as f:
            head = f.read(64).lstrip()
    except OSError as exc:
        _fail_file(path, f"cannot read the file: {exc.strerror}", source)
    if not head.startswith(b"$MeshFormat"):
        _fail_file(path, "not a gmsh mesh file (it does not start with $MeshFormat)", source)


@contextmanager
def open_gmsh_file(path, dim, source=None):
    """A gmsh session whose current model holds the mesh of a .geo file (checked by :func:`check_geo_file`,
    then meshed in a child process with the sizes of the file, one thread, bounded in time and memory) or of
    a .msh file (checked to be one, and read from a private copy, so that no option file beside it is read),
    with its physical groups."""
    path = Path(path)
    if not path.is_file():
        _fail_file(path, "file not found", source)
    if path.suffix not in (".geo", ".msh"):
        _fail_file(path, "must be a .geo or .msh file", source)
    with tempfile.TemporaryDirectory(prefix="mfbench-gmsh-") as tmp:
        msh = Path(tmp) / (path.stem + ".msh")
        if path.suffix == ".geo":
            _geo_to_msh(path, msh, dim, source)
        else:
            _check_msh(path, source)
            shutil.copyfile(path, msh)
        with gmsh_session("gmsh_file") as gmsh:
            try:
                gmsh.open(str(msh))
            except Exception as exc:
                _fail_file(path, f"gmsh cannot read the file: {exc}", source)
            yield gmsh


def simplex_facets(dim):
    """Local vertex indices of the facets of a simplex, facet i opposite vertex i."""
    return [tuple(j for j in range(dim + 1) if j != i) for i in range(dim + 1)]


def _facet_normals(fv):
    """Unit normals (nf, dim) of facets given by their vertices fv (nf, dim, dim), oriented by the
    vertex order, and their measures (nf,)."""
    if fv.shape[-1] == 2:
        e = fv[:, 1] - fv[:, 0]
        nrm = np.stack([e[:, 1], -e[:, 0]], 1)
        size = np.linalg.norm(nrm, axis=1)
    else:
        nrm = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
        size = 0.5 * np.linalg.norm(nrm, axis=1)
    return nrm / np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)[:, None], size


def _facet_rule(fv, size, order):
    """Gauss points (nf, nq, dim) and weights (nf, nq) on facets with vertices fv and measures size."""
    if fv.shape[-1] == 2:
        t, w = gauss_legendre(order)
        pts = fv[:, None, 0, :] + t[None, :, None] * (fv[:, None, 1, :] - fv[:, None, 0, :])
        return pts, w[None, :] * size[:, None]
    ref, w = simplex_rule(order, 2)
    pts = (fv[:, None, 0, :] + ref[None, :, 0, None] * (fv[:, None, 1, :] - fv[:, None, 0, :])
           + ref[None, :, 1, None] * (fv[:, None, 2, :] - fv[:, None, 0, :]))
    return pts, 2.0 * w[None, :] * size[:, None]


class _SimplexLocator:
    """Point location in a simplex mesh with a uniform bucket grid (vectorised, no Python loop per point)."""

    def __init__(self, vertices, simplices):
        self.v = np.asarray(vertices, dtype=float)
        self.s = np.asarray(simplices, dtype=np.int64)
        d = self.v.shape[1]
        corners = self.v[self.s]                              # (nc, d+1, d)
        lo_c, hi_c = corners.min(1), corners.max(1)
        self.lo = lo_c.min(0)
        ext = np.maximum(hi_c.max(0) - self.lo, 1e-300)
        self.size = (np.prod(ext) / max(len(self.s), 1)) ** (1.0 / d) * 1.5
        self.counts = np.maximum(1, np.ceil(ext / self.size)).astype(np.int64)
        ilo = np.clip(np.floor((lo_c - self.lo) / self.size).astype(np.int64), 0, self.counts - 1)
        ihi = np.clip(np.floor((hi_c - self.lo) / self.size).astype(np.int64), 0, self.counts - 1)
        span = int((ihi - ilo).max()) + 1 if len(self.s) else 1
        buckets, cells = [], []
        for off in itertools.product(range(span), repeat=d):
            idx = ilo + np.array(off)
            ok = np.all(idx <= ihi, axis=1)
            buckets.append(np.ravel_multi_index(idx[ok].T, self.counts))
            cells.append(np.nonzero(ok)[0])
        buckets, cells = np.concatenate(buckets), np.concatenate(cells)
        order = np.argsort(buckets, kind="stable")
        self.bucket_cells = cells[order]
        self.offsets = np.searchsorted(buckets[order], np.arange(np.prod(self.counts) + 1))
        J = (corners[:, 1:, :] - corners[:, :1, :]).transpose(0, 2, 1)   # columns v_i - v_0
        det = np.linalg.det(J)
        good = np.abs(det) > 1e-14 * self.size ** d
        Jinv = np.full_like(J, np.nan)
        Jinv[good] = np.linalg.inv(J[good])
        self.J = J
        self.v0 = corners[:, 0, :]
        self._v0 = [np.ascontiguousarray(self.v0[:, j]) for j in range(d)]            # gather sources
        self._jinv = [[np.ascontiguousarray(Jinv[:, i, j]) for j in range(d)] for i in range(d)]
        self.abs_det = np.abs(det)

    def locate(self, points, tol=1e-10):
        """Index of a simplex containing each point (-1 if none); tol on barycentric coordinates. Of
        several (a point on a shared facet), the first in its bucket's order: round k tests the k-th
        candidate of every point still unplaced."""
        p = np.asarray(points, dtype=float)
        out = np.full(len(p), -1, dtype=np.int64)
        if len(self.s) == 0 or len(p) == 0:
            return out
        idx = np.floor((p - self.lo) / self.size).astype(np.int64)
        inside_grid = np.all((idx >= -1) & (idx <= self.counts), axis=1)
        idx = np.clip(idx, 0, self.counts - 1)
        b = np.ravel_multi_index(idx.T, self.counts)
        start, stop = self.offsets[b], self.offsets[b + 1]
        n_cand = np.where(inside_grid, stop - start, 0)
        sel = np.flatnonzero(n_cand > 0)
        for k in range(int(n_cand.max()) if len(n_cand) else 0):
            sel = sel[n_cand[sel] > k]
            if not len(sel):
                break
            c = self.bucket_cells[start[sel] + k]
            hit = self._barycentric_min(p[sel], c) >= -tol
            out[sel[hit]] = c[hit]
            sel = sel[~hit]
        return out

    def _barycentric_min(self, p, c):
        """The smallest barycentric coordinate of each point p in its simplex c, lam_i = sum_j Jinv_ij
        (p_j - v0_j) and 1 - sum_i lam_i, component by component on flat arrays. Location, 2026-12-22: the
        bimaterial disc's 27171 quadrature points in its 3019 triangles 6.6 ms, a 3D ball's 1.5e5 points
        in 37818 tetrahedra 205 ms, where an einsum over the gathered (points, d, d) blocks, reductions
        over the short axis and a mask over all points per round took 18-27 and 429 ms; the same cells."""
        d = [p[:, j] - v0.take(c) for j, v0 in enumerate(self._v0)]
        lam_min = total = None
        for row in self._jinv:
            lam = row[0].take(c) * d[0]
            for j in range(1, len(d)):
                lam = lam + row[j].take(c) * d[j]
            lam_min = lam if lam_min is None else np.minimum(lam_min, lam)
            total = lam if total is None else total + lam
        return np.minimum(lam_min, 1.0 - total)


class GmshGeometry(_Geometry):
    """Domain read from a gmsh ``.geo`` or ``.msh`` file (see the module docstring)."""

    def __init__(self, path, dim, source=None):
        self.path = str(path)
        self.dim = int(dim)
        self.source = source
        self._read()
        self._prepare()

    # ------------------------------------------------------------------ reading
    def _fail(self, message):
        _fail_file(self.path, message, self.source)

    def _read(self):
        with open_gmsh_file(self.path, self.dim, self.source) as gmsh:
            try:
                self._extract(gmsh)
            except SceneError:
                raise
            except Exception as exc:
                self._fail(f"gmsh failed on the file: {exc}")

    def _extract(self, gmsh):
        dim = self.dim
        tags, coords, _ = gmsh.model.mesh.getNodes()
        if not len(tags):
            self._fail("the file has no mesh nodes")
        coords = np.asarray(coords, dtype=float).reshape(-1, 3)
        if dim == 2 and np.any(np.abs(coords[:, 2]) > 1e-12 * (1 + np.abs(coords).max())):
            self._fail("a 2D gmsh geometry must lie in the plane z = 0")
        index = np.full(int(np.max(tags)) + 1, -1, dtype=np.int64)
        index[np.asarray(tags, dtype=np.int64)] = np.arange(len(tags))

        def elements(d, entity=-1):
            etypes, _, enodes = gmsh.model.mesh.getElements(d, entity)
            want = _SIMPLEX_TYPES[dim] if d == dim else _FACET_TYPES[dim]
            out = []
            for t, nodes in zip(etypes, enodes):
                if t != want:
                    name = gmsh.model.mesh.getElementProperties(t)[0]
                    self._fail(f"only linear simplices are supported, found {name!r} elements of dimension {d}")
                out.append(index[np.asarray(nodes, dtype=np.int64)].reshape(-1, d + 1))
            return np.concatenate(out) if out else np.zeros((0, d + 1), dtype=np.int64)

        cells = elements(dim)
        if not len(cells):
            self._fail(f"the file has no {dim}D elements (is dim = {dim} right?)")
        groups_b, groups_r = {}, {}
        for d, target in ((dim - 1, groups_b), (dim, groups_r)):
            for _, ptag in gmsh.model.getPhysicalGroups(d):
                name = gmsh.model.getPhysicalName(d, ptag) or str(ptag)
                ents = gmsh.model.getEntitiesForPhysicalGroup(d, ptag)
                items = [elements(d, int(e)) for e in ents]
                arr = np.concatenate(items) if items else np.zeros((0, d + 1), dtype=np.int64)
                if name in target:
                    arr = np.concatenate([target[name], arr])
                target[name] = arr
        if not groups_b:
            self._fail(f"no physical groups of dimension {dim - 1} (named boundaries) in the file")
        for name, arr in groups_b.items():
            if not len(arr):
                self._fail(f"physical group {name!r} has no mesh elements")
        # compact the vertex numbering to the vertices used by the cells
        used = np.unique(cells)
        remap = np.full(len(coords), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        self.vertices = coords[used, :dim].copy()
        self.cells = remap[cells]
        self.facets = {}
        for name, arr in groups_b.items():
            f = remap[arr]
            if np.any(f < 0):
                self._fail(f"boundary group {name!r} has nodes that belong to no {dim}D element")
            self.facets[name] = f
        self.region_cells = {}
        cell_key = {tuple(sorted(c)): i for i, c in enumerate(self.cells.tolist())}
        for name, arr in groups_r.items():
            ids = [cell_key.get(tuple(sorted(c)), -1) for c in remap[arr].tolist()]
            self.region_cells[name] = np.array(sorted(i for i in ids if i >= 0), dtype=np.int64)
        self.boundary_names = tuple(self.facets)
        self.region_names = tuple(self.region_cells)

    def _prepare(self):
        dim = self.dim
        self._locator = _SimplexLocator(self.vertices, self.cells)
        self._cell_volume = self._locator.abs_det / math.factorial(dim)
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        self._lo, self._hi = lo, hi
        self._tol = 1e-9 * float(np.linalg.norm(hi - lo))
        # facet -> (cell, opposite vertex) for outward normals
        self._facet_owner = {}
        for c, cell in enumerate(self.cells.tolist()):
            for i, loc in enumerate(simplex_facets(dim)):
                key = tuple(sorted(cell[j] for j in loc))
                self._facet_owner.setdefault(key, (c, cell[i]))
        self._region_locators = {}

    # ------------------------------------------------------------------ geometry interface
    @property
    def bbox(self):
        return self._lo.copy(), self._hi.copy()

    @property
    def measure(self):
        return float(np.sum(self._cell_volume))

    def contains(self, points):
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return self._locator.locate(p) >= 0

    def locate(self, points):
        """Index of a mesh cell containing each point, -1 outside."""
        return self._locator.locate(np.atleast_2d(np.asarray(points, dtype=float)))

    def in_region(self, points, name):
        if name not in self.region_cells:
            raise SceneError(f"gmsh geometry has no region (physical group of dimension {self.dim}) {name!r}; "
                             f"known: {', '.join(self.region_names) or 'none'}", key="regions", source=self.source)
        if name not in self._region_locators:
            self._region_locators[name] = _SimplexLocator(self.vertices, self.cells[self.region_cells[name]])
        return self._region_locators[name].locate(np.atleast_2d(np.asarray(points, dtype=float))) >= 0

    def _check_name(self, name):
        if name not in self.facets:
            raise SceneError(f"gmsh geometry has no boundary {name!r}; known: {', '.join(self.boundary_names)}",
                             key="geometry.file", source=self.source)

    def on_boundary(self, points, name):
        """Points within 1e-9 x (bbox diagonal) of a facet of the boundary group."""
        self._check_name(name)
        p = np.atleast_2d(np.asarray(points, dtype=float))
        fv = self.vertices[self.facets[name]]                  # (nf, dim, dim)
        out = np.zeros(len(p), dtype=bool)
        tol = self._tol
        chunk = max(1, 2_000_000 // max(len(fv), 1))
        for s in range(0, len(p), chunk):
            q = p[s:s + chunk, None, :]                         # (m, 1, dim)
            a = fv[None, :, 0, :]
            if self.dim == 2:
                e = fv[None, :, 1, :] - a
                t = np.clip(np.sum((q - a) * e, -1) / np.maximum(np.sum(e * e, -1), 1e-300), 0.0, 1.0)
                dist = np.linalg.norm(q - a - t[..., None] * e, axis=-1)
                out[s:s + chunk] = np.any(dist <= tol, axis=1)
            else:
                e1, e2 = fv[None, :, 1, :] - a, fv[None, :, 2, :] - a
                nrm = np.cross(e1, e2)
                area2 = np.linalg.norm(nrm, axis=-1)
                n = nrm / np.maximum(area2, 1e-300)[..., None]
                r = q - a
                off_plane = np.abs(np.sum(r * n, -1))
                # barycentric coordinates of the projection
                d11, d12, d22 = np.sum(e1 * e1, -1), np.sum(e1 * e2, -1), np.sum(e2 * e2, -1)
                r1, r2 = np.sum(r * e1, -1), np.sum(r * e2, -1)
                den = np.maximum(d11 * d22 - d12 * d12, 1e-300)
                u = (d22 * r1 - d12 * r2) / den
                v = (d11 * r2 - d12 * r1) / den
                lt = tol / np.maximum(np.sqrt(np.maximum(d11, d22)), 1e-300)
                inside = (u >= -lt) & (v >= -lt) & (u + v <= 1 + lt)
                out[s:s + chunk] = np.any((off_plane <= tol) & inside, axis=1)
        return out

    def grid_nodes(self, h):
        """The mesh vertices (n, dim); ``h`` is ignored: the node density is that of the gmsh mesh."""
        return self.vertices.copy()

    def facet_normals(self, name):
        """Unit normals (nf, dim) and measures (nf,) of the facets of a boundary group, pointing away
        from the adjacent cell (outward on the domain boundary)."""
        self._check_name(name)
        f = self.facets[name]
        n, size = _facet_normals(self.vertices[f])
        for k, facet in enumerate(f.tolist()):
            owner = self._facet_owner.get(tuple(sorted(facet)))
            if owner is None:
                raise SceneError(f"boundary group {name!r} has a facet that is not a face of any cell",
                                 key="geometry.file", source=self.source)
            if np.dot(n[k], self.vertices[owner[1]] - self.vertices[facet[0]]) > 0:
                n[k] = -n[k]
        return n, size

    def boundary_quadrature(self, name, h, order):
        """Gauss points on the facets of a boundary group: points, weights, outward normals, facet index.
        ``h`` is ignored (one segment per mesh facet)."""
        normals, size = self.facet_normals(name)
        pts, weights = _facet_rule(self.vertices[self.facets[name]], size, order)
        nq = weights.shape[1]
        return (pts.reshape(-1, self.dim), weights.reshape(-1), np.repeat(normals, nq, axis=0),
                np.repeat(np.arange(len(size)), nq))

    def interface_quadrature(self, cell_labels, order):
        """Gauss points on the interior facets whose two cells carry different labels (``cell_labels``
        (n_cells,) integers, e.g. the region of each cell): points, weights, unit normals and sides (q, 2),
        the labels (smaller, larger) of the two cells; each normal points from the smaller label's cell
        into the larger's. Empty arrays when no facet separates two labels."""
        dim = self.dim
        labels = np.asarray(cell_labels, dtype=np.int64)
        local = np.array(simplex_facets(dim))                   # facet i opposite vertex i
        keys = np.sort(self.cells[:, local].reshape(-1, dim), axis=1)       # (nc (dim + 1), dim)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        slots = np.argsort(inverse, kind="stable")           # a facet's slots side by side
        shared = counts[inverse[slots]] == 2
        pairs = slots[shared].reshape(-1, 2)                  # the two (cell, local facet) slots of a facet
        lab = labels[pairs // (dim + 1)]
        keep = lab[:, 0] != lab[:, 1]
        pairs, lab = pairs[keep], lab[keep]
        low = np.where(lab[:, 0] < lab[:, 1], 0, 1)             # the slot of the smaller label
        slot = pairs[np.arange(len(pairs)), low]
        c, i = slot // (dim + 1), slot % (dim + 1)
        fv = self.vertices[self.cells[c[:, None], local[i]]]   # (m, dim, dim): the facet's vertices
        n, size = _facet_normals(fv)
        opposite = self.vertices[self.cells[c, i]]
        flip = np.einsum("ij,ij->i", n, opposite - fv[:, 0]) > 0      # n must point away from that cell
        n[flip] *= -1.0
        pts, weights = _facet_rule(fv, size, order)
        nq = weights.shape[1]
        sides = np.sort(lab, axis=1)
        return (pts.reshape(-1, dim), weights.reshape(-1), np.repeat(n, nq, axis=0),
                np.repeat(sides, nq, axis=0))

    def cell_quadrature(self, order):
        """Collapsed Gauss rule with ``order`` points per direction on every mesh simplex: (points, weights)."""
        ref, w = simplex_rule(order, self.dim)
        loc = self._locator
        pts = loc.v0[:, None, :] + np.einsum("cij,qj->cqi", loc.J, ref)
        weights = w[None, :] * loc.abs_det[:, None]
        return pts.reshape(-1, self.dim), weights.reshape(-1)

    def conforming_quadrature(self, h, order):
        """Same as :meth:`cell_quadrature` (the mesh is the exact geometry); ``h`` is ignored."""
        return self.cell_quadrature(order)
