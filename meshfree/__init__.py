"""meshfree: the scene contract, the element-free Galerkin (EFGM) backend and backend-agnostic
algorithms for meshfree cardiac image computing (state space + Kalman, GVF snakes, fibre fitting).

Quick start::

    import meshfree
    scene = meshfree.Scene.from_toml("examples/cantilever.toml")
    result = meshfree.solve(scene)
    result.displacement([[48.0, 0.0]])
"""

from .errors import ExpressionError, NumericalError, SceneError, SingularMomentError
from .scene import Scene
from .mls import shape_functions
from .results import PHASES, Result
from .efgm import discretize, solve

__all__ = ["Scene", "SceneError", "ExpressionError", "SingularMomentError", "NumericalError",
           "shape_functions", "discretize", "solve", "Result", "PHASES"]
