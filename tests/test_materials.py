"""Material law (Eq. 26-32): rotation, symmetry, positive definiteness, isotropic limit, 2D reductions."""

import numpy as np
import pytest

from meshfree.scene import materials as mt


@pytest.fixture
def c0():
    return mt.transversely_isotropic_3d(75.0, 25.0, 0.47)


def test_rotation_round_trip(c0):
    for theta, phi in [(0.3, 0.0), (1.1, -0.4), (-2.0, 0.9)]:
        c = mt.rotate_stiffness(c0, theta, phi)[0]
        # rotating back: Q^T; for Q = Rz(t) Ry(-p) the inverse is Ry(p) Rz(-t)
        q = mt.fiber_rotation(theta, phi)[0]
        back = mt._tensor_to_voigt(np.einsum("ia,jb,kc,ld,ijkl->abcd", q, q, q, q, mt._voigt_to_tensor(c)))
        assert np.abs(back - c0).max() < 1e-12 * np.abs(c0).max()
    # in-plane: theta then -theta
    c = mt.rotate_stiffness(mt.rotate_stiffness(c0, 0.7)[0], -0.7)[0]
    assert np.abs(c - c0).max() < 1e-12 * np.abs(c0).max()


def test_symmetric_positive_definite(c0):
    thetas = np.linspace(-np.pi, np.pi, 13)
    c = mt.rotate_stiffness(c0, thetas, 0.3)
    assert np.abs(c - np.swapaxes(c, 1, 2)).max() < 1e-12 * np.abs(c).max()
    assert np.linalg.eigvalsh(c).min() > 0
    for plane in ("strain", "stress"):
        c2 = mt.reduce_2d(c, plane)
        assert np.abs(c2 - np.swapaxes(c2, 1, 2)).max() < 1e-12 * np.abs(c2).max()
        assert np.linalg.eigvalsh(c2).min() > 0


def test_equal_moduli_give_isotropic(c0):
    E, nu = 40.0, 0.3
    ti = mt.transversely_isotropic_3d(E, E, nu)
    iso = mt.isotropic_3d(E, nu)
    assert np.abs(ti - iso).max() < 1e-12 * E
    rotated = mt.rotate_stiffness(ti, 0.8, 0.5)[0]
    assert np.abs(rotated - iso).max() < 1e-12 * E


def test_matches_literal_paper_rotation_in_plane(c0):
    """Eq. 28 with Eq. 31 as printed agrees with the tensor rotation on the in-plane block
    (xx, yy, zz, xy); the printed (yz, zx) rows carry a sign garble that does not affect 2D."""
    for theta in (0.25, -0.785, 1.3):
        ours = mt.rotate_stiffness(c0, theta)[0]
        paper = mt.paper_rotation_inplane(c0, theta)
        assert np.abs(ours[:4, :4] - paper[:4, :4]).max() < 1e-12 * np.abs(c0).max()


def test_fibre_stiffness_along_fibre(c0):
    """Uniaxial stress along the fibre direction gives strain sigma/E_f along it."""
    theta = np.deg2rad(45.0)
    s = np.linalg.inv(mt.rotate_stiffness(c0, theta)[0])
    a = np.array([np.cos(theta), np.sin(theta), 0.0])
    sigma_t = np.outer(a, a)
    sig = np.array([sigma_t[0, 0], sigma_t[1, 1], sigma_t[2, 2], sigma_t[0, 1], sigma_t[1, 2], sigma_t[2, 0]])
    eps = s @ sig
    eps_t = np.array([[eps[0], eps[3] / 2, eps[5] / 2], [eps[3] / 2, eps[1], eps[4] / 2],
                      [eps[5] / 2, eps[4] / 2, eps[2]]])
    assert abs(a @ eps_t @ a - 1 / 75.0) < 1e-14


def test_plane_reductions_isotropic():
    E, nu = 10.0, 0.25
    ps = mt.reduce_2d(mt.isotropic_3d(E, nu), "stress")
    expected = E / (1 - nu ** 2) * np.array([[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu) / 2]])
    assert np.abs(ps - expected).max() < 1e-12 * E
