"""The reference of every scene key, generated from the parser itself, so that it cannot drift from
what a scene accepts.

:func:`key_rows` parses a few specimen scenes, which between them reach every table and every branch of
the parser, with a reader that records each key the parser checks (its table, type, default, choices and
whether it is required) and each table's set of allowed keys. What the parser reads without a typed check
(expressions, lists) takes its type from :data:`FORMS`; every key has a line in :data:`MEANING`, and
:func:`key_rows` raises if the parser knows a key that has no meaning written down or the reverse.
``mfbench keys`` prints the table; ``docs/scene_keys.md`` is its committed copy (a test regenerates it).
"""

import re

from .contract import GEOMETRY_KEYS, Scene, _Reader

KIND_NAMES = {"string": "string", "number": "number", "positive": "number > 0", "int": "integer",
              "natural": "integer >= 0", "bool": "true / false", "vector": "list of numbers"}

# keys the parser reads without a typed check: their form and default
FORMS = {
    "constants.<name>": ("number", "", ""),
    "regions[].box": ("dim pairs [min, max]", "", "required, except for a region of a gmsh file or lv_ellipsoid"),
    "materials[].fiber_angle": ("expression (degrees)", "", "required, 2D transversely isotropic"),
    "materials[].fiber": ("2 expressions (degrees) or helix", "", "required, 3D transversely isotropic"),
    "loads[].value": ("expression(s)", "", "required"),
    "constraints[].value": ("expression(s)", "0", ""),
    "constraints[].components": ("list of component indices", "all", ""),
    "dynamics.rayleigh": ("[lambda1, lambda2] >= 0", "[0, 0]", ""),
    "discretization.nodes": ("grid, jittered or list of points", "grid", ""),
    "discretization.efgm.quadrature.cells": ("paper, paper_literal, integer or one per axis", "paper", ""),
    "discretization.efgm.quadrature.order": ("paper or integer 1..20", "paper", ""),
    "exact.displacement": ("dim expressions", "", ""),
}

