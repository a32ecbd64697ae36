"""Rigid-body modes left free by the constraints are detected and named, on both backends.

The check (meshfree.solvers.rigid_body) compares each rigid-body mode's energy in the constrained system matrix
with its diagonal energy. Measured on the cantilever (spacing 2 and 4, linear and quadratic FEM): a fixed
mode's ratio is 5e-4 to 4e-2 (it scales with the constrained boundary's share of the dofs), a free mode's
0 to 1e-16. The tests below assert both ranges with a margin on each side of the threshold (1e-8).
"""


import numpy as np
import pytest

from scenes import cantilever, optional_fem

import meshfree
from meshfree.errors import NumericalError
from meshfree.solvers.rigid_body import FREE_MODE_RATIO, describe_mode, free_rigid_modes, rigid_body_modes

fem_reference = optional_fem()

needs_fem = pytest.mark.skipif(fem_reference is None, reason="dolfinx is not installed")
BACKENDS = [pytest.param("efgm", id="efgm"), pytest.param("fem", id="fem", marks=needs_fem)]


def _scene(constraints, load=("1000", "0"), spacing=4.0, **extra):
    raw = dict(cantilever().raw)
    raw["constraints"] = constraints
    raw["loads"] = [{"kind": "traction", "boundary": "right", "value": list(load)}]
    raw["discretization"] = dict(raw["discretization"], spacing=spacing, **extra)
    return meshfree.Scene.from_dict(raw)


def _constraint(boundary, components, method):
    c = {"boundary": boundary, "components": components, "value": [0.0] * len(components), "method": method}
    if method == "penalty":
        c["alpha_factor"] = 1e4
    return c


def _solve(backend, scene):
    return (meshfree.solve if backend == "efgm" else fem_reference.solve)(scene)


def _system(backend, scene):
    """(A, nodes, G) of the static system the check sees."""
    if backend == "efgm":
        model = meshfree.discretize(scene)
        with model.system_in_place() as (A, _):
            return A.copy(), model.nodes, model.G
    import scipy.sparse as sp
    model = fem_reference.discretize(scene)
    D = model.dirichlet_dofs
    G = sp.csr_matrix((np.ones(len(D)), (np.arange(len(D)), D)), shape=(len(D), model.dofs))
    return model.K + model.Kb, model.nodes, G


# (backend, method) pairs each backend supports: EFGM has no strong Dirichlet, FEM no multipliers
METHODS = ([("efgm", m) for m in ("penalty", "nitsche", "lagrange")]
           + [pytest.param("fem", m, marks=needs_fem, id=f"fem-{m}") for m in ("penalty", "nitsche", "dirichlet")])


@pytest.mark.parametrize("backend,method", METHODS)
def test_a_free_translation_is_refused_and_named(backend, method):
    """u_x fixed on the left edge only, an x load: the y translation is free (before, both backends
    returned an answer with exit 0, and the two differed by 100 %)."""
    scene = _scene([_constraint("left", [0], method)])
    with pytest.raises(NumericalError, match=r"translation in y is not constrained"):
        _solve(backend, scene)


@pytest.mark.parametrize("backend,method", METHODS)
def test_a_free_rotation_is_refused_with_its_fixed_point(backend, method):
    """u_y fixed on the left edge (x = 0), u_x on the bottom edge (y = -6): the rotation about the corner
    (0, -6) moves neither."""
    scene = _scene([_constraint("left", [1], method), _constraint("bottom", [0], method)], load=("0", "-1000"))
    with pytest.raises(NumericalError, match=r"rotation about the point \(0, -6\) is not constrained"):
        _solve(backend, scene)


@pytest.mark.parametrize("backend,method", METHODS)
def test_fixed_and_free_modes_lie_far_on_either_side_of_the_threshold(backend, method):
    fixed = _scene([_constraint("left", [0, 1], method)])
    A, nodes, G = _system(backend, fixed)
    R = rigid_body_modes(nodes)
    assert R.shape == (3, nodes.size)
    assert free_rigid_modes(A, nodes, G) == []
    ratios = [r for r, _ in free_rigid_modes(A, nodes, G, ratio=np.inf)]
    assert len(ratios) == 3 - (0 if method in ("penalty", "nitsche") else 3)   # multipliers remove all three
    if ratios:
        assert min(ratios) > 1e3 * FREE_MODE_RATIO              # measured 5e-4 .. 4e-2
    loose = _scene([_constraint("left", [0], method)])
    A, nodes, G = _system(backend, loose)
    free = free_rigid_modes(A, nodes, G)
    assert len(free) == 1
    assert free[0][0] < 1e-6 * FREE_MODE_RATIO                  # measured 0 .. 1e-16
    assert describe_mode(free[0][1], nodes) == "translation in y"


TIP_RANGE = {"efgm": (0.09, 0.115), "fem": (0.05, 0.115)}      # linear triangles at h = 4 are stiff


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_fully_constrained_scene_still_solves(backend):
    scene = _scene([_constraint("left", [0, 1], "penalty")], load=("0", "-1000"))
    result = _solve(backend, scene)
    tip = result.displacement(np.array([[48.0, 0.0]]))[0]
    # beam theory, clamped: P L^3 / (3 E I) + shear = 0.1024 + 0.0010 for the 12 000 N on the free end
    assert np.all(np.isfinite(result.U))
    assert TIP_RANGE[backend][0] < -tip[1] < TIP_RANGE[backend][1], tip


def test_describe_mode_names_translations_and_rotations_in_2d_and_3d():
    rng = np.random.default_rng(0)
    nodes = rng.uniform([0, -6], [48, 6], size=(200, 2))
    R = rigid_body_modes(nodes)
    norms = np.linalg.norm(R, axis=1)
    assert describe_mode([1, 0, 0], nodes) == "translation in x"
    assert describe_mode([0, -1, 0], nodes) == "translation in y"
    # a rotation about (10, 3): u = w (-(y - 3), x - 10) = w * rot_c + translation (w (cy - 3), w (10 - cx))
    c, w = nodes.mean(axis=0), 1e-3
    t = np.array([-w * (c[1] - 3.0), w * (c[0] - 10.0)])
    coefficients = np.array([t[0] * norms[0], t[1] * norms[1], w * norms[2]])
    assert describe_mode(coefficients, nodes) == "rotation about the point (10, 3)"
    nodes3 = rng.uniform(0, 1, size=(300, 3))
    R3 = rigid_body_modes(nodes3)
    n3 = np.linalg.norm(R3, axis=1)
    assert describe_mode(np.eye(6)[2] * n3[2], nodes3) == "translation in z"
    c3 = nodes3.mean(axis=0)
    # rotation about the z axis through (2, 0.5, *): the rigid motion w e_z x (p - (2, 0.5, 0))
    p0 = np.array([2.0, 0.5, 0.0])
    t3 = np.cross([0, 0, w], c3 - p0)
    coefficients3 = np.concatenate([t3 * n3[:3], [w * n3[3], 0, 0]])
    words = describe_mode(coefficients3, nodes3)
    assert words.startswith("rotation about the axis along z through (2, 0.5, ")
