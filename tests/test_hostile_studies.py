"""Hostile input and hostile conditions for the study commands (studies/config.py, studies/output.py, the
Kalman truth cache), one table per kind.

Every case asserts the exact outcome: the exit status, a single stderr line without a traceback that
names the option, key or file, the previous results byte-identical after a failed run, and no staging
folder or temporary file left. Results go under tmp_path (studies.output.REPO patched, in this process
or in the study's), never to the repository's results/. Full disks are a small tmpfs mounted under
tmp_path (skipped where mount is not allowed).
"""

import errno
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hostile import PAGE, mount_disk, one_line, same_usage, snapshot, unmount

from studies import config as configuration
from studies import output

REPO = Path(__file__).resolve().parent.parent

# runs a study's main with its results folder (and the trade-off study's mesh cache) under argv[1]
WITH_RESULTS_IN = """
import importlib, pathlib, sys
from studies import output
study = importlib.import_module(f"studies.{sys.argv[2]}.study")
output.REPO = pathlib.Path(sys.argv[1])
if hasattr(study, "CACHE"):
    study.CACHE = output.REPO / "results" / "_cache" / sys.argv[2]
sys.exit(study.main(sys.argv[3:]))
"""

# the smallest trade-off run: one cantilever level per configuration (TINY_LEVELS levels)
TINY_TRADEOFF = """
epsilons = [1.0e-2]
timing_repeats = 1
tie_margin = 0.1
memory_floor_mb = 10.0
[refinement]
dofs_factor = 2.0
budget_nnz_2d = 4.0e6
budget_nnz_3d = 4.0e6
stall_reduction = 0.9
max_levels = 4
[problems.cantilever]
spacings = [4.0]
quick_spacings = LEVELS
[configs]
efgm = {}
fem_p1 = {degree = 1}
[problem_configs]
[roles]
default = {paper = "efgm", linear = "efgm", quadratic = "efgm"}
[quick]
configs = ["efgm", "fem_p1"]
timing_repeats = 1
"""


def tiny_tradeoff(tmp_path, levels=(4.0,)):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_TRADEOFF.replace("LEVELS", json.dumps(list(levels))))
    return path


