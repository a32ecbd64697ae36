"""dolfinx FEM reference backend of the scene contract.

    import meshfree, fem_reference
    scene = meshfree.Scene.from_toml("examples/cantilever.toml")
    result = fem_reference.solve(scene, spacing=1.0)       # meshfree.results.Result, stats["backend"] == "fem"
    fem_reference.write_xdmf(result, "cantilever.xdmf")

See :mod:`fem_reference.model` (model, DOF layout, constraints), :mod:`fem_reference.meshing` (gmsh and
node-set meshes) and :mod:`fem_reference.compat` (the only place that knows dolfinx versions).
"""

from .model import FEMModel, discretize, estimate, solve, write_xdmf

__all__ = ["FEMModel", "discretize", "estimate", "solve", "write_xdmf"]
