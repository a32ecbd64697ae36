"""Hostile input and hostile conditions for ``mfbench solve`` (meshfree/cli.py), one table per kind.

Every case asserts the exact outcome: the exit status, a single stderr line without a traceback that
names the key or the file, the previous output byte-identical after a failed run, and no staging
folder left beside --out. Full disks are real: a small tmpfs mounted under tmp_path (the tests that need
one are skipped where mount is not allowed).
"""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hostile import PAGE, mount_disk, one_line, same_usage, snapshot, unmount

from meshfree import cli

ROOT = Path(__file__).resolve().parent.parent
CANTILEVER = ROOT / "examples" / "cantilever.toml"
SMALL = ["--set", "spacing=8.0"]                  # 42 dofs: a solve takes well under a second


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "meshfree.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


def previous_output(out, backend="efgm"):
    """A complete-looking earlier output in ``out`` (only names mfbench writes, so it may be replaced)."""
    out.mkdir(parents=True)
    names = ["displacement.vtu", "summary.json"] + (["displacement.xdmf", "displacement.h5"] if backend == "fem" else [])
    for name in names:
        (out / name).write_bytes(f"earlier {name}\n".encode())
    return snapshot(out)


def scene_file(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- a small real disk

@pytest.fixture
def disk(tmp_path):
    d = mount_disk(tmp_path / "disk", "1m")
    try:
        yield d
    finally:
        unmount(d)


# ----------------------------------------------------------------------------- usage errors

@pytest.mark.parametrize("args,line", [
    ([], "mfbench: error: the following arguments are required: command"),
    (["frobnicate"], "mfbench: error: argument command: invalid choice: 'frobnicate' (choose from 'solve', 'check', "
                    "'compare', 'keys')"),
    (["solve", CANTILEVER], "mfbench solve: error: the following arguments are required: --out"),
    (["solve", CANTILEVER, "--out", "OUT", "--backend", "bogus"],
     "mfbench solve: error: argument --backend: invalid choice: 'bogus' (choose from 'efgm', 'fem')"),
    (["solve", CANTILEVER, "--out", "OUT", "--frob"], "mfbench: error: unrecognized arguments: --frob"),
    (["solve", CANTILEVER, "--out", "OUT", "--\x1b[2J\nerror: fake"],
     "mfbench: error: unrecognized arguments: --\\x1b[2J\\nerror: fake"),
    (["solve", CANTILEVER, "--out"], "mfbench solve: error: argument --out: expected one argument"),
], ids=["no-command", "unknown-command", "no-out", "bad-backend", "unknown-option", "control-chars-option",
        "out-without-value"])
def test_usage_errors_are_one_line_exit_2(tmp_path, args, line):
    p = run_cli(*[tmp_path / "out" if a == "OUT" else a for a in args])
    assert same_usage(one_line(p, 2), line)
    assert p.stdout == "" and list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- bad input

DEEP = "name = \"deep\"\nx = " + "[" * 100000 + "]" * 100000 + "\n"


@pytest.mark.parametrize("make,extra,needles", [
    (lambda t: scene_file(t, DEEP), [], ["{scene}"]),
    (lambda t: t / "no\x1b[31mne\nerror: fake.toml", [], ["no\\x1b[31mne\\nerror: fake.toml"]),
    (lambda t: scene_file(t, '"\\u001b[2Jevil" = 1\n' + CANTILEVER.read_text()), [],
     ["{scene}", "[\\x1b[2Jevil] unknown key"]),
    (lambda t: CANTILEVER, ["--set", "spacing"], ["[--set]", "--set expects KEY=VALUE, got 'spacing'"]),
    (lambda t: CANTILEVER, ["--set", "spacing=-1\x07"], ["with --set spacing=8.0 spacing=-1\\x07: [discretization.spacing] must be a finite number"]),
], ids=["nested-arrays", "control-chars-path", "control-chars-key", "set-without-value", "control-chars-set"])
def test_bad_input_is_one_escaped_line_exit_2_and_the_previous_output_stays(tmp_path, make, extra, needles):
    scene = make(tmp_path)
    out = tmp_path / "out"
    before = previous_output(out)
    p = run_cli("solve", scene, "--out", out, *SMALL, *extra)
    line = one_line(p, 2)
    assert line.startswith("error: "), line
    for needle in needles:
        assert needle.format(scene=scene) in line, (needle, line)
    assert snapshot(out) == before
    mine = {Path(scene).name} if Path(scene).parent == tmp_path and Path(scene).exists() else set()
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted({"out"} | mine)      # no staging folder


# ----------------------------------------------------------------------------- text that reaches the terminal

def test_a_scene_name_with_control_characters_is_escaped_on_stdout_and_kept_in_summary_json(tmp_path):
    name = "evil\x1b[2J\nerror: fake\u202e"
    text = CANTILEVER.read_text().replace('name = "timoshenko_cantilever"', f"name = {json.dumps(name)}")
    scene = scene_file(tmp_path, text)
    p = run_cli("solve", scene, "--out", tmp_path / "out", *SMALL)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    lines = p.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("evil\\x1b[2J\\nerror: fake\\u202e: efgm, 21 nodes, 42 dofs, "), lines
    assert "\x1b" not in p.stdout and "\u202e" not in p.stdout
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["scene"] == name


def _solve_in_process(monkeypatch, capsys, out, extra_stats, backend="efgm"):
    """cli.main in this process, the backend's solve recording ``extra_stats`` too."""
    from meshfree import efgm
    original = efgm.solve

    def solve(scene, **kw):
        result = original(scene, **kw)
        result.stats.update(extra_stats)
        return result
    monkeypatch.setattr(efgm, "solve", solve)
    code = cli.main(["solve", str(CANTILEVER), "--out", str(out), *SMALL, "--backend", backend])
    return code, capsys.readouterr()


@pytest.mark.parametrize("warnings,lines", [
    (["nu = 0.49 lies above 0.4", "second\x1b[31m\nwarning: fake"],
     ["warning: nu = 0.49 lies above 0.4", "warning: second\\x1b[31m\\nwarning: fake"]),
    ("one string\r", ["warning: one string\\r"]),
    ([], []),
], ids=["two-warnings", "one-string", "none"])
def test_warnings_are_escaped_warning_lines_on_stderr_exit_0(tmp_path, monkeypatch, capsys, warnings, lines):
    code, captured = _solve_in_process(monkeypatch, capsys, tmp_path / "out", {"warnings": warnings})
    assert code == 0 and captured.err.splitlines() == lines, captured.err
    assert captured.out.startswith("timoshenko_cantilever: efgm, 21 nodes, 42 dofs, ")


def test_summary_json_is_strict_with_non_finite_stats_as_null(tmp_path, monkeypatch, capsys):
    import numpy as np
    stats = {"bad": float("nan"), "big": float("inf"), "arr": np.array([1.0, -np.inf]), "n": np.int64(3),
             "nested": {"x": (np.float32("nan"), 2)}}
    code, _ = _solve_in_process(monkeypatch, capsys, tmp_path / "out", stats)
    assert code == 0
    text = (tmp_path / "out" / "summary.json").read_text()

    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")
    summary = json.loads(text, parse_constant=refuse)
    assert summary["stats"]["bad"] is None and summary["stats"]["big"] is None
    assert summary["stats"]["arr"] == [1.0, None] and summary["stats"]["n"] == 3
    assert summary["stats"]["nested"] == {"x": [None, 2]}


# ----------------------------------------------------------------------------- a full or read-only disk

@pytest.mark.parametrize("backend,free,failed", [
    ("efgm", 0, "displacement.vtu"),
    ("efgm", 2, "summary.json"),                  # the VTU (4.2 kB with its fields) takes the last two pages
    ("fem", 0, "displacement.vtu"),
    ("fem", 1, "displacement.h5"),                # HDF5's error stack on fd 2 is captured, its reason kept
    ("efgm", None, ""),                           # no inode left: the staging folder cannot be made
], ids=["efgm-vtu", "efgm-summary", "fem-vtu", "fem-hdf5", "no-inodes"])
def test_a_full_disk_is_one_line_exit_4_and_the_previous_output_stays(disk, backend, free, failed):
    out = disk.root / "work" / "out"
    before = previous_output(out, backend)
    if free is None:
        disk.fill_inodes()
    else:
        disk.fill(free)
    p = run_cli("solve", CANTILEVER, "--out", out, "--backend", backend, *SMALL)
    where = out / failed if failed else out
    assert one_line(p, 4) == f"error: cannot write {where}: No space left on device; nothing written"
    assert "HDF5" not in p.stderr and p.stdout == ""
    assert snapshot(out) == before
    assert os.listdir(out.parent) == ["out"]                       # no staging folder left
    if free is not None:
        assert disk.free_pages() == free                           # and nothing of it kept


def test_a_read_only_disk_is_refused_before_the_solve_exit_2(disk):
    out = disk.root / "work" / "out"
    before = previous_output(out)
    subprocess.run(["mount", "-o", "remount,ro", str(disk.root)], check=True, timeout=30)
    p = run_cli("solve", CANTILEVER, "--out", out, *SMALL)
    line = one_line(p, 2)
    assert line.startswith("error: [--out] cannot write ") and str(out) in line and "Read-only file system" in line
    assert snapshot(out) == before and os.listdir(out.parent) == ["out"]


def test_after_a_full_disk_the_next_run_replaces_the_output(disk):
    out = disk.root / "work" / "out"
    before = previous_output(out, "fem")
    disk.fill(1)
    assert run_cli("solve", CANTILEVER, "--out", out, "--backend", "fem", *SMALL).returncode == 4
    assert snapshot(out) == before
    disk.filler.unlink()
    p = run_cli("solve", CANTILEVER, "--out", out, "--backend", "fem", *SMALL)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert sorted(os.listdir(out)) == ["displacement.h5", "displacement.vtu", "displacement.xdmf", "summary.json"]
    assert os.listdir(out.parent) == ["out"]
    assert json.loads((out / "summary.json").read_text())["backend"] == "fem"


# ----------------------------------------------------------------------------- replacing --out

def test_four_concurrent_runs_to_the_same_out_all_succeed_with_one_complete_output(tmp_path):
    out = tmp_path / "same"
    previous_output(out)
    cmd = [sys.executable, "-m", "meshfree.cli", "solve", str(CANTILEVER), "--out", str(out), *SMALL]
    runs = [subprocess.Popen(cmd + ["--set", f"constants.P={1000 + k}"], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for k in range(4)]
    results = [(r.wait(timeout=120), *r.communicate()) for r in runs]
    for code, stdout, stderr in results:
        assert code == 0 and stderr == "" and stdout.startswith("timoshenko_cantilever: efgm, 21 nodes, 42 dofs, "), stderr
    assert sorted(os.listdir(out)) == ["displacement.vtu", "summary.json"]
    assert os.listdir(tmp_path) == ["same"]                       # no staging or set-aside folder left
    import meshio
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["dofs"] == 42 and summary["backend"] == "efgm"
    assert meshio.read(out / "displacement.vtu").point_data["displacement"].shape == (21, 3)


@pytest.mark.parametrize("exchange", [True, False], ids=["rename-exchange", "rename-aside"])
def test_replace_folder_swaps_in_the_new_folder_and_leaves_nothing_else(tmp_path, monkeypatch, exchange):
    real_exchange, swapped = cli._exchange, []
    monkeypatch.setattr(cli, "_exchange", lambda a, b: swapped.append(exchange and real_exchange(a, b)) or swapped[-1])
    final, new = tmp_path / "final", tmp_path / ".final.new"
    final.mkdir()
    (final / "old.txt").write_text("old")
    new.mkdir()
    (new / "new.txt").write_text("new")
    cli.replace_folder(new, final)
    assert os.listdir(tmp_path) == ["final"] and os.listdir(final) == ["new.txt"]
    assert swapped == [exchange]                 # Linux file systems here support RENAME_EXCHANGE
    new.mkdir()                                             # into an absent final: a plain rename
    (new / "x").write_text("x")
    shutil.rmtree(final)
    cli.replace_folder(new, final)
    assert os.listdir(tmp_path) == ["final"] and os.listdir(final) == ["x"]


def test_replace_folder_puts_the_previous_folder_back_when_moving_the_new_one_in_fails(tmp_path, monkeypatch):
    """Without RENAME_EXCHANGE the old folder is renamed aside first; when the new one then cannot be
    renamed in, the old one is renamed back: a failure never loses both."""
    monkeypatch.setattr(cli, "_exchange", lambda a, b: False)
    final, new = tmp_path / "final", tmp_path / ".final.new"
    final.mkdir()
    (final / "old.txt").write_text("old")
    new.mkdir()
    (new / "new.txt").write_text("new")
    real_rename, calls = os.rename, []

    def rename(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if Path(src) == new and len(calls) > 2:
            raise OSError(errno.EIO, "Input/output error", str(dst))
        return real_rename(src, dst)
    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError, match="Input/output error"):
        cli.replace_folder(new, final)
    assert calls == [(".final.new", "final"), ("final", ".final.new.old"), (".final.new", "final"),
                     (".final.new.old", "final")]
    assert (final / "old.txt").read_text() == "old" and (new / "new.txt").read_text() == "new"


def test_replace_folder_refused_by_the_check_leaves_both_as_they_were(tmp_path):
    final, new = tmp_path / "final", tmp_path / ".final.new"
    final.mkdir()
    (final / "thesis.tex").write_text("mine")
    new.mkdir()

    def check():
        raise cli.SceneError("holds files mfbench did not write", key="--out")
    with pytest.raises(cli.SceneError):
        cli.replace_folder(new, final, check=check)
    assert os.listdir(final) == ["thesis.tex"] and new.is_dir()


def test_a_foreign_file_that_appears_during_the_solve_is_not_deleted(tmp_path, monkeypatch, capsys):
    """--out is checked again just before it is replaced: a file put there meanwhile keeps it (exit 2)."""
    from meshfree import efgm
    out = tmp_path / "out"
    previous_output(out)
    original = efgm.solve

    def solve(scene, **kw):
        (out / "notes.txt").write_text("mine")
        return original(scene, **kw)
    monkeypatch.setattr(efgm, "solve", solve)
    assert cli.main(["solve", str(CANTILEVER), "--out", str(out), *SMALL]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "[--out]" in err[0] and "notes.txt" in err[0], err
    assert (out / "notes.txt").read_text() == "mine" and os.listdir(tmp_path) == ["out"]


def test_escape_writes_control_characters_as_in_repr():
    assert cli.escape("a\x1b[2J\nb\tc\u202ed\x7f") == "a\\x1b[2J\\nb\\tc\\u202ed\\x7f"
    assert cli.escape("plain text, ünïcode ok") == "plain text, ünïcode ok"
    assert cli.escape(ValueError("x\ny")) == "x\\ny"
