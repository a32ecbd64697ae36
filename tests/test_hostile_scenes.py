"""Hostile scenes: a scene is data, so loading one never runs code, and bad values end in one named error.

The tables below are grouped by kind: expressions (values of loads and constraints), scene values
(moduli, lengths, growth), TOML structure, gmsh .geo programs and .msh files. Each case states what it
gets: the error class and a fragment of its message, or the value it evaluates to.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import meshfree
from meshfree.errors import ExpressionError, SceneError
from meshfree.scene.expressions import Expression

ROOT = Path(__file__).resolve().parent.parent
CANTILEVER = ROOT / "examples" / "cantilever.toml"
POINTS = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0]])


# ----------------------------------------------------------------------------- expressions

# (text, fragment of the ExpressionError), rejected when the expression is read
EXPRESSIONS_REFUSED = {
    "out-argument of a ufunc": ("0*maximum(x, 1.5, x)", "maximum() takes 2 argument(s), got 3"),
    "too few arguments": ("sin()", "sin() takes 1 argument(s), got 0"),
    "starred argument": ("arctan2(*x)", "arctan2() takes 2"),
    "keyword argument": ("sin(x=1)", "keyword arguments are not allowed"),
    "attribute access": ("x.__class__", "Attribute is not allowed"),
    "unknown function": ("__import__('os')", "only calls of the math functions"),
    "string literal": ("'a'", "is not a number"),
    "1000 nested operators": ("-" * 1000 + "x", "nested more than 100 levels deep"),
    "150 nested calls": ("sin(" * 150 + "x" + ")" * 150, "nested more than 100 levels deep"),
    "300 nested parentheses": ("(" * 300 + "x" + ")" * 300, "too many nested parentheses"),
    "chained comparison": ("0 < x < 1", "only single"),
    "syntax error": ("x +", "cannot parse expression"),
}

# (text, fragment): read fine, refused when evaluated because the value is not finite
EXPRESSIONS_NOT_FINITE = {
    "tower of powers": "9**9**9",
    "power overflow": "2**1024",
    "division by zero": "1/0",
    "modulo by zero": "1 % 0",
    "complex power": "(-8)**0.5",
    "log of zero": "log(x - x)",
    "overflow of exp": "exp(1e6*x + 1e6)",
}

# (text, value at POINTS): read and evaluated to finite numbers
EXPRESSIONS_VALUES = {
    "constant comparison": ("where(1 < 2, y, 0)", [0.0, 2.0, -1.0]),
    "constant where false": ("where(2 < 1, y, 5)", [5.0, 5.0, 5.0]),
    "two-argument maximum": ("maximum(x, 1.5)", [1.5, 1.5, 3.0]),
    "arctan2": ("arctan2(y, 1)", list(np.arctan2(POINTS[:, 1], 1.0))),
    "integer power": ("2**10 + 0*x", [1024.0] * 3),
}


@pytest.mark.parametrize("text,fragment", EXPRESSIONS_REFUSED.values(), ids=EXPRESSIONS_REFUSED.keys())
def test_expression_refused_when_read(text, fragment):
    with pytest.raises(ExpressionError, match=None) as err:
        Expression(text, key="loads[0].value", source="scene.toml")
    message = str(err.value)
    assert fragment in message and "loads[0].value" in message and "scene.toml" in message
    assert len(message) < 400 and "\n" not in message             # long texts are shown truncated


@pytest.mark.parametrize("text", EXPRESSIONS_NOT_FINITE.values(), ids=EXPRESSIONS_NOT_FINITE.keys())
def test_expression_that_is_not_finite_is_refused_when_evaluated(text):
    e = Expression(text, key="loads[0].value", source="scene.toml")
    with pytest.raises(ExpressionError, match="is not finite at some points"):
        e(POINTS)


@pytest.mark.parametrize("text,expected", EXPRESSIONS_VALUES.values(), ids=EXPRESSIONS_VALUES.keys())
def test_expression_values(text, expected):
    np.testing.assert_allclose(Expression(text)(POINTS), expected, rtol=1e-15, atol=0)


def test_evaluation_never_writes_into_the_points():
    points = POINTS.copy()
    out = Expression("x")(points)
    out[:] = 99.0
    np.testing.assert_array_equal(points, POINTS)


# ----------------------------------------------------------------------------- scene values

def _raw(**changes):
    """The cantilever's tables with values replaced: keys are dotted paths (materials.0.E)."""
    raw = meshfree.Scene.read_toml(CANTILEVER)
    for path, value in changes.items():
        *parents, last = path.split(".")
        table = raw
        for p in parents:
            table = table[int(p)] if p.isdigit() else table[p]
        table[int(last) if last.isdigit() else last] = value
    return raw


