"""Every snippet of the README runs: TOML scenes load, Python blocks execute, mfbench commands exit 0 and
print what the README shows."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

import meshfree

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```(\w*)\n(.*?)```", README, re.S)


def test_the_readme_has_its_snippets():
    kinds = [k for k, _ in BLOCKS]
    assert kinds.count("toml") >= 1 and kinds.count("python") >= 1 and kinds.count("sh") >= 3


@pytest.mark.parametrize("text", [t for k, t in BLOCKS if k == "toml"])
def test_toml_snippets_are_valid_scenes(text, tmp_path):
    f = tmp_path / "scene.toml"
    f.write_text(text)
    scene = meshfree.Scene.from_toml(f)
    result = meshfree.solve(scene)
    assert result.displacement([48.0, 0.0])[0, 1] == pytest.approx(0.00890, rel=0.02)


@pytest.mark.parametrize("text", [t for k, t in BLOCKS if k == "python"])
def test_python_snippets_run(text, monkeypatch):
    monkeypatch.chdir(ROOT)
    exec(compile(text, "README.md", "exec"), {})


COMMANDS = [line.split("#")[0].strip() for k, t in BLOCKS if k == "sh" for line in t.splitlines()
            if line.startswith(".venv/bin/mfbench")]


@pytest.mark.parametrize("command", COMMANDS)
def test_mfbench_commands_run(command, tmp_path):
    args = command.split()[1:]
    args = [str(tmp_path / Path(a).name) if a.startswith("/tmp/") else a for a in args]
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", *args], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr


def test_the_output_the_readme_shows_is_what_solve_prints(tmp_path):
    shown = next(t for k, t in BLOCKS if k == "" and t.startswith("timoshenko_cantilever: efgm")).strip()
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", "solve", "examples/cantilever.toml", "--out",
                        str(tmp_path / "cantilever")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    # the same line but for the times, which vary
    times = re.compile(r"\d+\.\d+ s \([^)]*\)")
    assert times.sub("T", p.stdout.strip()).replace(str(tmp_path), "/tmp") == times.sub("T", shown)
