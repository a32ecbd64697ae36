"""meshfree: the scene contract, the element-free Galerkin (EFGM) backend, the linear solvers both
backends share, and backend-agnostic algorithms for meshfree cardiac image computing.

Quick start::

    import meshfree
    scene = meshfree.Scene.from_toml("examples/cantilever.toml")
    result = meshfree.solve(scene)
    result.displacement([[48.0, 0.0]])

Public API (this module): :class:`Scene`, :func:`solve`, :func:`discretize`, :func:`shape_functions`,
:class:`Result`, ``PHASES`` (the timing phases both backends report) and the errors :class:`SceneError`,
:class:`ExpressionError`, :class:`SingularMomentError`, :class:`NumericalError`.

The packages and modules:

=================  =================================================================================
``scene``          the scene contract: TOML scenes, geometry kinds, materials, expressions, gmsh files
``efgm``           the EFGM backend: MLS shape functions, quadrature, assembly, boundary terms
``solvers``        sparse direct and multigrid-preconditioned CG solvers and their checks (both backends)
``tracking``       state space and Kalman filtering / smoothing of a discretised model
``imaging``        synthetic images, gradient vector flow, snakes, segmentation measures
``fibers``         fibre-orientation fitting from sparse samples
``exact``          closed-form solutions for verification
``results``        :class:`Result` (the result schema of both backends), phase timers, memory
``fields``         stress, strain and von Mises fields, meshio / ParaView output
``trust``          the parameter ranges the method is verified in (warnings outside them)
``compare``        ``mfbench compare``: the speed-accuracy trade on a user's scene
``dryrun``         ``mfbench check``: sizes and memory before a solve
``cli``            the ``mfbench`` command
``provenance``     the record written beside every result
``errors``         the exceptions
=================  =================================================================================
"""

from .errors import ExpressionError, NumericalError, SceneError, SingularMomentError
from .scene import Scene
from .results import PHASES, Result

# the EFGM entry points load the backend on first use, so that importing the scene contract or the
# solvers (as fem_reference does) does not load the EFGM backend
_EFGM = ("discretize", "shape_functions", "solve")


def __getattr__(name):
    if name in _EFGM:
        from . import efgm
        return getattr(efgm, name)
    if not name.startswith("_"):              # a subpackage or module not imported yet: meshfree.efgm.solve
        import importlib
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def backend(name):
    """The backend module of ``name``: ``"efgm"`` (:mod:`meshfree.efgm`) or a name starting with ``"fem"``
    (``"fem"``, ``"fem_p1"``, ``"fem:2"``: :mod:`fem_reference`, the dolfinx backend, imported on first
    use). Both offer ``discretize(scene)`` and ``solve(scene)`` under the same scene contract."""
    if name == "efgm":
        from . import efgm
        return efgm
    if isinstance(name, str) and name.startswith("fem"):
        import fem_reference
        return fem_reference
    raise ValueError(f"unknown backend {name!r}: use efgm or fem")


def __dir__():
    return sorted(set(globals()) | set(_EFGM))

__all__ = ["Scene", "SceneError", "ExpressionError", "SingularMomentError", "NumericalError",
           "shape_functions", "discretize", "solve", "backend", "Result", "PHASES"]
