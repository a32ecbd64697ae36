"""The element-free Galerkin (EFGM) backend of the scene contract (Section II.B of the paper).

``discretize(scene)`` builds an :class:`EFGMModel` (nodes, influence domains, quadrature, K, f, the
essential-condition terms and, for dynamic scenes, M and C); ``solve(scene)`` solves the static problem
and returns a :class:`meshfree.results.Result`. The parts, one module each:

=================  =================================================================================
``backend``        the entry points: :func:`discretize`, :func:`solve`, the zero-energy check
``model``          :class:`EFGMModel` (shape functions at any point, the system), support sizes
``mls``            moving least squares shape functions (:func:`shape_functions`), adaptive supports
``neighbours``     the neighbour search on a cell grid (:class:`.neighbours.NodeGrid`)
``moments``        weights, bases and the small dense algebra of the moment matrices
``workers``        the worker threads of the shape functions and the assembly
``operators``      strain, traction and vector operators on shape-function matrices
``assembly``       the stiffness matrix K
``quadrature``     the volume quadrature (background cells, conforming, gmsh cells)
``boundary``       loads and essential conditions (penalty, Nitsche, Lagrange multipliers)
``interfaces``     Nitsche coupling of material interfaces under visibility
=================  =================================================================================

Public API (this package): :func:`discretize`, :func:`solve`, :func:`check_zero_energy`, :class:`EFGMModel`,
:func:`support_radii`, :func:`node_region_bits`; the shape functions :func:`shape_functions`,
:func:`adaptive_shape_functions`, :func:`adaptive_radii`, :func:`find_neighbours`, :func:`local_spacing`,
:func:`moment_condition`; the operators and K: :func:`stiffness_matrix`, :func:`strain_operator`,
:func:`vector_operator`, :func:`material_operator`, :func:`traction_operator`; the quadrature
:func:`domain_quadrature`, :func:`background_cells`; threads :func:`threads`, :func:`set_threads`,
:func:`using_threads`.

The linear solvers are :mod:`meshfree.solvers`, shared with the FEM reference.
"""

from .backend import check_zero_energy, discretize, solve
from .mls import adaptive_radii, adaptive_shape_functions, find_neighbours, local_spacing, moment_condition, \
    shape_functions
from .model import EFGMModel, node_region_bits, support_radii
from .assembly import stiffness_matrix
from .operators import material_operator, strain_operator, traction_operator, vector_operator
from .quadrature import background_cells, domain_quadrature
from .workers import set_threads, threads, using_threads

__all__ = ["discretize", "solve", "check_zero_energy", "EFGMModel", "support_radii", "node_region_bits",
           "shape_functions", "adaptive_shape_functions", "adaptive_radii", "find_neighbours", "local_spacing",
           "moment_condition", "stiffness_matrix", "strain_operator", "vector_operator", "material_operator",
           "traction_operator", "domain_quadrature", "background_cells", "threads", "set_threads", "using_threads"]