# (changes, key named in the SceneError, fragment)
SCENE_VALUES_REFUSED = {
    "modulus 1e-300": ({"materials.0.E": 1e-300}, "materials[0].E", "must lie in [1e-100, 1e+100]"),
    "subnormal modulus": ({"materials.0.E": 5e-324}, "materials[0].E", "must lie in"),
    "modulus 1e308": ({"materials.0.E": 1e308}, "materials[0].E", "must lie in"),
    "transversely isotropic modulus": ({"materials.0": {"model": "transversely_isotropic", "E_fiber": 1.0, "E_cross": 1e-200, "nu": 0.3,
                                             "fiber_angle": 0.0}}, "materials[0].E_cross", "must lie in"),
    "size 1e-300": ({"geometry.size": [1e-300, 1e-300]}, "geometry.size", "must lie in [1e-50, 1e+50]"),
    "size 1e60": ({"geometry.size": [1e60, 12.0]}, "geometry.size", "must lie in"),
    "origin 1e60": ({"geometry.origin": [1e60, 0.0]}, "geometry.origin", "at most 1e+50"),
    "spacing 1e-60": ({"discretization.spacing": 1e-60}, "discretization.spacing", "must lie in"),
    "spacing 1e-5 (4e12 nodes)": ({"discretization.spacing": 1e-5}, "discretization.spacing", "grid nodes"),
    "endless support growth": ({"discretization.efgm.growth_factor": 1.0000000001,
                                "discretization.efgm.max_growth_steps": 1000000000},
                               "discretization.efgm.max_growth_steps", "at most 100"),
}


@pytest.mark.parametrize("changes,key,fragment", SCENE_VALUES_REFUSED.values(), ids=SCENE_VALUES_REFUSED.keys())
def test_scene_value_refused(changes, key, fragment):
    with pytest.raises(SceneError) as err:
        meshfree.Scene.from_dict(_raw(**changes), source=str(CANTILEVER))
    message = str(err.value)
    assert f"[{key}]" in message and fragment in message and str(CANTILEVER) in message


def test_moduli_and_loads_scaled_together_to_the_bounds_still_solve():
    """E at its lower bound with the load scaled alike gives the unscaled displacement (the zero-energy
    check runs, and does not over- or underflow)."""
    base = meshfree.solve(meshfree.Scene.from_dict(_raw(**{"discretization.spacing": 4.0})))
    scale = 1e-100 / 3e7
    scaled = _raw(**{"discretization.spacing": 4.0, "materials.0.E": 1e-100, "constants.P": 1000.0 * scale,
                     "constants.E": 1e-100})
    result = meshfree.solve(meshfree.Scene.from_dict(scaled))
    assert np.isfinite(result.stats["zero_energy_ratio"])
    np.testing.assert_allclose(result.U, base.U, rtol=1e-8, atol=1e-12 * np.abs(base.U).max())


# ----------------------------------------------------------------------------- TOML structure

TOML_REFUSED = {
    "nested arrays": "x = " + "[" * 5000 + "]" * 5000 + "\n",
    "nested inline tables": "x = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n",
    "not TOML": "name = \n",
}


@pytest.mark.parametrize("text", TOML_REFUSED.values(), ids=TOML_REFUSED.keys())
def test_toml_structure_refused(tmp_path, text):
    f = tmp_path / "scene.toml"
    f.write_text(text)
    with pytest.raises(SceneError, match="invalid TOML") as err:
        meshfree.Scene.from_toml(f)
    assert str(f) in str(err.value)


# ----------------------------------------------------------------------------- gmsh files

try:
    import gmsh  # noqa: F401
    HAVE_GMSH = True
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    HAVE_GMSH = False
needs_gmsh = pytest.mark.skipif(not HAVE_GMSH, reason="gmsh is not installed")

GEO = (ROOT / "examples" / "two_layers.geo").read_text()
TOUCHED = "touched"        # the file a hostile .geo tries to create, in the scene's folder

