"""Scene validation: every malformed scene raises SceneError naming the key (and the file)."""

import copy
import os
import shutil
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from scenes import ROOT

import meshfree
from meshfree.scene.expressions import Expression

BASE = {
    "name": "plate", "dim": 2, "plane": "strain",
    "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]},
    "regions": [{"name": "left_half", "box": [[0.0, 1.0], [0.0, 1.0]]}],
    "materials": [{"region": "left_half", "model": "isotropic", "E": 10.0, "nu": 0.3},
                  {"model": "transversely_isotropic", "E_fiber": 75.0, "E_cross": 25.0, "nu": 0.47,
                   "fiber_angle": 45.0}],
    "loads": [{"kind": "traction", "boundary": "right", "value": [1.0, 0.0]}],
    "constraints": [{"boundary": "left", "value": 0.0, "method": "penalty", "alpha": 1e4}],
    "discretization": {"spacing": 0.25},
}


def mutate(path, value=None, delete=False):
    d = copy.deepcopy(BASE)
    t = d
    for p in path[:-1]:
        t = t[p]
    if delete:
        del t[path[-1]]
    else:
        t[path[-1]] = value
    return d


BAD = [
    ("unknown top-level key", mutate(["colour"], "red"), "colour"),
    ("unknown nested key", mutate(["geometry", "radius"], 1.0), "geometry.radius"),
    ("missing name", mutate(["name"], delete=True), "name"),
    ("missing geometry", mutate(["geometry"], delete=True), "geometry"),
    ("missing spacing", mutate(["discretization", "spacing"], delete=True), "discretization.spacing"),
    ("wrong type dim", mutate(["dim"], "two"), "dim"),
    ("wrong type size", mutate(["geometry", "size"], "big"), "geometry.size"),
    ("E <= 0", mutate(["materials", 0, "E"], 0.0), "materials[0].E"),
    ("E_cross < 0", mutate(["materials", 1, "E_cross"], -1.0), "materials[1].E_cross"),
    ("nu = 0.5", mutate(["materials", 0, "nu"], 0.5), "materials[0].nu"),
    ("nu = -1", mutate(["materials", 1, "nu"], -1.0), "materials[1].nu"),
    ("unknown boundary", mutate(["loads", 0, "boundary"], "east"), "loads[0].boundary"),
    ("unknown region", mutate(["materials", 0, "region"], "nowhere"), "materials[0].region"),
    ("region covers nothing", mutate(["regions", 0, "box"], [[5.0, 6.0], [5.0, 6.0]]), "regions[0].box"),
    ("spacing <= 0", mutate(["discretization", "spacing"], 0.0), "discretization.spacing"),
    ("unsafe expression", mutate(["loads", 0, "value"], ["__import__('os').system('true')", "0"]), "loads[0].value"),
    ("attribute access", mutate(["loads", 0, "value"], ["x.real", "0"]), "loads[0].value"),
    ("unknown name in expression", mutate(["loads", 0, "value"], ["foo*x", "0"]), "loads[0].value"),
    ("bad load kind", mutate(["loads", 0, "kind"], "magnetic"), "loads[0].kind"),
    ("bad component", mutate(["constraints", 0, "components"], [2]), "constraints[0].components"),
    ("alpha with nitsche", mutate(["constraints", 0, "method"], "nitsche"), "constraints[0].alpha"),
    ("dynamics without density", mutate(["dynamics"], {"rayleigh": [0.1, 0.01]}), "dynamics"),
    ("plane in 3D", mutate(["dim"], 3), "plane"),
    ("bad basis", mutate(["discretization", "efgm"], {"basis": "cubic"}), "discretization.efgm.basis"),
    ("region without material", mutate(["materials"], [BASE["materials"][1]]), "materials"),
]


@pytest.mark.parametrize("label,raw,key", BAD, ids=[b[0] for b in BAD])
def test_bad_scene_names_key(label, raw, key):
    with pytest.raises(meshfree.SceneError) as err:
        meshfree.Scene.from_dict(raw)
    msg = str(err.value)
    assert f"[{key}]" in msg, msg
    assert "\n" not in msg


