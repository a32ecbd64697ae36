"""results/REPORT.md reads in ten minutes: claims first, a short section per study, links that resolve."""

import json
import re
import shutil
from pathlib import Path

from studies import reproduce

ROOT = Path(__file__).resolve().parent.parent


def test_the_report_of_the_committed_results_is_short_and_its_links_resolve(tmp_path):
    shutil.copytree(ROOT / "results", tmp_path / "results", ignore=shutil.ignore_patterns("_quick", "_cache", ".*"))
    root = tmp_path / "results"
    reproduce.write_report(root, {}, False)
    text = (root / "REPORT.md").read_text()
    assert len(text.encode()) <= 40_000
    head = text.splitlines()[:40]
    assert "## Where the paper's claims hold" in head and any(line.startswith("| kalman |") for line in head)
    for target in re.findall(r"\]\(([^)]+)\)", text):
        assert (root / target).exists(), target
    for name in reproduce.STUDIES:
        if (root / name / "README.md").exists():
            assert f"({name}/README.md)" in text
    # no study table longer than the cut
    for block in text.split("\n\n"):
        if block.startswith("|"):
            assert block.count("\n") <= reproduce.MAX_TABLE_ROWS + 30   # the claims table has one row per claim


def test_lead_takes_the_first_paragraph_and_cuts_the_first_table():
    rows = "\n".join(f"| {k} | x |" for k in range(40))
    readme = f"# Title\n\nThe main message.\n\nMore prose.\n\n| a | b |\n|---|---|\n{rows}\n\nLater.\n"
    lead = reproduce.lead(readme)
    assert lead.startswith("The main message.") and "More prose" not in lead and "Later" not in lead
    assert lead.count("\n| ") == reproduce.MAX_TABLE_ROWS + 2 and "25 more rows" in lead


def test_reproduce_keeps_a_study_s_own_run_times(tmp_path):
    from studies.reproduce import record_seconds
    path = tmp_path / "runtime.json"
    path.write_text(json.dumps({"timings": {"check_s": 12.5}, "filter": [1, 2]}))
    record_seconds(path, 30.0)
    assert json.loads(path.read_text()) == {"timings": {"check_s": 12.5}, "filter": [1, 2], "seconds": 30.0}
    path.write_text("{broken")
    record_seconds(path, 7.0)
    assert json.loads(path.read_text()) == {"seconds": 7.0}


def test_reproduce_leaves_a_failed_study_s_results_alone(tmp_path, monkeypatch):
    import types
    folder = tmp_path / "snake"
    folder.mkdir()
    (folder / "runtime.json").write_text('{"seconds": 1.0}\n')
    monkeypatch.setattr(reproduce.importlib, "import_module", lambda name: types.SimpleNamespace(main=lambda argv: 1))
    monkeypatch.setattr(reproduce, "results_dir", lambda name, quick: tmp_path / name)
    monkeypatch.setattr(reproduce, "write_report", lambda root, ran, quick: None)
    assert reproduce.main(["--only", "snake"]) == 1
    assert (folder / "runtime.json").read_text() == '{"seconds": 1.0}\n'
