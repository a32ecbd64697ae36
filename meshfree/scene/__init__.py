"""The scene contract: what a problem is, independent of the method that solves it.

A scene (a TOML file, read as data: nothing in it runs) gives the geometry, the materials and their
regions, the loads, the essential conditions, an optional exact solution and the discretisation keys of
each backend. Both backends take a :class:`Scene` and nothing else. The modules:

================  ==================================================================================
``contract``      :class:`Scene` (reading, checking, overrides), :func:`apply_overrides`
``materials``     linear elastic laws (isotropic, transversely isotropic with fibres), Voigt algebra
``expressions``   the safe arithmetic of load, constraint and exact-solution expressions
``domain``        what every geometry kind offers (the base class), grid divisions
``geometry``      the analytic kinds: rectangle / box, annulus, spherical shell
``gmsh_files``    ``.geo`` / ``.msh`` files, checked before gmsh reads them, and their meshes
``lv``            the left-ventricle phantom (truncated ellipsoidal shell), its helix fibres and cardiac frame
``reference``     the reference of every scene key, generated from the parser (``mfbench keys``)
``quadrature``    Gauss rules on intervals, boxes and simplices, and cell grids
================  ==================================================================================

Public API (this package): :class:`Scene`, :func:`apply_overrides`, ``OVERRIDE_SHORTCUTS`` (the short
override names), :class:`Material`, :class:`Expression`, :class:`VectorField`, :func:`n_voigt` and
:func:`stiffness_at` (the material matrix at points, both backends).
"""

from .contract import OVERRIDE_SHORTCUTS, Scene, apply_overrides
from .expressions import Expression, VectorField
from .materials import Material, n_voigt, stiffness_at

__all__ = ["Scene", "apply_overrides", "OVERRIDE_SHORTCUTS", "Material", "Expression", "VectorField", "n_voigt",
           "stiffness_at"]