MEANING = {
    "name": "the scene's name (results and provenance carry it)",
    "description": "free text",
    "dim": "2 or 3",
    "plane": "2D only: plane strain or plane stress",
    "constants": "named numbers that expressions may use",
    "constants.<name>": "one constant",
    "geometry": "the domain",
    "geometry.kind": "rectangle, annulus (2D); box, spherical_shell, lv_ellipsoid (3D); gmsh (a .geo or .msh file)",
    "geometry.origin": "lower corner (rectangle, box)",
    "geometry.size": "extent per axis (rectangle, box)",
    "geometry.center": "centre (annulus, spherical shell)",
    "geometry.inner_radius": "inner radius (annulus, spherical shell)",
    "geometry.outer_radius": "outer radius (annulus, spherical shell)",
    "geometry.file": "the gmsh file, relative to the scene file; checked before gmsh reads it",
    "geometry.scale": "lv_ellipsoid: factor on every length of the Land et al. 2015 ventricle (mm)",
    "geometry.mesh_size": "lv_ellipsoid: gmsh characteristic length in mm, after scaling",
    "geometry.endo": "lv_ellipsoid: endocardial semi-axes [short, long] in mm, before scale",
    "geometry.epi": "lv_ellipsoid: epicardial semi-axes [short, long] in mm, before scale",
    "geometry.base_z": "lv_ellipsoid: the base plane z (mm, before scale); the shell is kept below it",
    "regions": "named parts of the domain, in priority order; the rest is region 'all'",
    "regions[].name": "the region's name (a physical group of a gmsh file, myocardium of an lv_ellipsoid, or any "
                      "name with a box)",
    "regions[].box": "the region as a box [[xmin, xmax], [ymin, ymax], ...]",
    "materials": "one linear elastic material per region",
    "materials[].region": "the region it fills",
    "materials[].model": "isotropic or transversely_isotropic (fibres)",
    "materials[].E": "Young's modulus (isotropic)",
    "materials[].nu": "Poisson's ratio, in (-1, 0.5)",
    "materials[].density": "mass density (dynamic scenes)",
    "materials[].E_fiber": "Young's modulus along the fibre",
    "materials[].E_cross": "Young's modulus across the fibre",
    "materials[].shear_modulus": "shear modulus in the fibre planes (default from E_cross and nu)",
    "materials[].fiber_angle": "fibre angle from the x axis, may vary in space",
    "materials[].fiber": "fibre direction as [azimuth, elevation], or helix (lv_ellipsoid: rule-based helix fibres)",
    "materials[].helix_endo": "helix fibres: the helix angle at the endocardium (degrees, from the circumferential "
                              "towards the apex-to-base direction)",
    "materials[].helix_epi": "helix fibres: the helix angle at the epicardium (degrees), linear through the wall",
    "loads": "tractions, pressures and body forces",
    "loads[].kind": "pressure (along the inward normal), traction or body_force",
    "loads[].value": "the load: one expression for a pressure, dim for the others; may depend on x, y, z, t",
    "loads[].boundary": "the boundary it acts on (traction, pressure)",
    "loads[].region": "the region it acts in (body force; default everywhere)",
    "constraints": "essential (displacement) conditions",
    "constraints[].boundary": "the boundary they hold on",
    "constraints[].value": "the prescribed displacement",
    "constraints[].components": "the constrained components (0 = x, 1 = y, 2 = z)",
    "constraints[].method": "penalty (EFGM default), nitsche, lagrange, or dirichlet (FEM default; FEM only)",
    "constraints[].alpha": "penalty parameter, absolute",
    "constraints[].alpha_factor": "penalty parameter as a multiple of E_max / h (default 1e3)",
    "constraints[].beta": "Nitsche parameter as a multiple of E_max / h (default 100)",
    "dynamics": "makes the scene dynamic: mass and damping matrices are built",
    "dynamics.rayleigh": "Rayleigh damping C = lambda1 M + lambda2 K",
    "dynamics.dt": "time step",
    "dynamics.density": "density of materials that give none",
    "discretization": "how both backends discretise the scene",
    "discretization.spacing": "node spacing h (a gmsh file or lv_ellipsoid sets its own mesh; spacing then "
                              "describes it)",
    "discretization.nodes": "the node set: a grid of spacing h, a jittered grid, or explicit points",
    "discretization.jitter": "jitter as a fraction of h, in [0, 0.5)",
    "discretization.seed": "seed of the jitter",
    "discretization.efgm": "EFGM keys (the FEM backend ignores them)",
    "discretization.efgm.basis": "MLS polynomial basis",
    "discretization.efgm.weight": "MLS weight function",
    "discretization.efgm.support": "support shape",
    "discretization.efgm.dilation": "support radius as a multiple of the node spacing",
    "discretization.efgm.adaptive": "grow supports where the moment matrix is ill-conditioned",
    "discretization.efgm.min_neighbours": "fewest nodes a point must see (0: the basis size)",
    "discretization.efgm.visibility": "each point sees only the nodes of its own material",
    "discretization.efgm.interface": "coupling of material interfaces under visibility",
    "discretization.efgm.interface_beta": "Nitsche parameter of the interface coupling",
    "discretization.efgm.condition_limit": "largest accepted condition number of a moment matrix",
    "discretization.efgm.max_growth_steps": "most support growth steps",
    "discretization.efgm.growth_factor": "support growth per step (> 1)",
    "discretization.efgm.quadrature": "the volume and boundary quadrature of EFGM",
    "discretization.efgm.quadrature.cells": "background cells: the paper's count, or a number per axis",
    "discretization.efgm.quadrature.order": "Gauss points per direction: the paper's rule or a fixed number",
    "discretization.efgm.quadrature.scheme": "background cells or cells conforming to the geometry",
    "discretization.efgm.quadrature.boundary_order": "Gauss points per boundary piece (0: from order)",
    "discretization.efgm.quadrature.mesh_cells": "gmsh geometry: integrate on the mesh's cells (true) or on the scheme's",
    "discretization.fem": "FEM keys (the EFGM backend ignores them)",
    "discretization.fem.degree": "Lagrange degree: 1 (P1) or 2 (P2)",
    "discretization.fem.mesh": "a gmsh mesh of the geometry, or a triangulation of the EFGM nodes",
    "solver": "the linear solver, both backends",
    "solver.method": "auto (by size), direct (MUMPS / SuperLU) or cg (CG + multigrid)",
    "solver.tolerance": "relative residual of CG",
    "solver.zero_energy_ratio": "EFGM: threshold of the zero-energy mode check (0 turns it off)",
    "exact": "an exact solution, for `mfbench compare`",
    "exact.displacement": "the exact displacement, dim expressions",
}


