"""The scene key reference is generated from the parser: the committed copy is current, every key the
parser accepts has a type and a meaning, and the defaults it lists are the ones a scene gets."""

from pathlib import Path

import pytest

import meshfree
from meshfree.cli import main
from meshfree.scene import reference

ROOT = Path(__file__).resolve().parents[1]


def test_the_committed_reference_is_what_the_parser_generates(capsys):
    assert main(["keys"]) == 0
    printed = capsys.readouterr().out
    assert printed == reference.markdown()
    assert (ROOT / "docs" / "scene_keys.md").read_text() == printed, \
        "docs/scene_keys.md is stale: regenerate it with `mfbench keys > docs/scene_keys.md`"


def test_every_table_of_the_parser_is_in_the_reference_with_a_meaning():
    rows = {r[0]: r for r in reference.key_rows()}
    assert len(rows) >= 75
    for key in ("discretization.efgm.dilation", "constraints[].alpha_factor", "materials[].fiber",
                "geometry.file", "exact.displacement", "solver.zero_energy_ratio", "dynamics.rayleigh"):
        assert rows[key][1] and rows[key][4], rows[key]
    assert all(r[4] for r in rows.values())


def test_a_key_without_a_meaning_or_a_type_stops_the_generator(monkeypatch):
    meaning = dict(reference.MEANING)
    del meaning["discretization.efgm.dilation"]
    monkeypatch.setattr(reference, "MEANING", meaning)
    with pytest.raises(KeyError, match="dilation"):
        reference.key_rows()
    monkeypatch.setattr(reference, "MEANING", dict(reference.MEANING, **{"solver.typo": "x"}))
    forms = dict(reference.FORMS)
    del forms["constraints[].components"]
    monkeypatch.setattr(reference, "FORMS", forms)
    with pytest.raises(KeyError, match="components"):
        reference.key_rows()


def test_listed_defaults_are_the_defaults_a_scene_gets():
    scene = meshfree.Scene.from_dict({
        "name": "d", "dim": 2, "geometry": {"kind": "rectangle", "origin": [0.0, 0.0], "size": [1.0, 1.0]},
        "materials": [{"model": "isotropic", "E": 1.0, "nu": 0.3}],
        "constraints": [{"boundary": "left"}], "discretization": {"spacing": 0.5}})
    values = {"discretization.efgm." + k: v for k, v in scene.discretization["efgm"].items() if k != "quadrature"}
    values.update({"discretization.efgm.quadrature." + k: v
                   for k, v in scene.discretization["efgm"]["quadrature"].items()})
    values.update({"discretization.fem." + k: v for k, v in scene.discretization["fem"].items()})
    values.update({"solver." + k: v for k, v in scene.solver.items()})
    values.update({"plane": scene.plane, "discretization.jitter": scene.discretization["jitter"],
                   "discretization.seed": scene.discretization["seed"]})
    rows = {r[0]: r for r in reference.key_rows()}
    checked = 0
    for key, value in values.items():
        listed = rows[key][2]
        assert listed == reference._fmt(value), (key, listed, value)
        checked += 1
    assert checked >= 20