# (text put before the geometry, fragment of the SceneError); every case must leave TOUCHED absent
GEO_REFUSED = {
    "System": (f'System "touch {TOUCHED}";', "line 1: gmsh command or option 'System'"),
    "SystemCall": (f'SystemCall "touch {TOUCHED}";', "'SystemCall'"),
    "NonBlockingSystemCall": (f'NonBlockingSystemCall "touch {TOUCHED}";', "'NonBlockingSystemCall'"),
    "System on line 3": (f'// a comment\nh = 1;\nSystem StrCat("touch ", "{TOUCHED}");', "line 3"),
    "Printf to a file": (f'Printf("hello") > "{TOUCHED}";', "Printf to a file"),
    "Printf appending": (f'Printf("%g", 1) >> "{TOUCHED}";', "Printf to a file"),
    "Save": (f'Save "{TOUCHED}.msh";', "'Save'"),
    "Print": (f'Print "{TOUCHED}.png";', "'Print'"),
    "OnelabRun": (f'OnelabRun("x", "touch {TOUCHED}");', "'OnelabRun'"),
    "option that writes a file": ('General.OptionsFileName = "touched";\nGeneral.SaveOptions = 1;',
                                  "'OptionsFileName'"),
    "Solver option": (f'Solver.Executable0 = "/bin/touch";', "'Solver'"),
    "Include outside the folder": ('Include "/etc/passwd";', "reaches outside the scene's folder"),
    "Include of a parent": ('Include "../x.geo";', "reaches outside the scene's folder"),
    "Include of a computed name": ('Include StrCat("/etc/", "passwd");', "needs a literal file name"),
    "Merge of a non-mesh file": ('Merge "notes.txt";', "only .geo"),
    "Include of a missing file": ('Include "missing.geo";', "file not found"),
    "Include of a hostile file": ('Include "inner.geo";', "inner.geo, line 2: gmsh command or option 'System'"),
}


def _geo_scene(folder, prefix):
    (folder / "two_layers.geo").write_text(prefix + "\n" + GEO)
    (folder / "notes.txt").write_text("not a mesh\n")
    (folder / "inner.geo").write_text(f'// included\nSystem "touch {TOUCHED}";\n')
    toml = (ROOT / "examples" / "two_layers.toml").read_text()
    (folder / "two_layers.toml").write_text(toml)
    return folder / "two_layers.toml"


@needs_gmsh
@pytest.mark.parametrize("prefix,fragment", GEO_REFUSED.values(), ids=GEO_REFUSED.keys())
def test_geo_that_reaches_the_system_is_refused(tmp_path, prefix, fragment):
    scene = _geo_scene(tmp_path, prefix)
    with pytest.raises(SceneError) as err:
        meshfree.Scene.from_toml(scene)
    message = str(err.value)
    assert fragment in message and "[geometry.file]" in message and "\n" not in message
    assert not (tmp_path / TOUCHED).exists()


@needs_gmsh
def test_geo_comments_and_strings_are_not_commands(tmp_path):
    """'System' inside a comment or a string is text, not a command: the scene loads."""
    scene = _geo_scene(tmp_path, '// System "touch x";\n/* SystemCall */\nPrintf("System");')
    loaded = meshfree.Scene.from_toml(scene)
    assert loaded.domain.dim == 2 and loaded.domain.region_names == ("soft", "stiff")
    assert not (tmp_path / TOUCHED).exists()


@needs_gmsh
def test_an_option_file_beside_the_geo_is_refused(tmp_path):
    scene = _geo_scene(tmp_path, "")
    (tmp_path / "two_layers.geo.opt").write_text(f'System "touch {TOUCHED}";\n')
    with pytest.raises(SceneError, match="option file two_layers.geo.opt"):
        meshfree.Scene.from_toml(scene)
    assert not (tmp_path / TOUCHED).exists()


@needs_gmsh
def test_a_geo_saved_as_msh_is_refused(tmp_path):
    scene = _geo_scene(tmp_path, f'System "touch {TOUCHED}";')
    (tmp_path / "two_layers.msh").write_text((tmp_path / "two_layers.geo").read_text())
    scene.write_text(scene.read_text().replace('"two_layers.geo"', '"two_layers.msh"'))
    with pytest.raises(SceneError, match=r"not a gmsh mesh file \(it does not start with \$MeshFormat\)"):
        meshfree.Scene.from_toml(scene)
    assert not (tmp_path / TOUCHED).exists()