def test_good_scene_parses_and_solves():
    scene = meshfree.Scene.from_dict(BASE)
    assert scene.region_names == ["left_half", "all"]
    labels = scene.region_index(np.array([[0.5, 0.5], [1.5, 0.5]]))
    assert list(labels) == [0, 1]
    r = meshfree.solve(scene)
    assert r.stats["dofs"] == 2 * r.stats["n_nodes"] and r.model.M is None and r.model.C is None
    ux = r.displacement(np.array([[2.0, 0.5]]))[0, 0]
    assert ux > 0 and np.isfinite(ux)


def test_support_too_small_raises_named_error():
    raw = mutate(["discretization", "efgm"], {"dilation": 0.6, "adaptive": False})
    with pytest.raises(meshfree.SingularMomentError) as err:
        meshfree.solve(meshfree.Scene.from_dict(raw))
    assert "[discretization.efgm.dilation]" in str(err.value) and "neighbours" in str(err.value)


def test_adaptive_growth_rescues_small_support():
    raw = mutate(["discretization", "efgm"], {"dilation": 0.6, "adaptive": True})
    r = meshfree.solve(meshfree.Scene.from_dict(raw))
    assert np.all(np.isfinite(r.U)) and r.model.radius.max() > 0.6 * 0.25


def test_expression_evaluation_and_callables():
    e = Expression("0.01*x - 2*y**2 + sin(pi*z) + where(x > 0.5, 1, 0)")
    p = np.array([[1.0, 2.0, 0.5], [0.0, 0.0, 0.0]])
    assert np.allclose(e(p), [0.01 - 8 + 1 + 1, 0.0])
    raw = mutate(["loads", 0, "value"], lambda pts, t: np.column_stack([np.ones(len(pts)), np.zeros(len(pts))]))
    r1 = meshfree.solve(meshfree.Scene.from_dict(raw))
    r2 = meshfree.solve(meshfree.Scene.from_dict(BASE))
    assert np.allclose(r1.U, r2.U, rtol=1e-12, atol=1e-15)


def test_toml_error_names_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text((ROOT / "examples" / "cantilever.toml").read_text().replace('kind = "rectangle"', 'kind = "hexagon"'))
    with pytest.raises(meshfree.SceneError) as err:
        meshfree.Scene.from_toml(f)
    assert str(f) in str(err.value) and "[geometry.kind]" in str(err.value)


def run_cli(*args):
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "meshfree.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)


