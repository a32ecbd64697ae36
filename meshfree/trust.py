"""Where the extremes study measured each method trustworthy, and the warnings a solve outside it records.

A solve outside these ranges is not an error: the answer may be fine for the user's purpose. Both backends
put the warnings in ``Result.stats["warnings"]`` (a list of one-line strings, empty when none apply), and
``mfbench solve`` prints each as a ``warning: ...`` line on stderr.
"""

# Volumetric locking. The largest Poisson's ratio up to which the relative energy error of the method stays
# within 0.02 (an absolute tolerance, the same for every method: 2 % of the exact solution's energy norm),
# either way, of its value at nu = 0.3 (plane strain cantilever, h = 2, exact constraints): the ``poisson``
# rows of results/extremes/ranges.csv, which tests/test_trust.py compares with this table. Plane stress does
# not lock (its in-plane stiffness stays bounded as nu -> 0.5); 3D is held to the plane strain limits, the
# same incompressibility constraint.
LOCKING_NU = {"efgm_linear": 0.4, "efgm_quadratic": 0.4999, "fem_p1": 0.3, "fem_p2": 0.499}
LOCKING_TOLERANCE = 0.02


def method_name(scene, backend):
    """The extremes study's name of the method a scene runs with on ``backend`` ("efgm" or "fem")."""
    if backend == "efgm":
        return f"efgm_{scene.discretization['efgm']['basis']}"
    return f"fem_p{scene.discretization['fem']['degree']}"


def locking_warnings(scene, backend):
    """One line per material whose Poisson's ratio lies above :data:`LOCKING_NU` for the method."""
    if scene.dim == 2 and scene.plane == "stress":
        return []
    method = method_name(scene, backend)
    limit = LOCKING_NU.get(method)
    if limit is None:
        return []
    found = []
    for region, material in scene.materials.items():
        nu = getattr(material, "nu", None)
        if nu is not None and nu > limit:
            where = "" if region in (None, "all") else f" (region {region})"
            found.append(f"nu = {nu:.10g}{where} lies above {limit:g}, the largest Poisson's ratio at which the "
                         f"extremes study measured {method} free of volumetric locking (energy error within "
                         f"{LOCKING_TOLERANCE:g} of its value at nu = 0.3): expect too stiff an answer")
    return found


def solve_warnings(scene, backend):
    """Every warning of :mod:`meshfree.trust` for a solve of ``scene`` on ``backend``."""
    return locking_warnings(scene, backend)
