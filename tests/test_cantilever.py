"""Timoshenko cantilever (L = 48, D = 12, E = 3e7, nu = 0.3, P = 1000, plane stress), EFGM.

Documented rate for the linear basis, cubic spline weight, dilation 2.0, the paper's background cells
(m_c = sqrt(n_t) per direction on a square domain, square cells here) and n_Q = ceil(sqrt(m)) + 2:
energy-norm error ~ h^1.45 (measured 1.40-1.55 between h = 4 and 0.5; the asymptotic theory gives 1
for a linear basis, the pre-asymptotic range is faster), L2 error ~ h^2.7 (theory 2).
"""

import numpy as np
import pytest

from scenes import cantilever, with_constraint_method

import meshfree
from meshfree.exact import error_norms, timoshenko_cantilever
from meshfree.scene.geometry import Box

ENERGY_RATE = 1.45
SPACINGS = [2.0, 1.0, 0.5]


def errors(scene):
    u, stress = timoshenko_cantilever()
    c = scene.materials["all"].stiffness(None)
    S = np.linalg.inv(c)
    pts, w = Box([0.0, -6.0], [48.0, 12.0]).conforming_quadrature(0.5, 5)
    r = meshfree.solve(scene)
    e = error_norms(r, u, lambda p: stress(p) @ S.T, c, pts, w)
    tip = np.array([[48.0, 0.0]])
    e["tip"] = r.displacement(tip)[0, 1] / u(tip)[0, 1] - 1.0
    return e


@pytest.fixture(scope="module")
def lagrange_sweep():
    base = with_constraint_method(cantilever(), "lagrange")
    return [errors(base.with_overrides(spacing=h)) for h in SPACINGS]


def test_energy_rate_linear_basis(lagrange_sweep):
    en = [e["energy"] for e in lagrange_sweep]
    rate = np.polyfit(np.log(SPACINGS), np.log(en), 1)[0]
    assert abs(rate - ENERGY_RATE) < 0.15, rate
    assert en[-1] < 4e-3          # measured 3.06e-3 at h = 0.5


def test_l2_rate_linear_basis(lagrange_sweep):
    l2 = [e["l2"] for e in lagrange_sweep]
    rate = np.polyfit(np.log(SPACINGS), np.log(l2), 1)[0]
    assert rate > 2.0, rate       # at least the theoretical rate; measured 2.7
    assert l2[-1] < 3e-5          # measured 1.6e-5


def test_tip_deflection_finest(lagrange_sweep):
    assert abs(lagrange_sweep[-1]["tip"]) < 5e-3


def test_tip_deflection_penalty_paper_method():
    e = errors(cantilever(spacing=0.5))
    assert abs(e["tip"]) < 5e-3   # measured 2.4e-5 with alpha = 1e3 E/h
    assert e["energy"] < 4e-3


def test_literal_paper_cell_rule_fails_on_elongated_domain():
    """m_c = sqrt(n_t) cells in *each* direction on a 4:1 beam gives 4:1 cells with ~1 Gauss point
    per node spacing along the beam: the error grows under refinement. Kept as a documented finding."""
    en = [errors(cantilever(spacing=h, quadrature_cells="paper_literal"))["energy"] for h in (2.0, 1.0)]
    assert en[1] > en[0]
