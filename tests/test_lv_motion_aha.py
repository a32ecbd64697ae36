"""The AHA 17-segment model and bull's eye of studies.lv_motion.aha and the cardiac-frame strain projection
(meshfree.fields.frame_strains) on the LV phantom."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.patches import Wedge  # noqa: E402

from meshfree.scene.lv import LVGeometry, cap_volume  # noqa: E402
from meshfree.fields import frame_strains  # noqa: E402
from studies.lv_motion import aha  # noqa: E402


@pytest.fixture(scope="module")
def lv():
    return LVGeometry(scale=2.5, mesh_size=8.0)          # 326 vertices, 929 tetrahedra


@pytest.fixture(scope="module")
def quadrature(lv):
    return lv.cell_quadrature(2)


def _membership(geometry, points):
    """(m, 17) booleans: whether each point satisfies each segment's definition, written from the
    convention directly (ring z limits and azimuth spans), independently of aha.segments."""
    b_endo, base_z = geometry.endo_axes[1], geometry.base_z
    length = base_z + b_endo
    z = points[:, 2]
    phi = np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360.0
    rings = [(z >= base_z - length / 3, 6, 1),
             ((z >= base_z - 2 * length / 3) & (z < base_z - length / 3), 6, 7),
             ((z >= -b_endo) & (z < base_z - 2 * length / 3), 4, 13)]
    member = np.zeros((len(points), 17), dtype=bool)
    for in_ring, count, first in rings:
        width = 360.0 / count
        for j in range(count):
            lo = (width * j - width / 2) % 360.0
            hi = lo + width
            inside = ((phi >= lo) & (phi < hi)) | ((phi + 360.0 >= lo) & (phi + 360.0 < hi))
            member[:, first - 1 + j] = in_ring & inside
    member[:, 16] = z < -b_endo
    return member


def _slab(geometry, lo, hi):
    """Analytic volume of the shell between the planes z = lo and z = hi."""
    (a0, b0), (a1, b1) = geometry.endo_axes, geometry.epi_axes
    return (cap_volume(a1, b1, hi) - cap_volume(a1, b1, lo)) - (cap_volume(a0, b0, hi) - cap_volume(a0, b0, lo))


def _ring_volumes(geometry, seg, weights):
    vol = np.bincount(seg, weights=weights, minlength=18)[1:]
    z_bm, z_ma, z_apex = aha.ring_limits(geometry)
    a1, b1 = geometry.epi_axes
    exact = {"basal": _slab(geometry, z_bm, geometry.base_z), "mid": _slab(geometry, z_ma, z_bm),
             "apical": _slab(geometry, z_apex, z_ma), "apex": cap_volume(a1, b1, z_apex)}
    return vol, exact


def test_ring_limits(lv):
    z_bm, z_ma, z_apex = aha.ring_limits(lv)
    # L = 12.5 + 42.5 = 55 mm
    assert z_bm == pytest.approx(12.5 - 55 / 3, abs=1e-12)
    assert z_ma == pytest.approx(12.5 - 110 / 3, abs=1e-12)
    assert z_apex == -42.5


@pytest.mark.parametrize("which", ["vertices", "quadrature"])
def test_every_point_in_exactly_one_segment(lv, quadrature, which):
    points = lv.vertices if which == "vertices" else quadrature[0]
    seg = aha.segments(lv, points)
    assert seg.shape == (len(points),)
    assert np.issubdtype(seg.dtype, np.integer)
    assert seg.min() >= 1 and seg.max() <= 17
    member = _membership(lv, points)
    np.testing.assert_array_equal(member.sum(axis=1), 1)
    np.testing.assert_array_equal(np.argmax(member, axis=1) + 1, seg)
    if which == "quadrature":
        counts = np.bincount(seg, minlength=18)[1:]
        assert (counts > 0).all(), counts


def test_segment_volumes(lv, quadrature):
    points, weights = quadrature
    seg = aha.segments(lv, points)
    vol, exact = _ring_volumes(lv, seg, weights)
    assert vol.sum() == pytest.approx(lv.measure, rel=1e-12)
    for name, members in aha.RINGS.items():
        v = vol[np.array(members) - 1]
        # equal by symmetry up to the mesh: measured largest deviation from the ring mean 2.1 % (basal),
        # 2.6 % (mid), 1.1 % (apical) at mesh_size 8
        assert np.abs(v / v.mean() - 1.0).max() < 0.03, (name, v)
        if name != "apex":
            # ring volume vs the exact shell slab: measured -0.26 % (basal), +0.22 % (mid), +0.31 % (apical)
            assert v.sum() == pytest.approx(exact[name], rel=0.01), name
    # the apex cap (7.5 mm thick, less than one 8 mm cell) is 16.6 % short of the exact cap at this mesh
    # size: the flat facets cut off the epicardial apex and cells straddling z = -b_endo give their
    # quadrature points to either side
    assert vol[16] == pytest.approx(exact["apex"] * (1 - 0.1665), rel=0.02)


def test_apex_cap_volume_on_the_default_mesh():
    lv = LVGeometry(scale=2.5)                             # default mesh_size 3.65 mm: 1776 vertices
    points, weights = lv.cell_quadrature(2)
    seg = aha.segments(lv, points)
    vol, exact = _ring_volumes(lv, seg, weights)
    assert vol.sum() == pytest.approx(lv.measure, rel=1e-12)
    # measured: basal -0.10 %, mid +0.16 %, apical -0.09 %, apex cap -2.73 %
    for name, members in aha.RINGS.items():
        bound = 0.035 if name == "apex" else 0.005
        assert vol[np.array(members) - 1].sum() == pytest.approx(exact[name], rel=bound), name


def _point(z, phi_deg, rho):
    phi = np.radians(phi_deg)
    return [rho * np.cos(phi), rho * np.sin(phi), z]


def test_segments_of_hand_picked_points(lv):
    z_bm, z_ma, z_apex = aha.ring_limits(lv)
    basal, mid, apical = 0.0, -15.0, -33.0
    cases = [
        (_point(basal, 10, 21), 1), (_point(basal, 50, 21), 2), (_point(basal, 335, 21), 1),
        (_point(basal, 29.9, 21), 1), (_point(basal, 30, 21), 2), (_point(basal, -30, 21), 1),
        (_point(basal, 180, 21), 4), (_point(basal, 300, 21), 6), (_point(basal, 329.9, 21), 6),
        (_point(lv.base_z + 1e-9, 0, 21), 1),                  # a rounding error above the base: basal
        (_point(z_bm, 0, 21), 1), (_point(z_bm - 1e-9, 0, 21), 7),
        (_point(mid, 100, 21), 9), (_point(mid, 0, 21), 7), (_point(mid, 200, 21), 10),
        (_point(mid, 359, 21), 7),
        (_point(z_ma, 100, 15), 9), (_point(z_ma - 1e-9, 100, 15), 14),
        (_point(apical, 100, 15), 14), (_point(apical, 10, 15), 13), (_point(apical, -45, 15), 13),
        (_point(apical, 45, 15), 14), (_point(apical, 180, 15), 15), (_point(apical, 260, 15), 16),
        (_point(z_apex, 30, 5), 13), (_point(z_apex - 1e-9, 30, 5), 17),
        ([0.0, 0.0, -46.0], 17), ([1.0, -2.0, -49.0], 17),
    ]
    points = np.array([c[0] for c in cases])
    expected = np.array([c[1] for c in cases])
    np.testing.assert_array_equal(aha.segments(lv, points), expected)


def test_segments_rejects_bad_shapes(lv):
    with pytest.raises(ValueError):
        aha.segments(lv, np.zeros(3))
    with pytest.raises(ValueError):
        aha.segments(lv, np.zeros((4, 2)))


def test_segment_means():
    seg = np.array([1, 1, 2, 17, 17, 5])
    values = np.array([1.0, 3.0, -2.0, 9.0, 9.0, 0.5])
    means = aha.segment_means(values, seg)
    assert means.shape == (17,)
    assert means[0] == 2.0 and means[1] == -2.0 and means[4] == 0.5
    assert np.isnan(means[16])                                  # excluded by default
    assert np.isnan(means[2]) and np.isnan(means[15])           # empty
    assert aha.segment_means(values, seg, exclude=())[16] == 9.0
    assert np.isnan(aha.segment_means(values, seg, exclude=(1, 17))[0])


def _wall_points(lv, n, seed):
    rng = np.random.default_rng(seed)
    a1, b1 = lv.epi_axes
    p = rng.uniform([-a1, -a1, -b1], [a1, a1, lv.base_z], size=(4 * n, 3))
    p = p[lv.contains(p)][:n]
    assert len(p) == n
    return p


def test_frame_strains_uniform_tensor(lv):
    p = _wall_points(lv, 200, seed=1)
    frame = lv.cardiac_frame(p)
    G = np.random.default_rng(2).normal(size=(3, 3))
    grad = np.broadcast_to(G, (len(p), 3, 3))
    got = frame_strains(frame, grad)
    # independently: rotate the whole (non-symmetrised) tensor into the frame and take its diagonal
    rotated = np.einsum("mik,ij,mjl->mkl", frame, G, frame)
    expected = np.diagonal(rotated, axis1=1, axis2=2)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13)
    # and point by point with the symmetric part
    E = 0.5 * (G + G.T)
    for m in range(0, len(p), 37):
        for k in range(3):
            a = frame[m, :, k]
            assert got[m, k] == pytest.approx(a @ E @ a, abs=1e-13)


def test_frame_strains_rigid_rotation_is_zero(lv):
    p = _wall_points(lv, 100, seed=3)
    frame = lv.cardiac_frame(p)
    W = np.random.default_rng(4).normal(size=(len(p), 3, 3))
    W = W - np.swapaxes(W, 1, 2)
    assert np.abs(frame_strains(frame, W)).max() < 1e-14


def _equator_points(n):
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + 0.1
    rho = np.linspace(18.0, 24.5, n)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), np.zeros(n)], axis=1)


def test_frame_strains_in_plane_stretch_at_the_equator(lv):
    p = _equator_points(24)
    s = 0.07
    grad = np.broadcast_to(s * np.diag([1.0, 1.0, 0.0]), (len(p), 3, 3))   # u = s (x, y, 0)
    e = frame_strains(lv.cardiac_frame(p), grad)
    np.testing.assert_allclose(e[:, 0], s, rtol=0, atol=1e-12)   # circumferential
    np.testing.assert_allclose(e[:, 1], 0.0, rtol=0, atol=1e-12)  # longitudinal (+z here)
    np.testing.assert_allclose(e[:, 2], s, rtol=0, atol=1e-12)   # radial (in-plane radial here)


def test_frame_strains_axial_stretch_at_the_equator(lv):
    p = _equator_points(24)
    s = -0.15
    grad = np.broadcast_to(s * np.diag([0.0, 0.0, 1.0]), (len(p), 3, 3))   # u = s (0, 0, z)
    e = frame_strains(lv.cardiac_frame(p), grad)
    np.testing.assert_allclose(e[:, 0], 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(e[:, 1], s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(e[:, 2], 0.0, rtol=0, atol=1e-12)


def test_frame_strains_rejects_bad_shapes():
    with pytest.raises(ValueError):
        frame_strains(np.zeros((2, 3, 3)), np.zeros((3, 3, 3)))


def test_bullseye():
    values = np.linspace(-0.2, 0.2, 17)
    values[5] = np.nan                                           # segment 6
    values[16] = np.nan                                          # segment 17
    fig, ax = plt.subplots()
    try:
        mappable = aha.bullseye(ax, values, title="test")
        wedges = [patch for patch in ax.patches if isinstance(patch, Wedge)]
        assert len(wedges) == 17
        by_segment = dict(zip(range(1, 18), wedges))             # drawn in segment order
        w1 = by_segment[1]
        assert (w1.r, w1.width, w1.theta1, w1.theta2) == (4.0, 1.0, -30.0, 30.0)
        w13 = by_segment[13]
        assert (w13.r, w13.width, w13.theta1, w13.theta2) == (2.0, 1.0, -45.0, 45.0)
        w9 = by_segment[9]
        assert (w9.r, w9.width, w9.theta1, w9.theta2) == (3.0, 1.0, 90.0, 150.0)
        assert by_segment[17].r == 1.0
        assert not np.allclose(by_segment[1].get_facecolor(), by_segment[12].get_facecolor())
        np.testing.assert_allclose(by_segment[6].get_facecolor(), (0.85, 0.85, 0.85, 1.0))
        texts = ax.texts
        assert len(texts) == 15                                   # no text on the two NaN segments
        positions = np.array([t.get_position() for t in texts])
        centre6 = 3.5 * np.array([np.cos(np.radians(300)), np.sin(np.radians(300))])
        assert np.hypot(*(positions - centre6).T).min() > 0.5
        assert np.hypot(*positions.T).min() > 0.5                  # nothing at the disc's centre
        finite = values[np.isfinite(values)]
        assert sorted(t.get_text() for t in texts) == sorted(f"{v:+.2f}" for v in finite)
        assert "-0.20" in {t.get_text() for t in texts}
        assert mappable.norm.vmin == -0.2 and mappable.norm.vmax == 0.2
        assert ax.get_title() == "test"
    finally:
        plt.close(fig)
