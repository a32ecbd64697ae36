"""The geometric aggregation prototype of studies/performance/aggregation_3d.py (diagnostic, not the
library's solver): its prolongators reproduce the rigid-body modes exactly with orthonormal columns, the
box aggregation keeps every aggregate at least two points wide, and CG on it solves the 3D block."""

import numpy as np
import pytest

from meshfree import efgm
from studies.performance.aggregation_3d import (box_aggregates, compare, geometric_hierarchy, grid_indices,
                                                tentative_prolongator)


def grid(nx, ny, nz, h=0.5):
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    return ijk * h + np.array([1.0, -2.0, 0.5])


def test_box_aggregates_cover_the_grid_with_boxes_at_least_two_wide():
    """7 points per axis in boxes of 3: round(7/3) = 2 boxes of 4 and 3 points (the trailing point joins
    the previous box rather than standing alone)."""
    ijk = grid_indices(grid(7, 5, 2))
    agg, cells = box_aggregates(ijk, 3)
    assert cells.shape == (2 * 2 * 1, 3) and agg.max() + 1 == len(cells)
    for d, expect in ((0, [4, 3]), (1, [3, 2]), (2, [2])):
        widths = [len(np.unique(ijk[cells[agg][:, d] == c, d])) for c in range(cells[:, d].max() + 1)]
        assert widths == expect, (d, widths)


def test_tentative_prolongator_reproduces_rigid_modes_with_orthonormal_columns():
    """P @ B_coarse = B (the rigid-body modes lie in P's range) to 1e-12, P^T P = I, on two levels; an
    aggregate with fewer DOFs than modes is refused."""
    nodes = grid(8, 5, 4)
    B = efgm.rigid_body_modes(nodes).T
    agg, _ = box_aggregates(grid_indices(nodes), 3)
    P, Bc = tentative_prolongator(agg, B, 3)
    assert np.abs(P @ Bc - B).max() < 1e-12 * np.abs(B).max()
    assert np.abs((P.T @ P).toarray() - np.eye(P.shape[1])).max() < 1e-12
    levels = geometric_hierarchy(nodes, box=2, coarse_dofs=10)
    assert len(levels) >= 2 and levels[1].shape[0] == levels[0].shape[1]
    coarse = levels[1].T @ levels[1]
    assert np.abs(coarse.toarray() - np.eye(coarse.shape[0])).max() < 1e-12
    with pytest.raises(ValueError, match="fewer than the 6 modes"):
        tentative_prolongator(np.arange(len(nodes)), B, 3)          # one node (3 DOFs) per aggregate


def test_geometric_aggregation_solves_the_block_like_gamg():
    """examples/cantilever_3d.toml at h = 0.25 (1275 DOFs): CG on the box aggregation converges to GAMG's
    solution (1e-8) in no more iterations than GAMG plus 2 (measured 39 against 40)."""
    pytest.importorskip("petsc4py")
    out = compare(0.25, repeats=1)
    assert out["geometric"]["x"] is not None and out["gamg"]["x"] is not None
    assert out["difference"] < 1e-8
    assert out["geometric"]["iterations"] <= out["gamg"]["iterations"] + 2, out
