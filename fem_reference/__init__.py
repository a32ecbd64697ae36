"""dolfinx FEM reference backend of the scene contract.

    import meshfree, fem_reference
    scene = meshfree.Scene.from_toml("examples/cantilever.toml")
    result = fem_reference.solve(scene, spacing=1.0)       # meshfree.results.Result, stats["backend"] == "fem"
    fem_reference.write_xdmf(result, "cantilever.xdmf")

See :mod:`fem_reference.model` (model, DOF layout, constraints), :mod:`fem_reference.meshing` (gmsh and
node-set meshes) and :mod:`fem_reference.compat` (the only place that knows dolfinx versions).

Public API: :func:`solve` (a static solve: :class:`meshfree.results.Result`), :func:`discretize`
(:class:`FEMModel`: K, f, constraints, M and C for dynamic scenes), :func:`estimate` (sizes and memory
before a solve, ``mfbench check``) and :func:`write_xdmf`. It depends on the scene contract, the result
schema, the trust ranges and the shared solvers of :mod:`meshfree`, never on the EFGM backend.
"""

from .model import FEMModel, discretize, estimate, solve, write_xdmf

__all__ = ["FEMModel", "discretize", "estimate", "solve", "write_xdmf"]
