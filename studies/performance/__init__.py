"""Performance benchmark: ``python -m studies.performance [--quick]`` or ``make bench``.

Shape functions per point (vectorised vs a per-point loop), stiffness assembly vs dolfinx P1 at equal
DOFs, linear solvers, time to accuracy on the Timoshenko cantilever, and cost per DOF with peak memory.
"""

from .study import main

__all__ = ["main"]