def test_cli_bad_input_one_line_exit_2_no_output(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text((ROOT / "examples" / "cantilever.toml").read_text().replace("nu = 0.3\n\n[[loads]]",
                                                                             "nu = 0.7\n\n[[loads]]"))
    out = tmp_path / "out"
    p = run_cli("solve", str(f), "--out", str(out))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr
    assert "[materials[0].nu]" in lines[0] and str(f) in lines[0]
    assert not out.exists() and [x.name for x in tmp_path.iterdir()] == ["bad.toml"]


def _one_line_error(p, *needles):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert all(n in lines[0] for n in needles), (lines[0], needles)


def test_cli_out_folder_is_checked_before_the_solve_and_never_deletes_foreign_files(tmp_path):
    """--out "" or "." (the working folder), a parent of it, an existing file, a path under a file, an
    unwritable place and a folder holding other files: one line naming --out, exit 2, nothing deleted or
    left behind. A folder holding only this command's files is replaced (a rerun)."""
    (tmp_path / "keep.txt").write_text("keep")
    data = tmp_path / "data"
    data.mkdir()
    (data / "thesis.tex").write_text("mine")
    cli = [sys.executable, "-m", "meshfree.cli", "solve", str(ROOT / "examples" / "cantilever.toml"),
           "--set", "spacing=8.0", "--out"]
    run = lambda out: subprocess.run(cli + [out], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    for out, needle in (("", "empty output folder"), (".", "working folder"), ("..", "working folder"),
                        ("keep.txt", "not a folder"), ("keep.txt/sub/x", "is not a folder"),
                        ("/proc/mfbench_x", "cannot write"), ("data", "thesis.tex")):
        _one_line_error(run(out), "[--out]", needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "keep.txt"]
    assert (tmp_path / "keep.txt").read_text() == "keep" and [p.name for p in data.iterdir()] == ["thesis.tex"]
    for _ in range(2):                                   # new, then replaced: only mfbench's files in it
        p = run("run")
        assert p.returncode == 0, p.stderr
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["displacement.vtu", "summary.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "run").stat().st_mode & 0o777 == 0o777 & ~umask     # not mkdtemp's 0700
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "keep.txt", "run"]    # no staging left


def test_cli_names_set_overrides_and_rejects_binary_scene_files(tmp_path):
    p = run_cli("solve", "examples/cantilever.toml", "--out", str(tmp_path / "o"), "--set", "spacing=-2")
    _one_line_error(p, "examples/cantilever.toml with --set spacing=-2", "[discretization.spacing]")
    # --set is applied before the check, so it can repair a value the file gets wrong
    fixable = tmp_path / "fixable.toml"
    fixable.write_text((ROOT / "examples" / "cantilever.toml").read_text().replace("spacing = ", "spacing = -", 1))
    assert run_cli("solve", str(fixable), "--out", str(tmp_path / "o")).returncode == 2
    p = run_cli("solve", str(fixable), "--out", str(tmp_path / "fixed"), "--set", "spacing=8.0")
    assert p.returncode == 0, p.stderr
    shutil.rmtree(tmp_path / "fixed")
    fixable.unlink()
    f = tmp_path / "binary.toml"
    f.write_bytes(b"name = \"x\"\n\xff\xfe\x00garbage")
    _one_line_error(run_cli("solve", str(f), "--out", str(tmp_path / "o")), str(f), "UTF-8")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["binary.toml"]
    # a support too small for the moment matrix: named once, with the key, exit 2 (a scene problem)
    p = run_cli("solve", "examples/cantilever.toml", "--out", str(tmp_path / "o"), "--set", "spacing=4.0",
                "--set", "discretization.efgm.dilation=0.9", "--set", "discretization.efgm.adaptive=false")
    _one_line_error(p, "[discretization.efgm.dilation] ", "moment matrix")
    assert "[discretization.efgm]" not in p.stderr


def test_cli_names_a_static_scene_without_constraints_and_running_out_of_memory(tmp_path):
    """No [[constraints]]: K is singular, which used to surface as 'relative residual 5.39 ...
    ill-conditioned'; now named as the missing constraints, for both backends (exit 2). A MemoryError
    (a spacing far too fine) is one line, exit 3 (run under a 1.5 GB address-space limit)."""
    text = (ROOT / "examples" / "cantilever.toml").read_text()
    start = text.index("[[constraints]]")
    end = text.find("\n[", start + 1)
    f = tmp_path / "free.toml"
    f.write_text(text[:start] + (text[end + 1:] if end >= 0 else ""))
    assert meshfree.Scene.from_toml(f).constraints == []
    for backend in ("efgm", "fem"):
        p = run_cli("solve", str(f), "--backend", backend, "--out", str(tmp_path / "o"), "--set", "spacing=4.0")
        _one_line_error(p, str(f), "[constraints]", "fix the rigid-body motions")
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (1500 << 20, 1500 << 20)); "
            "from meshfree.cli import main; sys.exit(main(sys.argv[1:]))")
    p = subprocess.run([sys.executable, "-c", code, "solve", "examples/cantilever.toml", "--out", str(tmp_path / "o"),
                        "--set", "spacing=0.02"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 3 and len(lines) == 1 and lines[0].startswith("out of memory"), p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["free.toml"]


def test_cli_solve_writes_vtu_and_summary(tmp_path):
    import json
    import meshio
    out = tmp_path / "run"
    p = run_cli("solve", "examples/cantilever.toml", "--out", str(out), "--set", "spacing=4.0")
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["dofs"] == 2 * summary["stats"]["n_nodes"]
    assert set(summary["stats"]["timings"]) == set(meshfree.PHASES)
    assert summary["provenance"]["versions"]["numpy"]
    cpu = summary["provenance"]["machine"]["cpu"]             # rounding depends on the CPU: it is recorded
    assert cpu["model"] and set(cpu["simd"]) <= {"fma", "avx2", "avx512f"}
    flags = next((l for l in open("/proc/cpuinfo") if l.startswith("flags")), "").split()
    assert ("fma" in cpu["simd"]) == ("fma" in flags)
    mesh = meshio.read(out / "displacement.vtu")
    tip = np.argmax(mesh.points[:, 0] - np.abs(mesh.points[:, 1]))
    # tip deflection of the coarse run within 2 % of the exact 0.00889
    assert abs(mesh.point_data["displacement"][tip, 1] / 0.0088857 - 1) < 0.02


def test_cli_fem_backend_writes_xdmf_and_cells(tmp_path):
    import meshio
    out = tmp_path / "fem"
    p = run_cli("solve", "examples/cantilever.toml", "--backend", "fem", "--out", str(out), "--set", "spacing=4.0")
    assert p.returncode == 0, p.stderr
    assert (out / "displacement.xdmf").exists() and (out / "summary.json").exists()
    mesh = meshio.read(out / "displacement.vtu")
    assert mesh.cells[0].type == "triangle" and len(mesh.cells[0].data) > 0
    tip = np.argmax(mesh.points[:, 0] - np.abs(mesh.points[:, 1]))
    # coarse P1 (h = 4, 2 elements through the depth) is stiff: measured 0.73 of the exact 0.00889
    assert 0.6 < mesh.point_data["displacement"][tip, 1] / 0.0088857 < 0.9


def _cantilever_raw(**discretization):
    raw = tomllib.loads((ROOT / "examples" / "cantilever.toml").read_text())
    raw["discretization"].update(discretization)
    return raw


@pytest.mark.parametrize("edit,key,needle", [
    (lambda r: r["discretization"].update(nodes=[[0.0, 0.0], [1.0], [2.0, 0.0], [3.0, 1.0]]),
     "discretization.nodes", "finite numbers"),                                     # ragged
    (lambda r: r["discretization"].update(nodes=[["a", 1.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1.0]]),
     "discretization.nodes", "finite numbers"),
    (lambda r: r["discretization"].update(nodes=[[1.0, 0.0], [2.0, 0.5], [1.0, 1e-12], [3.0, 1.0]]),
     "discretization.nodes[2]", "coincides with node 0"),
    (lambda r: r["discretization"].update(seed=-7), "discretization.seed", ">= 0"),
    (lambda r: r["discretization"]["efgm"].update(max_growth_steps=-3), "discretization.efgm.max_growth_steps", ">= 0"),
    (lambda r: r["discretization"]["efgm"].setdefault("quadrature", {}).update(boundary_order=-2),
     "discretization.efgm.quadrature.boundary_order", ">= 0"),
    (lambda r: r["materials"][0].update(E=1e308), "materials[0].E", "must lie in [1e-100, 1e+100]"),
])
def test_scene_values_that_used_to_fail_late_are_named(edit, key, needle):
    """Second audit (2026-12-22): ragged or non-numeric node lists were a ValueError traceback, coincident
    nodes a 'singular system' at the solve, negative counts a traceback inside the library, E = 1e308 an
    overflow (EFGM) or a failed form compilation (FEM)."""
    raw = _cantilever_raw()
    edit(raw)
    with pytest.raises(meshfree.SceneError) as err:
        meshfree.Scene.from_dict(raw, source="c.toml")
    assert f"[{key}]" in str(err.value) and needle in str(err.value), str(err.value)


def test_too_many_neighbours_and_an_overflowing_penalty_are_named():
    scene = meshfree.Scene.from_dict(_cantilever_raw(spacing=4.0))
    with pytest.raises(meshfree.SceneError, match=r"\[discretization\.efgm\.min_neighbours\] asks for 100000"):
        meshfree.solve(scene, **{"discretization.efgm.min_neighbours": 100000})
    raw = _cantilever_raw(spacing=4.0)
    raw["constraints"][0]["alpha"] = 1e300
    import fem_reference
    with pytest.raises(meshfree.NumericalError, match="overflows|non-finite"):          # FEM: no round-off check
        fem_reference.solve(meshfree.Scene.from_dict(raw))


def test_help_of_solve_lists_every_override_shortcut():
    from meshfree.scene import OVERRIDE_SHORTCUTS
    import re
    words = set(re.findall(r"[a-z_]+", meshfree.solve.__doc__))
    missing = [k for k in OVERRIDE_SHORTCUTS if k not in words]
    assert missing == []