def run_study(study, *args, results=None, timeout=120):
    """``python -m studies.STUDY ARGS`` (with ``results``: its results folder under that root)."""
    if results is None:
        cmd = [sys.executable, "-m", f"studies.{study}", *map(str, args)]
    else:
        cmd = [sys.executable, "-c", WITH_RESULTS_IN, str(results), study, *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def disk(tmp_path):
    d = mount_disk(tmp_path / "disk", "2m")
    try:
        yield d
    finally:
        unmount(d)


# ----------------------------------------------------------------------------- usage errors

@pytest.mark.parametrize("study,args,line", [
    ("kalman", ["--seeds", "99999999999999999999"], "argument --seeds: expected a whole number <= 10000, got "
                                                    "99999999999999999999"),
    ("kalman", ["--seeds", "10001"], "argument --seeds: expected a whole number <= 10000, got 10001"),
    ("kalman", ["--seeds", "1" * 5000], "argument --seeds: expected a whole number <= 10000, got "
                                        + "1" * 24 + "..."),
    ("kalman", ["--seeds", "-3"], "argument --seeds: expected a whole number >= 1, got '-3'"),
    ("kalman", ["--seeds", "1e3"], "argument --seeds: expected a whole number >= 1, got '1e3'"),
    ("kalman", ["--seeds", "0000"], "argument --seeds: expected a whole number >= 1, got 0"),
    ("tradeoff", ["--jobs", "257"], "argument --jobs: expected a whole number <= 256, got 257"),
    ("tradeoff", ["--jobs", "\x1b[2J\n7"], "argument --jobs: expected a whole number >= 1, got '\\x1b[2J\\n7'"),
    ("extremes", ["--jobs", "99999999999999999999"], "argument --jobs: expected a whole number <= 256, got "
                                                     "99999999999999999999"),
    ("snake", ["--bogus"], "unrecognized arguments: --bogus"),
    ("fiber_fitting", ["--config"], "argument --config: expected one argument"),
    ("kalman", ["--backend", "nope\x07"], "argument --backend: invalid choice: 'nope\\x07' (choose from 'efgm', "
                                          "'fem')"),
], ids=["seeds-huge", "seeds-above-max", "seeds-5000-digits", "seeds-negative", "seeds-float", "seeds-zero",
        "jobs-above-max", "jobs-control-chars", "extremes-jobs-huge", "unknown-option", "config-without-value",
        "backend-control-chars"])
def test_usage_errors_are_one_line_exit_2(study, args, line):
    p = run_study(study, *args)
    assert same_usage(one_line(p, 2), f"python -m studies.{study}: error: {line}")
    assert p.stdout == ""


@pytest.mark.parametrize("text,value", [("7", 7), (" 7 ", 7), ("+7", 7), ("0007", 7), ("0" * 5000 + "1", 1),
                                        ("10000", 10000)])
def test_counts_accepted(text, value):
    assert configuration.seeds_count(text) == value


@pytest.mark.parametrize("text", ["++7", "\u0663", "1_000", "", "7.0", "0x10"])
def test_counts_refused(text):
    import argparse
    with pytest.raises(argparse.ArgumentTypeError):
        configuration.seeds_count(text)


# ----------------------------------------------------------------------------- configuration files

def nested(depth, kind):
    if kind == "arrays":
        return "x = " + "[" * depth + "]" * depth + "\n"
    if kind == "inline-tables":
        return "x = " + "{a = " * depth + "1" + "}" * depth + "\n"
    if kind == "dotted-keys":
        return ".".join(["a"] * depth) + " = 1\n"
    return "[" + ".".join(["a"] * depth) + "]\nb = 1\n"            # a table header


@pytest.mark.parametrize("text,message", [
    (nested(100000, "arrays"), "not valid TOML (arrays or tables nested too deeply)"),
    (nested(40, "arrays"), "arrays or tables nested more than 32 levels deep"),
    (nested(40, "inline-tables"), "arrays or tables nested more than 32 levels deep"),
    (nested(5000, "dotted-keys"), "arrays or tables nested more than 32 levels deep"),
    (nested(2000, "headers"), "arrays or tables nested more than 32 levels deep"),
    (TINY_TRADEOFF.replace("LEVELS", "[4.0]").replace("[problem_configs]",
                                                      '[problems."\\u001b[31mfoo"]\n[problem_configs]'),
     "key problems.\\x1b[31mfoo: unknown problem"),
], ids=["arrays-100000-deep", "arrays-40-deep", "inline-tables-40-deep", "dotted-keys-5000-deep",
        "table-headers-2000-deep", "control-chars-key"])
def test_a_hostile_config_is_one_line_exit_2_naming_the_file(tmp_path, text, message):
    path = tmp_path / "my.toml"
    path.write_text(text)
    p = run_study("tradeoff", "--quick", "--config", path, results=tmp_path)
    line = one_line(p, 2)
    assert line == f"error: {path}: {message}" or (message.endswith("unknown problem")
                                                   and line.startswith(f"error: {path}: {message}; known: ")), line
    assert sorted(os.listdir(tmp_path)) == ["my.toml"]              # nothing staged, nothing written


def test_a_config_path_with_control_characters_is_escaped(tmp_path):
    path = tmp_path / "my\x1b[31m\nerror: fake.toml"
    p = run_study("tradeoff", "--quick", "--config", path, results=tmp_path)
    assert one_line(p, 2) == (f"error: {tmp_path}/my\\x1b[31m\\nerror: fake.toml: cannot read the configuration "
                              "(No such file or directory)")


@pytest.mark.parametrize("depth,refused", [(31, False), (32, True)], ids=["31-deep", "32-deep"])
def test_the_nesting_limit(tmp_path, depth, refused):
    path = tmp_path / "my.toml"
    path.write_text(nested(depth, "arrays"))
    if refused:
        with pytest.raises(configuration.ConfigError, match="nested more than 32 levels deep"):
            configuration.load(path)
    else:
        assert configuration.load(path)["x"] is not None


# ----------------------------------------------------------------------------- the shipped configurations

def test_the_recorded_kinds_of_the_shipped_configs_are_current():
    """studies/config_kinds.json is what ``python -m studies.config`` writes from the shipped files."""
    table = {name: configuration.kinds(tomllib.loads((REPO / name).read_text()))
             for name in configuration.shipped_configs()}
    assert len(table) == 8 and "studies/tradeoff/config.toml" in table and "studies/lv_tracking/config.toml" in table
    expected = json.dumps(table, indent=1, sort_keys=True) + "\n"
    assert configuration.KINDS.read_text() == expected, "stale: run python -m studies.config"


@pytest.mark.parametrize("study", ["kalman", "fiber_fitting", "snake", "lv_tracking", "lv_motion", "tradeoff",
                                   "extremes", "performance"])
def test_every_shipped_config_passes_the_check_against_its_record(study):
    ref = REPO / "studies" / study / "config.toml"
    assert configuration._reference_kinds(ref, ref) is not None              # checked, not skipped
    assert configuration.load(ref, ref) == tomllib.loads(ref.read_text())


@pytest.fixture
def fake_repo(tmp_path, monkeypatch):
    """A copy of the trade-off study's shipped config.toml and of the kinds record under tmp_path, taken
    as the repository's (studies.config.REPO, KINDS; the study's HERE; its results under tmp_path)."""
    from studies.tradeoff import study
    here = tmp_path / "studies" / "tradeoff"
    here.mkdir(parents=True)
    shutil.copy(REPO / "studies" / "tradeoff" / "config.toml", here / "config.toml")
    shutil.copy(configuration.KINDS, tmp_path / "studies" / "config_kinds.json")
    monkeypatch.setattr(configuration, "REPO", tmp_path)
    monkeypatch.setattr(configuration, "KINDS", tmp_path / "studies" / "config_kinds.json")
    monkeypatch.setattr(study, "HERE", here)
    monkeypatch.setattr(output, "REPO", tmp_path / "out")
    configuration._recorded_kinds.cache_clear()
    yield here / "config.toml", study
    configuration._recorded_kinds.cache_clear()


@pytest.mark.parametrize("old,new,message", [
    ("timing_repeats = 3", 'timing_repeats = "3"', "key timing_repeats must be a number, got string '3'"),
    ("timing_repeats = 3", "timing_repeats = 2.5", "key timing_repeats must be a whole number, got 2.5"),
    ("epsilons = [1.0e-2, 5.0e-3, 1.0e-3]", "epsilons = 0.01", "key epsilons must be a list, got number 0.01"),
    ("epsilons = [1.0e-2, 5.0e-3, 1.0e-3]", 'epsilons = [1.0e-2, "x"]',
     "key epsilons[1] must be a number, got string 'x'"),
    ("[refinement]", "[refinements]", "missing key refinement"),
], ids=["number-to-string", "whole-to-fraction", "list-to-number", "list-item-kind", "table-renamed"])
def test_an_edited_shipped_config_is_checked_against_the_record(fake_repo, capsys, old, new, message):
    shipped, study = fake_repo
    text = shipped.read_text()
    assert old in text
    shipped.write_text(text.replace(old, new, 1))
    assert study.main(["--quick"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"error: {shipped}: {message}"], err
    assert not (shipped.parent.parent.parent / "out").exists()


# ----------------------------------------------------------------------------- a full disk

def _demo(write):
    """A guarded study main that writes into its results folder ``demo`` with ``write(out)``."""
    @configuration.command
    def main():
        write(output.results_dir("demo", True))
        return 0
    return main()


def _figure(out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots()
    ax.plot(np.arange(10000), np.sin(np.arange(10000)))
    output.save_figure(fig, out / "fig")


BIG = "x" * (3 * PAGE)


@pytest.mark.parametrize("write,free,failed,reason", [
    (lambda out: output.atomic_write_text(out / "notes.txt", BIG), 1, "notes.txt", "cannot write"),
    (lambda out: output.write_csv(__import__("pandas").DataFrame({"a": range(5000)}), out / "table.csv"), 1,
     "table.csv", "cannot write"),
    (lambda out: output.write_json({"text": BIG}, out / "provenance.json"), 1, "provenance.json", "cannot write"),
    (_figure, 1, "fig.png", "cannot write"),
    (lambda out: None, 0, "", "cannot make a staging copy of it"),
    (lambda out: None, None, "", "cannot make a staging folder beside it"),
], ids=["atomic-write-text", "write-csv", "write-json", "save-figure", "staging-copy", "no-inodes"])
def test_a_full_disk_is_one_line_exit_4_and_the_results_stay(disk, monkeypatch, capsys, write, free, failed,
                                                             reason):
    monkeypatch.setattr(output, "REPO", disk.root)
    final = disk.root / "results" / "_quick" / "demo"
    final.mkdir(parents=True)
    (final / "old.csv").write_text("earlier results\n")             # one page: taken by the staging copy
    before = snapshot(final)
    if free is None:
        disk.fill_inodes()
    else:
        disk.fill(free)
    assert _demo(write) == 4
    err = capsys.readouterr().err.splitlines()
    where = final / failed if failed else final
    assert err == [f"error: {where}: {reason}: No space left on device; no results written"], err
    assert snapshot(final) == before and os.listdir(final.parent) == ["demo"]
    assert free is None or disk.free_pages() == free


def test_a_study_on_a_full_disk_exits_4_and_keeps_its_previous_results(disk, tmp_path):
    final = disk.root / "results" / "_quick" / "tradeoff"
    final.mkdir(parents=True)
    (final / "runs.csv").write_text("earlier results\n")
    before = snapshot(final)
    disk.fill(1)
    p = run_study("tradeoff", "--quick", "--jobs", "1", "--config", tiny_tradeoff(tmp_path), results=disk.root)
    assert one_line(p, 4) == f"error: {final}/runs.csv: cannot write: No space left on device; no results written"
    assert snapshot(final) == before and os.listdir(final.parent) == ["tradeoff"]
    assert disk.free_pages() == 1


# ----------------------------------------------------------------------------- strict JSON

def test_study_json_is_strict_with_non_finite_numbers_as_null(tmp_path):
    path = tmp_path / "x.json"
    output.write_json({"nan": float("nan"), "inf": [float("inf"), np.float64(-np.inf)], "arr": np.array([1.0, np.nan]),
                       "n": np.int32(4), "path": Path("a/b"), "ok": 0.5}, path)

    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")
    assert json.loads(path.read_text(), parse_constant=refuse) == {
        "arr": [1.0, None], "inf": [None, None], "n": 4, "nan": None, "ok": 0.5, "path": "a/b"}
    assert os.listdir(tmp_path) == ["x.json"]


# ----------------------------------------------------------------------------- the Kalman truth cache

@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    """A cheap Kalman truth configuration (P1, 2 frames, 2 substeps), its entry computed once."""
    from studies.kalman import model as km
    cfg = tomllib.loads((REPO / "studies" / "kalman" / "config.toml").read_text())
    cfg["truth"].update(degree=1, refinement=1, substeps=2)
    cfg["loading"]["frames"] = 2
    dense = np.array([[0.1, 0.1], [0.5, 0.3], [1.0, 0.6]])
    cache = tmp_path_factory.mktemp("cache")
    nodes, at_dense, stats = km.ground_truth(cfg, cache, dense)
    (entry,) = cache.iterdir()
    return {"cfg": cfg, "dense": dense, "nodes": nodes, "at_dense": at_dense, "stats": stats,
            "name": entry.name, "bytes": entry.read_bytes()}


def _npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _hostile(kind, path, good):
    nodes, dense, stats = good["nodes"], good["at_dense"], json.dumps(good["stats"])
    if kind == "truncated":
        path.write_bytes(good["bytes"][: len(good["bytes"]) // 2])
    elif kind == "garbage":
        path.write_bytes(b"\x00garbage\xff" * 100)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "wrong-shape":
        _npz(path, nodes=nodes[:1], dense=dense, stats=stats)
    elif kind == "non-finite":
        bad = nodes.copy()
        bad[0, 0, 0] = np.nan
        _npz(path, nodes=bad, dense=dense, stats=stats)
    elif kind == "infinite":
        _npz(path, nodes=nodes, dense=np.full_like(dense, np.inf), stats=stats)
    elif kind == "text-arrays":
        _npz(path, nodes=nodes.astype(str), dense=dense, stats=stats)
    elif kind == "object-arrays":
        _npz(path, nodes=np.array([None, nodes], dtype=object), dense=dense, stats=stats)
    elif kind == "no-stats":
        _npz(path, nodes=nodes, dense=dense)
    elif kind == "stats-not-a-table":
        _npz(path, nodes=nodes, dense=dense, stats=json.dumps([1, 2]))
    elif kind == "stats-not-json":
        _npz(path, nodes=nodes, dense=dense, stats="{")


HOSTILE = ["truncated", "garbage", "empty", "wrong-shape", "non-finite", "infinite", "text-arrays", "object-arrays",
           "no-stats", "stats-not-a-table", "stats-not-json"]


@pytest.mark.parametrize("kind", HOSTILE)
def test_an_unusable_truth_cache_entry_is_computed_again_and_replaced(truth, tmp_path, monkeypatch, kind):
    from studies.kalman import model as km
    path = tmp_path / truth["name"]
    _hostile(kind, path, truth)
    writes = []
    real_write = km._write_truth
    monkeypatch.setattr(km, "_write_truth", lambda *a: (writes.append(a[0]), real_write(*a)))
    nodes, dense, stats = km.ground_truth(truth["cfg"], tmp_path, truth["dense"])
    assert writes == [path]                                              # recomputed, not read
    assert np.allclose(nodes, truth["nodes"]) and np.allclose(dense, truth["at_dense"]) and stats == truth["stats"]
    assert os.listdir(tmp_path) == [truth["name"]]                       # replaced; no temporary file left
    assert km._read_truth(path, truth["nodes"].shape[:2] + truth["at_dense"].shape[1:2]) is not None


def test_a_good_truth_cache_entry_is_read_not_recomputed(truth, tmp_path, monkeypatch):
    from studies.kalman import model as km
    (tmp_path / truth["name"]).write_bytes(truth["bytes"])
    monkeypatch.setattr(km.meshfree, "backend", lambda name: pytest.fail("recomputed a good cache entry"))
    nodes, dense, stats = km.ground_truth(truth["cfg"], tmp_path, truth["dense"])
    assert np.array_equal(nodes, truth["nodes"]) and stats == truth["stats"]


def test_truth_cache_entries_are_written_under_unique_temporary_names(truth, tmp_path, monkeypatch):
    """Two runs writing the same entry at once each write their own temporary file; a failed move leaves
    no temporary file behind."""
    from studies.kalman import model as km
    moved, real_replace = [], os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: (moved.append(Path(src)), real_replace(src, dst)))
    path = tmp_path / truth["name"]
    for _ in range(2):
        km._write_truth(path, truth["nodes"], truth["at_dense"], truth["stats"])
    assert len({m.name for m in moved}) == 2 and all(m.parent == tmp_path and m.name.startswith(".kalman_truth_")
                                                    for m in moved)

    def fail(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        km._write_truth(path, truth["nodes"], truth["at_dense"], truth["stats"])
    assert os.listdir(tmp_path) == [truth["name"]]


# ----------------------------------------------------------------------------- killed studies

def _children(pid):
    """The live (not zombie) processes whose parent is ``pid``: {pid: command line}."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        state, ppid = stat[stat.rindex(")") + 2:].split()[:2]
        if int(ppid) == pid and state != "Z":
            found[int(entry)] = cmdline
    return found


def _alive(pid):
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def _kill_when_workers_run(proc, workers, is_worker=lambda cmdline: True, timeout=90):
    """SIGKILL ``proc`` once it has ``workers`` worker children; the pids of every child it had then."""
    deadline = time.monotonic() + timeout
    while True:
        children = _children(proc.pid)
        if sum(map(is_worker, children.values())) >= workers:
            break
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the workers did not start"
        time.sleep(0.05)
    time.sleep(0.3)                                # the workers past their start-up, waiting for or running tasks
    proc.kill()
    proc.wait(timeout=30)
    return list(children)


def _gone_within(pids, seconds):
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def test_a_killed_study_leaves_no_worker_processes(tmp_path):
    """SIGKILL of ``python -m studies.tradeoff --jobs 2`` (spawned workers) mid-run: the workers exit
    (PR_SET_PDEATHSIG, else their parent watcher) instead of waiting on the task queue forever."""
    config = tiny_tradeoff(tmp_path, levels=[1.0] * 8)
    proc = subprocess.Popen([sys.executable, "-c", WITH_RESULTS_IN, str(tmp_path), "tradeoff", "--quick", "--jobs",
                             "2", "--config", str(config)], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        children = _kill_when_workers_run(proc, 2, is_worker=lambda cmdline: "spawn_main" in cmdline)
        assert len(children) >= 2                    # the two workers (and the resource tracker)
        assert _gone_within(children, 5) == []
    finally:
        if proc.poll() is None:
            proc.kill()


SPAWN_POOL = """
import multiprocessing, sys, time
from studies import config as configuration
with configuration.process_pool(2, mp_context=multiprocessing.get_context("spawn")) as pool:
    futures = [pool.submit(time.sleep, 120) for _ in range(4)]
    time.sleep(120)
"""


def test_spawned_workers_of_a_killed_study_exit_too(tmp_path):
    """The extremes study's pool (spawn context): the same, for workers started with a fresh interpreter."""
    proc = subprocess.Popen([sys.executable, "-c", SPAWN_POOL], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        children = _kill_when_workers_run(proc, 2, is_worker=lambda cmdline: "spawn_main" in cmdline)
        assert len(children) >= 2
        assert _gone_within(children, 5) == []
    finally:
        if proc.poll() is None:
            proc.kill()


def test_watch_parent_exits_a_worker_whose_parent_is_already_gone():
    code = ("import os; from studies import config as c; c.watch_parent(os.getppid() + 1000000); "
            "print('not reached')")
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and p.stdout == ""


def test_staging_folders_of_killed_runs_are_removed_by_the_next_run(tmp_path, monkeypatch):
    """A SIGKILLed study leaves its staging folder (it cannot clean up); the next run of the same study
    removes the folders whose process is gone and keeps those of live runs."""
    monkeypatch.setattr(output, "REPO", tmp_path)
    final = tmp_path / "results" / "demo"
    final.mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = final.parent / f".demo.staging.{int(dead.stdout)}.abc123"
    live = final.parent / f".demo.staging.{os.getpid()}.def456"
    other = final.parent / ".other.staging.1.x"
    for p in (stale, live, other):
        p.mkdir()

    @configuration.command
    def main():
        output.atomic_write_text(output.results_dir("demo", False) / "a.txt", "x\n")
        return 0
    assert main() == 0
    assert not stale.exists() and live.is_dir() and other.is_dir()
    assert (final / "a.txt").read_text() == "x\n"
