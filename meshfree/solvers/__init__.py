"""Sparse linear solvers shared by both backends, and the checks that keep a wrong answer from passing.

:func:`solve_linear` is the one entry point: a direct solve (MUMPS through petsc4py, else SuperLU) or
CG preconditioned by multigrid (PETSc's GAMG, or geometric aggregation for wide 3D rows) with the
rigid-body modes as near-null space, a stall rule and a fallback to the direct solve; ``method="auto"``
picks by size. The modules:

================  ==================================================================================
``linear``        :func:`solve_linear`, :func:`solver_info` (the ``stats["solver"]`` record)
``direct``        MUMPS (LDL^T with its inertia, or LU) and SuperLU's inertia
``iterative``     CG + GAMG / aggregation: options, the give-up and stall rules, block copies
``aggregation``   the geometric aggregation hierarchy (cubes of node spacings, rigid-body modes)
``petsc``         scipy.sparse to PETSc, and one KSP solve
``checks``        the softest mode and its zero-energy ratio (under-integrated stiffness)
``rigid_body``    rigid-body modes and the check that constraints remove them
================  ==================================================================================

Public API (this package): :func:`solve_linear`, :func:`solver_info`; the direct solvers :func:`mumps_solve`,
:func:`superlu_inertia`; CG + multigrid :func:`amg_cg_solve`, :func:`cg_configure`, :func:`amg_options`,
:func:`give_up_test`, :func:`galerkin_operators`, :func:`aggregation_levels`, :func:`petsc_block_copies`,
:func:`set_rigid_body_near_null_space`, :func:`wide_3d`; PETSc :func:`petsc_aij`, :func:`petsc_solve`;
the checks :func:`softest_mode`, :func:`zero_energy_ratio`, :func:`rigid_body_modes`,
:func:`check_rigid_body_modes`.

The constants of the automatic choice (``AMG_MIN_NNZ``, ``AMG_MIN_NNZ_3D``, ``AMG_TRY_NNZ_3D``,
``CG_GIVE_UP_ITERATIONS``, ``CG_STALL_WINDOW``, ...) are public and documented where they are defined.
"""

from .linear import PETSC_MIN_SIZE, solve_linear, solver_info
from .direct import mumps_solve, superlu_inertia
from .iterative import (AMG_MIN_NNZ, AMG_MIN_NNZ_3D, AMG_OPTIONS, AMG_OPTIONS_3D, AMG_PC_WIDE_3D, AMG_TRY_NNZ_3D,
                        CG_GIVE_UP_ITERATIONS, CG_GIVE_UP_START, CG_GIVE_UP_WINDOW, CG_STALL_FACTOR,
                        CG_STALL_WINDOW, SMOOTHER_DROP, WIDE_ROWS_3D, aggregation_levels, amg_cg_solve,
                        amg_options, cg_configure, galerkin_operators, give_up_test, petsc_block_copies,
                        set_rigid_body_near_null_space, wide_3d)
from .petsc import petsc_aij, petsc_solve
from .checks import ZERO_ENERGY_RATIO, softest_mode, zero_energy_ratio
from .rigid_body import check_rigid_body_modes, rigid_body_modes

__all__ = ["solve_linear", "solver_info", "PETSC_MIN_SIZE", "mumps_solve", "superlu_inertia", "amg_cg_solve",
           "cg_configure", "amg_options", "give_up_test", "galerkin_operators", "aggregation_levels",
           "petsc_block_copies", "set_rigid_body_near_null_space", "wide_3d", "petsc_aij", "petsc_solve",
           "softest_mode", "zero_energy_ratio", "ZERO_ENERGY_RATIO", "rigid_body_modes", "check_rigid_body_modes",
           "AMG_MIN_NNZ", "AMG_MIN_NNZ_3D", "AMG_TRY_NNZ_3D", "AMG_OPTIONS", "AMG_OPTIONS_3D", "AMG_PC_WIDE_3D",
           "WIDE_ROWS_3D", "CG_GIVE_UP_ITERATIONS", "CG_GIVE_UP_START", "CG_GIVE_UP_WINDOW", "CG_STALL_WINDOW",
           "CG_STALL_FACTOR", "SMOOTHER_DROP"]