class _Recorder(_Reader):
    """A reader that records what the parser checks."""

    def __init__(self, source, log):
        super().__init__(source)
        self.log = log

    def get(self, table, key, path, kind, required=False, default=None, choices=None):
        full = _generic(f"{path}.{key}" if path else key)
        self.log["keys"].setdefault(full, {"kind": kind, "required": required, "default": default,
                                           "choices": choices})
        return super().get(table, key, path, kind, required=required, default=default, choices=choices)

    def no_unknown(self, table, allowed, path):
        self.log["tables"].setdefault(_generic(path), set()).update(allowed)
        return super().no_unknown(table, allowed, path)


def _generic(path):
    return re.sub(r"\[\d+\]", "[]", path)


SQUARE = {"origin": [0.0, 0.0], "size": [2.0, 1.0]}


def specimens():
    """Scene tables that between them reach every table and branch of the parser."""
    base = {
        "name": "specimen", "description": "every key", "dim": 2, "plane": "stress", "constants": {"P": 1.0},
        "geometry": {"kind": "rectangle", **SQUARE},
        "regions": [{"name": "left", "box": [[0.0, 1.0], [0.0, 1.0]]}],
        "materials": [{"region": "left", "model": "isotropic", "E": 1.0, "nu": 0.3, "density": 1.0},
                      {"region": "all", "model": "transversely_isotropic", "E_fiber": 2.0, "E_cross": 1.0,
                       "nu": 0.3, "shear_modulus": 0.5, "fiber_angle": 30.0, "density": 1.0}],
        "loads": [{"kind": "traction", "boundary": "right", "value": ["0", "-P"]},
                  {"kind": "body_force", "region": "left", "value": ["0", "0"]}],
        "constraints": [{"boundary": "left", "components": [0, 1], "value": [0.0, 0.0], "method": "penalty",
                         "alpha_factor": 1e3}],
        "dynamics": {"rayleigh": [0.0, 0.0], "dt": 0.1, "density": 1.0},
        "discretization": {"spacing": 0.5, "nodes": "grid", "jitter": 0.0, "seed": 0,
                           "efgm": {"basis": "linear", "visibility": True, "interface": "nitsche",
                                    "quadrature": {"cells": "paper", "order": "paper"}},
                           "fem": {"degree": 1}},
        "solver": {"method": "auto"},
        "exact": {"displacement": ["0", "0"]},
    }
    shells = [{"name": "annulus", "dim": 2, "geometry": {"kind": "annulus", "center": [0.0, 0.0],
                                                         "inner_radius": 1.0, "outer_radius": 2.0}},
              {"name": "shell", "dim": 3, "geometry": {"kind": "spherical_shell", "center": [0.0, 0.0, 0.0],
                                                      "inner_radius": 1.0, "outer_radius": 2.0}}]
    box = {"name": "box", "dim": 3, "geometry": {"kind": "box", "origin": [0.0] * 3, "size": [1.0] * 3},
           "materials": [{"model": "transversely_isotropic", "E_fiber": 2.0, "E_cross": 1.0, "nu": 0.3,
                          "fiber": [30.0, 0.0]}],
           "loads": [{"kind": "pressure", "boundary": "xmax", "value": 1.0}],
           "constraints": [{"boundary": "xmin", "method": "nitsche", "beta": 100.0}],
           "discretization": {"spacing": 0.5}}
    lv = {"name": "lv", "dim": 3, "geometry": {"kind": "lv_ellipsoid", "scale": 1.0, "mesh_size": 2.0,
                                               "endo": [7.0, 17.0], "epi": [10.0, 20.0], "base_z": 5.0},
          "regions": [{"name": "myocardium"}],
          "materials": [{"region": "myocardium", "model": "transversely_isotropic", "E_fiber": 2.0, "E_cross": 1.0,
                         "nu": 0.3, "fiber": "helix", "helix_endo": 60.0, "helix_epi": -60.0}],
          "loads": [{"kind": "pressure", "boundary": "endo", "value": 1.0}],
          "constraints": [{"boundary": "base"}], "discretization": {}}
    out = [base, box, lv]
    for s in shells:
        out.append({**s, "materials": [{"model": "isotropic", "E": 1.0, "nu": 0.3}],
                    "constraints": [{"boundary": "outer"}], "discretization": {"spacing": 0.5}})
    return out