@needs_gmsh
def test_an_endless_geo_loop_is_stopped_in_time(tmp_path, monkeypatch):
    monkeypatch.setenv("MFBENCH_GMSH_TIMEOUT", "3")
    scene = _geo_scene(tmp_path, "s = 0;\nFor i In {1:1e15}\n  s = s + i;\nEndFor")
    with pytest.raises(SceneError, match=r"gmsh did not finish meshing the file in 3 s"):
        meshfree.Scene.from_toml(scene)


@needs_gmsh
def test_a_mesh_too_fine_for_memory_is_stopped(tmp_path, monkeypatch):
    """A mesh size of 1e-5 on the 2 x 1 plate (~1e10 triangles): the child hits its address-space limit
    (or, on a machine that allows the allocations, its time limit) and the scene is refused."""
    monkeypatch.setenv("MFBENCH_GMSH_MEMORY_MB", "600")
    monkeypatch.setenv("MFBENCH_GMSH_TIMEOUT", "60")
    scene = _geo_scene(tmp_path, "")
    geo = tmp_path / "two_layers.geo"
    geo.write_text(geo.read_text() + "\nMesh.MeshSizeMax = 1e-5;\nMesh.MeshSizeMin = 1e-5;\n")
    with pytest.raises(SceneError, match=r"memory limit|did not finish"):
        meshfree.Scene.from_toml(scene)


@needs_gmsh
def test_the_cli_refuses_a_hostile_geo_in_one_line(tmp_path):
    scene = _geo_scene(tmp_path, f'System "touch {TOUCHED}";')
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", "solve", str(scene), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "two_layers.geo, line 1" in lines[0] and "'System'" in lines[0]
    assert not out.exists() and not (tmp_path / TOUCHED).exists()


# ----------------------------------------------------------------------------- overrides (--set)

# (override, fragment of the SceneError naming the path)
OVERRIDES_REFUSED = {
    "index past the end": ({"materials.5.nu": 0.3}, "[materials.5.nu] override path: '5' is not an index"),
    "name where an index belongs": ({"materials.x.nu": 0.3}, "[materials.x.nu] override path: 'x' is not an index"),
    "through a string": ({"name.x": 1}, "[name.x] override path crosses a value that is not a table"),
    "through a number": ({"materials.0.nu.x": 1}, "[materials.0.nu.x] override path crosses"),
}


@pytest.mark.parametrize("override,fragment", OVERRIDES_REFUSED.values(), ids=OVERRIDES_REFUSED.keys())
def test_override_path_refused(override, fragment):
    from meshfree.scene import apply_overrides
    with pytest.raises(SceneError) as err:
        apply_overrides(meshfree.Scene.read_toml(CANTILEVER), override, source=str(CANTILEVER))
    assert fragment in str(err.value) and str(CANTILEVER) in str(err.value)


def test_override_of_an_array_item():
    """Both spellings index an array of tables: materials.0.nu and materials[0].nu."""
    from meshfree.scene import apply_overrides
    raw = apply_overrides(meshfree.Scene.read_toml(CANTILEVER), {"materials.0.nu": 0.25})
    assert meshfree.Scene.from_dict(raw).materials["all"].nu == 0.25


@needs_gmsh
def test_a_gmsh_scene_spacing_must_describe_its_mesh():
    """A gmsh file sets its own mesh size: spacing (which scales the supports and penalties) defaults to the
    mesh's median edge length (0.194 for two_layers.geo, h = 0.2) and is refused beyond a factor 2 of it."""
    raw = meshfree.Scene.read_toml(ROOT / "examples" / "two_layers.toml")
    source = str(ROOT / "examples" / "two_layers.toml")
    raw["discretization"].pop("spacing")
    assert meshfree.Scene.from_dict(raw, source=source).discretization["spacing"] == pytest.approx(0.1937, abs=1e-3)
    for bad in (50.0, 0.05):
        raw["discretization"]["spacing"] = bad
        with pytest.raises(SceneError, match=r"\[discretization.spacing\] .* median edge length is 0.1937"):
            meshfree.Scene.from_dict(raw, source=source)
    raw["discretization"]["spacing"] = 0.3
    assert meshfree.Scene.from_dict(raw, source=source).discretization["spacing"] == 0.3


def test_override_of_an_array_item_with_brackets():
    from meshfree.scene import apply_overrides
    raw = apply_overrides(meshfree.Scene.read_toml(CANTILEVER), {"materials[0].E": 1e9})
    assert meshfree.Scene.from_dict(raw).materials["all"].E == 1e9
