"""Study configuration files: checked against the study's shipped config.toml, errors in one line naming
the file and the key (studies/config.py), and the study commands exit with status 2 and no traceback."""

import os
import pickle
import re
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from studies import config as configuration

REPO = Path(__file__).resolve().parents[1]
STUDIES = ["kalman", "fiber_fitting", "snake", "lv_tracking", "tradeoff", "extremes", "performance"]
PERF = REPO / "studies" / "performance" / "config.toml"


def _write(tmp_path, text, name="my.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _edited(tmp_path, old, new, study="performance"):
    text = (REPO / "studies" / study / "config.toml").read_text()
    assert old in text, old
    return _write(tmp_path, text.replace(old, new, 1))


def _error(path, **kw):
    with pytest.raises(configuration.ConfigError) as err:
        configuration.load(path, PERF, **kw)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(path)), message
    return message


@pytest.mark.parametrize("study", STUDIES)
def test_every_shipped_config_passes_its_own_check(tmp_path, study):
    """A copy of each study's config.toml (a different path, so the check runs) loads without error, as
    the same tables."""
    ref = REPO / "studies" / study / "config.toml"
    copy = _write(tmp_path, ref.read_text())
    cfg = configuration.load(copy, ref)
    assert cfg == tomllib.loads(ref.read_text())
    assert isinstance(cfg, configuration.Table)


def test_missing_key_wrong_kind_whole_number_and_list_items_are_named(tmp_path):
    assert _error(_edited(tmp_path, "spacings = [0.167, 0.1, 0.0625, 0.04, 0.035]",
                          "spacingz = [0.1]")).endswith("missing key scaling_3d.spacings")
    assert "key shape.points must be a number, got string '1e5'" in _error(
        _edited(tmp_path, "points = 100000", 'points = "1e5"'))
    assert "key repeats must be a whole number, got 2.5" in _error(_edited(tmp_path, "repeats = 5", "repeats = 2.5"))
    msg = _error(_edited(tmp_path, "spacings = [0.5, 0.25, 0.125]\nsplu", 'spacings = [0.5, "x"]\nsplu'))
    assert "key solvers.spacings[1] must be a number, got string 'x'" in msg
    msg = _error(_edited(tmp_path, 'layout = "grid" }', 'layout = 3 }'))
    assert re.search(r"key shape\.cases\[1\]\.layout must be a string, got number 3", msg), msg
    assert "not valid TOML" in _error(_write(tmp_path, "seed = = 4\n"))
    assert "cannot read" in _error(tmp_path / "absent.toml")


def test_optional_keys_and_alternatives(tmp_path):
    # [quick] keys, quick_* keys and a study's optional patterns may be left out; a number equal to a whole
    # number is accepted where the reference has an integer; unknown keys are not errors (open tables)
    text = PERF.read_text().replace("max_extrapolation = 10.0         # a target", "# (left out)", 1)
    text = text.replace("baseline_points = 300\n", "").replace("seed = 4", "seed = 4.0\nextra = 1")
    cfg = configuration.load(_write(tmp_path, text), PERF, optional=("accuracy.max_extrapolation",))
    assert "max_extrapolation" not in cfg["accuracy"] and "baseline_points" not in cfg["quick"]
    kalman = REPO / "studies" / "kalman" / "config.toml"
    alt = {"filter.process_noise": ("string", "number")}
    number = _write(tmp_path, kalman.read_text().replace('process_noise = "calibrate"', "process_noise = 1e-4"))
    assert configuration.load(number, kalman, alternatives=alt)["filter"]["process_noise"] == 1e-4
    boolean = _write(tmp_path, kalman.read_text().replace('process_noise = "calibrate"', "process_noise = true"))
    with pytest.raises(configuration.ConfigError, match="filter.process_noise must be a string or a number"):
        configuration.load(boolean, kalman, alternatives=alt)


def test_tables_name_a_missing_key_and_survive_pickling():
    cfg = configuration.load(PERF, PERF)
    with pytest.raises(configuration.ConfigError) as err:
        cfg["scaling"]["nope"]
    assert str(err.value) == f"{PERF}: missing key scaling.nope"
    assert cfg["shape"]["cases"][0].path == "shape.cases[0]"
    back = pickle.loads(pickle.dumps(cfg))                 # the extremes study sends its tables to workers
    assert back == cfg and back["scaling"].path == "scaling"
    with pytest.raises(configuration.ConfigError, match="missing key scaling.nope"):
        back["scaling"]["nope"]


# per study: a line of its config.toml and the dotted key it sets
REQUIRED = {"kalman": ("nx = 11", "plate.nx"), "fiber_fitting": ("size = [2.0, 1.0]", "domain.size"),
            "snake": ("shape = [128, 128]", "image.shape"), "lv_tracking": ("shape = [75, 75, 16]", "image.shape"),
            "tradeoff": ("timing_repeats = 3", "timing_repeats"),
            "extremes": ("cond_max_dofs = 2000", "cantilever.cond_max_dofs"),
            "performance": ("large_repeats = 3", "large_repeats")}