# notes the recorded call cannot know (it saw one branch)
NOTES = {"discretization.spacing": "required, except with a gmsh file or lv_ellipsoid (then its median edge)",
         "geometry.mesh_size": "3.65 x scale / 2.5 (about the paper's 1746 nodes)",
         "geometry.origin": "required", "geometry.size": "required", "geometry.center": "required",
         "geometry.inner_radius": "required", "geometry.outer_radius": "required", "geometry.file": "required"}


def _describe(info):
    kind = KIND_NAMES.get(info["kind"], info["kind"])
    choices = info["choices"]
    if choices is not None:
        kind = " / ".join(map(str, choices))
    default = "" if info["default"] is None else _fmt(info["default"])
    return kind, default, "required" if info["required"] else ""


def _fmt(v):
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float) and (abs(v) >= 1e4 or 0 < abs(v) < 1e-3):
        return f"{v:g}".replace("e+", "e")
    return str(v)


def key_rows():
    """[(key, form, default, note, meaning)] for every key a scene may hold, in the parser's order."""
    log = {"keys": {}, "tables": {}}

    class Recording(Scene):
        READER = staticmethod(lambda source: _Recorder(source, log))
    for raw in specimens():
        Recording.from_dict(raw)
    rows = []

    def add(key, form, default, note):                      # _ordered lists each key once
        rows.append((key, form, default, note, MEANING.get(key, "")))
    for kind, spec in GEOMETRY_KEYS.items():                 # the geometry kinds' keys are declared as data
        for key, typ in spec.items():
            typ, default, required = (*typ, False) if isinstance(typ, tuple) else (typ, None, True)
            log["keys"].setdefault(f"geometry.{key}", {"kind": typ, "required": required, "default": default,
                                                       "choices": None})
    known = set(log["keys"]) | set(FORMS)
    for table, allowed in log["tables"].items():
        prefix = f"{table}." if table else ""
        for key in sorted(allowed):
            full = prefix + key
            is_table = any(k.startswith((full + ".", full + "[]")) for k in known | set(log["tables"]))
            if full in log["keys"]:
                continue
            if full in FORMS or is_table:
                continue
            raise KeyError(f"scene key {full!r} has no recorded type: add it to FORMS")
    for key in _ordered(log):
        if key in log["keys"]:
            form, default, note = _describe(log["keys"][key])
            add(key, form, default, NOTES.get(key, note))
        elif key in FORMS:
            add(key, *FORMS[key])
        elif any(k.startswith(key + "[]") for k in log["tables"]):
            add(key, "array of tables", "", "")
        else:
            add(key, "table", "", "")
    missing = [r[0] for r in rows if not r[4]]
    extra = sorted(set(MEANING) - {r[0] for r in rows})
    if missing or extra:
        raise KeyError(f"scene keys without a meaning: {missing}; meanings of no key: {extra}")
    return rows


TOP_ORDER = ["name", "description", "dim", "plane", "constants", "geometry", "regions", "materials", "loads",
             "constraints", "dynamics", "discretization", "solver", "exact"]


def _ordered(log):
    """Every key, tables first then their keys, depth first, in the order of TOP_ORDER and MEANING."""
    keys = set(log["keys"]) | set(FORMS)
    for table, allowed in log["tables"].items():
        prefix = f"{table}." if table else ""
        keys |= {prefix + k for k in allowed}
    keys |= {"constants.<name>"}
    rank = {k: i for i, k in enumerate(MEANING)}
    return sorted(keys, key=lambda k: (TOP_ORDER.index(k.split(".")[0].split("[")[0]), rank.get(k, len(rank)), k))


def markdown():
    """The key reference as a Markdown document (``docs/scene_keys.md``)."""
    lines = ["# Scene keys", "",
             "Every key a scene file may hold, generated from the parser (`mfbench keys`; "
             "`meshfree/scene/reference.py`), so it lists exactly what a scene accepts. `[]` stands for "
             "each table of an array of tables (`[[materials]]`). A key not listed here is refused with an "
             "error naming it.", "",
             "| key | type or choices | default | note | meaning |", "|---|---|---|---|---|"]
    for key, form, default, note, meaning in key_rows():
        lines.append(f"| `{key}` | {form} | {default} | {note} | {meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(markdown(), end="")
