"""The AHA 17-segment model on the truncated prolate ellipsoidal left ventricle of
:class:`meshfree.scene.lv.LVGeometry`, strain projection on its cardiac frame, and the bull's-eye plot.

Convention. The cavity runs along z from the endocardial apex z = -b_endo to the base plane z = base_z, a
length L = base_z + b_endo, cut into three rings of equal height:

* basal (segments 1-6): base_z - L/3 <= z (points a rounding error above the base plane count as basal);
* mid (segments 7-12): base_z - 2L/3 <= z < base_z - L/3;
* apical (segments 13-16): -b_endo <= z < base_z - 2L/3;
* apex cap (segment 17): z < -b_endo, the myocardium beyond the end of the cavity.

The azimuth phi = atan2(y, x) in degrees increases about +z (apex to base, right-handed), the direction
of the circumferential vector of :meth:`LVGeometry.cardiac_frame`. Basal and mid segment j (j = 0..5;
segments 1 + j and 7 + j) covers phi in [60 j - 30, 60 j + 30) (mod 360), centred at 60 j degrees; apical
segment 13 + j (j = 0..3) covers [90 j - 45, 90 j + 45), centred at 90 j degrees. Segments 1, 7 and 13 are
thus all centred on +x. The phantom has no right ventricle, so there is no septum to anchor the segments
to and the anatomical names (anterior, septal, ...) are not used: segments are known by number only.
"""

import numpy as np

N_SEGMENTS = 17
# segment numbers of each ring, base to apex
RINGS = {
    "basal": tuple(range(1, 7)),
    "mid": tuple(range(7, 13)),
    "apical": tuple(range(13, 17)),
    "apex": (17,),
}
# (first segment, number of segments) of the three azimuthally divided rings
_RING_LAYOUT = (("basal", 1, 6), ("mid", 7, 6), ("apical", 13, 4))
# bull's-eye radii (inner, outer) per ring: base outermost
_RADII = {"apex": (0.0, 1.0), "apical": (1.0, 2.0), "mid": (2.0, 3.0), "basal": (3.0, 4.0)}
STRAIN_NAMES = ("circumferential", "longitudinal", "radial")


def ring_limits(geometry):
    """The z limits of the rings: (z_basal_mid, z_mid_apical, z_apex) = (base_z - L/3, base_z - 2L/3,
    -b_endo), with L = base_z + b_endo."""
    b_endo = float(geometry.endo_axes[1])
    base_z = float(geometry.base_z)
    length = base_z + b_endo
    return base_z - length / 3.0, base_z - 2.0 * length / 3.0, -b_endo


def segment_span(segment):
    """The azimuth span (start, end) in degrees of a segment 1..16 (start may be negative); (0, 360) for 17."""
    segment = int(segment)
    if segment == 17:
        return 0.0, 360.0
    for _, first, count in _RING_LAYOUT:
        if first <= segment < first + count:
            width = 360.0 / count
            j = segment - first
            return width * j - width / 2.0, width * j + width / 2.0
    raise ValueError(f"no AHA segment {segment}: segments are 1..17")


def ring_of(segment):
    """The ring name ('basal', 'mid', 'apical', 'apex') of a segment 1..17."""
    for name, members in RINGS.items():
        if int(segment) in members:
            return name
    raise ValueError(f"no AHA segment {segment}: segments are 1..17")


def segments(geometry, points):
    """AHA segment numbers (m,) int, 1..17, of points (m, 3) on ``geometry`` (see the module docstring)."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be an (m, 3) array, not shape {p.shape}")
    z_bm, z_ma, z_apex = ring_limits(geometry)
    z = p[:, 2]
    phi = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    out = np.full(len(p), 17, dtype=int)
    for (_, first, count), in_ring in zip(_RING_LAYOUT, (z >= z_bm, (z >= z_ma) & (z < z_bm),
                                                         (z >= z_apex) & (z < z_ma))):
        width = 360.0 / count
        # shift by half a segment so that segment j covers [0, width) after the shift, then wrap
        j = np.floor(np.mod(phi + width / 2.0, 360.0) / width).astype(int)
        j = np.minimum(j, count - 1)                   # mod may round to exactly 360 for tiny negative angles
        out[in_ring] = first + j[in_ring]
    return out


def segment_means(values, seg, exclude=(17,)):
    """Mean (17,) float of ``values`` (m,) over the points of each segment, ``seg`` (m,) their segment
    numbers (:func:`segments`); entry k - 1 is segment k. NaN for segments in ``exclude`` and for empty ones."""
    v = np.asarray(values, dtype=float).ravel()
    s = np.asarray(seg).ravel()
    if v.shape != s.shape:
        raise ValueError(f"values {v.shape} and segments {s.shape} differ in length")
    means = np.full(N_SEGMENTS, np.nan)
    excluded = {int(e) for e in exclude}
    for k in range(1, N_SEGMENTS + 1):
        if k in excluded:
            continue
        here = s == k
        if here.any():
            means[k - 1] = v[here].mean()
    return means


def bullseye(ax, values, title="", cmap="RdBu_r", vmin=None, vmax=None, fmt="{:+.2f}"):
    """Draw the 17-segment bull's eye of ``values`` (17,) (entry k - 1 for segment k) on the matplotlib
    Axes ``ax``: segment 17 the central disc (radius 1), the apical ring between radii 1 and 2, mid between
    2 and 3, basal between 3 and 4. Each wedge spans its segment's azimuths (angle 0 = +x, to the right,
    counterclockwise). Wedges are coloured by value (NaN: light grey, no text), the value written at the
    wedge's centre with ``fmt``. ``vmin``/``vmax`` default to a range symmetric about zero for a diverging
    map. Returns the :class:`matplotlib.cm.ScalarMappable` for a colorbar."""
    import matplotlib.cm
    import matplotlib.colors
    from matplotlib.patches import Wedge

    v = np.asarray(values, dtype=float).ravel()
    if v.shape != (N_SEGMENTS,):
        raise ValueError(f"values must have {N_SEGMENTS} entries, not {v.shape}")
    finite = v[np.isfinite(v)]
    if vmin is None or vmax is None:
        top = float(np.abs(finite).max()) if finite.size else 1.0
        top = top if top > 0 else 1.0
        vmin = -top if vmin is None else vmin
        vmax = top if vmax is None else vmax
    norm = matplotlib.colors.Normalize(vmin=vmin, vmax=vmax)
    colormap = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
    for k in range(1, N_SEGMENTS + 1):
        inner, outer = _RADII[ring_of(k)]
        start, end = segment_span(k)
        value = v[k - 1]
        colour = colormap(norm(value)) if np.isfinite(value) else (0.85, 0.85, 0.85, 1.0)
        ax.add_patch(Wedge((0.0, 0.0), outer, start, end, width=outer - inner, facecolor=colour,
                           edgecolor="black", linewidth=0.8))
        if np.isfinite(value):
            if k == 17:
                x, y = 0.0, 0.0
            else:
                r, mid = 0.5 * (inner + outer), np.radians(0.5 * (start + end))
                x, y = r * np.cos(mid), r * np.sin(mid)
            ax.text(x, y, fmt.format(value), ha="center", va="center", fontsize=7)
    ax.set_xlim(-4.2, 4.2)
    ax.set_ylim(-4.2, 4.2)
    ax.set_aspect("equal")
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=colormap)
    mappable.set_array(finite)
    return mappable