@pytest.mark.parametrize("study", STUDIES)
def test_study_command_with_a_broken_config_exits_2_in_one_line_and_writes_nothing(tmp_path, study):
    line, key = REQUIRED[study]
    bad = _edited(tmp_path, line, "renamed_" + line, study)            # the study's own key is missing
    out = REPO / "results" / "_quick" / study
    before = {f: f.stat().st_mtime_ns for f in out.rglob("*")} if out.exists() else {}
    p = subprocess.run([sys.executable, "-m", f"studies.{study}", "--quick", "--config", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr
    assert lines == [f"error: {bad}: missing key {key}"], p.stderr
    after = {f: f.stat().st_mtime_ns for f in out.rglob("*")} if out.exists() else {}
    assert after == before


def _run_study(study, *args):
    return subprocess.run([sys.executable, "-m", f"studies.{study}", "--quick", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("study,line,new,message", [
    ("snake", "blur_sigma = 1.5 ", "blur_sigma = nan ", "key image.blur_sigma must be a finite number, got nan"),
    ("snake", 'quick_names = ["circle"', 'quick_names = ["circel"', "key targets.quick_names[0] must be one of"),
    ("snake", "mu = 0.2", "mu = -0.2", "key gvf.mu must be > 0, got -0.2"),
    ("kalman", 'process_noise = "calibrate"', 'process_noise = "calibrat"',
     "key filter.process_noise must be one of 'calibrate', got 'calibrat'"),
    ("kalman", "process_noise = \"calibrate\"", "process_noise = -1.0", "key filter.process_noise must be >= 0"),
    ("kalman", "snr_db = 2.912", "snr_db = inf", "key measurement.snr_db must be a finite number, got inf"),
    # values that make an invalid scene: named by the configuration keys they come from
    ("kalman", "nu = 0.47 ", "nu = 0.7 ", "key material.nu: Poisson's ratio"),
    ("kalman", "spacing = 0.14285714285714285", "spacing = -0.14", "key plate.nx, plate.ny, plate.spacing:"),
    ("tradeoff", "quick_spacings = [4.0, 2.0]", "quick_spacings = [-1.0]",
     "key problems.cantilever.quick_spacings[0] must be > 0, got -1.0"),
    ("tradeoff", "[problems.kirsch]", "[problems.foo]", "key problems.foo: unknown problem"),
    ("tradeoff", "ri = 1.0\nro = 2.0\np = 10.0\nE = 1000.0\nnu = 0.3\nspacings = [0.4",
     "ri = 3.0\nro = 2.0\np = 10.0\nE = 1000.0\nnu = 0.3\nspacings = [0.4", "key problems.annulus.ri must be below"),
    ("tradeoff", '"efgm_dilation_1.5" = {dilation = 1.5}', '"efgm_dilation_1.5" = {dilatoin = 1.5}',
     "key configs.efgm_dilation_1.5.dilatoin: unknown override"),
    ("tradeoff", 'configs = ["efgm", "efgm_quadratic", "fem_p1", "fem_p2"]', 'configs = ["efgm", "efgm_typo"]',
     "key quick.configs[1]: 'efgm_typo' is not a configuration"),
    ("tradeoff", "timing_repeats = 3", "timing_repeats = 0", "key timing_repeats must be a whole number >= 1"),
    ("extremes", 'metric = "deviation"', 'metric = "deviation_l3"', "key penalty.metric must be one of 'deviation'"),
    ("extremes", "aspect = 4", "aspect = 0", "key quadrature.aspect must be > 0, got 0"),
    ("extremes", 'target = "circle"', 'target = "squircle"', "key snake_tau.target must be one of"),
    ("fiber_fitting", "band = 0.1", "band = -0.1", "key evaluation.band must be > 0, got -0.1"),
    ("fiber_fitting", 'straight = "1.0"', 'straight = "1.0 +"', "key interfaces.straight: cannot parse"),
    ("fiber_fitting", "quick_node_grids = [[4, 2], [8, 4]]", "quick_node_grids = []",
     "key sweep.quick_node_grids must not be empty"),
    ("performance", 'layout = "grid" }', 'layout = "hexagonal" }', "key shape.cases[1].layout must be one of"),
    ("performance", 'efgm_configs = {bimaterial = "efgm_interface"}', 'efgm_configs = {bimaterial = "efgm_x"}',
     "key problems.efgm_configs.bimaterial: 'efgm_x' is not a configuration"),
    ("performance", 'scene = "examples/cantilever.toml"', 'scene = "examples/nonexistent.toml"',
     "key scaling.scene: no such file"),
])
def test_values_the_kind_check_cannot_judge_are_named_before_any_work(tmp_path, study, line, new, message):
    """Values that pass the kind check but cannot be run (audits of 2026-12-22): each used to run on
    silently (NaN blur as no blur, an unknown target as the non-convex one), fail after the work with a
    traceback, or name a scene key instead of the configuration's; now one line naming the file and the
    key, exit 2, no output (the performance study's check is called directly: its start-up is slow)."""
    bad = _edited(tmp_path, line, new, study)
    if study == "performance":
        with pytest.raises(configuration.ConfigError) as err:
            from studies.performance.study import check_values
            check_values(configuration.load(bad, PERF, optional=("problems.efgm_configs.**",)))
        lines = [f"error: {err.value}"]
    else:
        out = REPO / "results" / "_quick" / study
        before = {f: f.stat().st_mtime_ns for f in out.rglob("*")} if out.exists() else {}
        p = _run_study(study, "--config", str(bad))
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
        assert ({f: f.stat().st_mtime_ns for f in out.rglob("*")} if out.exists() else {}) == before
    assert lines[0].startswith(f"error: {bad}: ") and message in lines[0], lines[0]


@pytest.mark.parametrize("study,option", [("kalman", "--seeds"), ("tradeoff", "--jobs"), ("extremes", "--jobs")])
def test_counts_below_one_are_usage_errors(study, option):
    p = _run_study(study, option, "0")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].endswith(f"argument {option}: expected a whole number >= 1, got 0")
    assert configuration.positive_int("3") == 3


def test_study_outputs_are_published_only_when_the_study_succeeds(tmp_path, monkeypatch):
    """A guarded main writes into a staging copy of its results folder: its files replace the results
    only when it returns 0; on an exception or a non-zero return the results stay as they were and no
    staging folder is left. The staging copy starts with the earlier results (a study may read them)."""
    from studies import output
    monkeypatch.setattr(output, "REPO", tmp_path)
    final = tmp_path / "results" / "_quick" / "demo"
    final.mkdir(parents=True)
    (final / "old.csv").write_text("old\n")

    def study(code, fail=False):
        @configuration.command
        def main():
            out = output.results_dir("demo", True)
            assert out != final and (out / "old.csv").read_text() == "old\n"
            output.write_csv(__import__("pandas").DataFrame({"a": [code]}), out / "table.csv")
            (out / "old.csv").write_text("rewritten\n")
            if fail:
                raise configuration.ConfigError("my.toml: key x must be a number")
            return code
        return main()

    assert study(1) == 1 and study(0, fail=True) == 2
    assert sorted(p.name for p in final.iterdir()) == ["old.csv"] and (final / "old.csv").read_text() == "old\n"
    assert study(0) == 0
    assert (final / "old.csv").read_text() == "rewritten\n" and (final / "table.csv").read_text() == "a\n0\n"
    assert sorted(p.name for p in final.parent.iterdir()) == ["demo"]          # no staging folder left
    assert output.results_dir("demo", True) == final                          # outside a study: the folder


def test_kalman_runs_with_one_backend(tmp_path, monkeypatch):
    """`--backend efgm` (or fem) used to fail in the figures (KeyError 'fem_mean') after writing five
    tables; now it runs, with that backend's tables and figures (written under tmp_path here)."""
    from studies import output
    from studies.kalman import study
    monkeypatch.setattr(output, "REPO", tmp_path)
    assert study.main(["--quick", "--seeds", "1", "--backend", "fem"]) == 0
    out = tmp_path / "results" / "_quick" / "kalman"
    table = __import__("pandas").read_csv(out / "table1.csv")
    assert "fem_mean" in table and "efgm_mean" not in table
    assert np.isfinite(table.fem_mean).all() and (out / "sensitivity_q.png").exists()


def test_staged_files_get_the_umask_mode_and_published_names_the_results_folder(tmp_path, monkeypatch):
    from studies import output
    monkeypatch.setattr(output, "REPO", tmp_path)
    seen = {}

    @configuration.command
    def main():
        out = output.results_dir("demo", True)
        output.atomic_write_text(out / "a.txt", "x\n")
        seen["published"] = output.published(out / "a.txt")
        return 0
    assert main() == 0
    final = tmp_path / "results" / "_quick" / "demo"
    assert seen["published"] == final / "a.txt"
    umask = os.umask(0)
    os.umask(umask)
    assert (final / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask          # not mkstemp's 0600


STUDY_SLEEPS = """
import sys, time
from studies import config as configuration, output
output.REPO = __import__("pathlib").Path(sys.argv[1])
@configuration.command
def main():
    out = output.results_dir("demo", True)
    output.atomic_write_text(out / "partial.csv", "a\\n")
    print("staged", flush=True)
    time.sleep(60)
    return 0
sys.exit(main())
"""


@pytest.mark.parametrize("sig,code,line", [(signal.SIGTERM, 143, "terminated: no results written"),
                                           (signal.SIGINT, 130, "interrupted: no results written")])
def test_a_terminated_or_interrupted_study_leaves_no_staging_folder(tmp_path, sig, code, line):
    p = subprocess.Popen([sys.executable, "-c", STUDY_SLEEPS, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "staged"
    assert any(x.name.startswith(".demo.staging.") for x in (tmp_path / "results" / "_quick").iterdir())
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code and err.strip().splitlines() == [line], err
    assert list((tmp_path / "results" / "_quick").iterdir()) == []
