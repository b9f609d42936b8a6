"""The coarse-to-fine hierarchy of the chain program: coarser grids for every count, odd ones
keeping a cell centred on the axis midpoint, and a solve that does not depend on it."""

from __future__ import annotations

import numpy as np
import pytest

from densnav.benchmark import SUITE_DIR
from densnav_data.geometry import Box
from synthesis.actuation import analytic_operators
from synthesis.chain.build import build_chain
from synthesis.chain.grid import CellGrid
from synthesis.chain.solve import hierarchy, solve_chain
from synthesis.problem import NavigationProblem


def _box(n: int) -> Box:
    return Box(tuple([-1.0] * n), tuple([1.0] * n))


@pytest.mark.parametrize("shape", [(128, 128), (22, 22, 21, 21), (64, 33), (21, 21, 21, 21)])
def test_halved_at_least_doubles_every_spacing_and_keeps_the_midpoint_cell(shape):
    grid = CellGrid(_box(len(shape)), shape)
    coarse = grid.halved()
    assert coarse is not None
    assert np.all(coarse.h >= 2 * grid.h - 1e-15)
    for s, c in zip(shape, coarse.shape, strict=True):
        assert c == s // 2 if s % 2 == 0 else (c % 2 == 1 and c <= s / 2 and c >= s / 2 - 2)
    # an odd axis has a centre at its midpoint 0 on both grids (where v = 0 parks)
    for d, s in enumerate(shape):
        if s % 2:
            assert np.min(np.abs(coarse.axes()[d])) < 1e-12


def test_halved_refuses_counts_below_four():
    assert CellGrid(_box(2), (7, 64)).halved() is None  # 7 -> 3
    assert CellGrid(_box(2), (8, 8)).halved() is not None


def test_hierarchy_by_dimension():
    """2-D stops at 16 cells per axis, 3 and more dimensions at 6 (one coarse level of the 4-D
    suite grid)."""
    assert [g.shape for g in hierarchy(CellGrid(_box(2), (128, 128)))] == [
        (16, 16), (32, 32), (64, 64), (128, 128)]
    assert [g.shape for g in hierarchy(CellGrid(_box(4), (22, 22, 21, 21)))] == [
        (11, 11, 9, 9), (22, 22, 21, 21)]


def test_the_optimum_does_not_depend_on_the_warm_start():
    """Policy iteration is exact on every level: with or without the coarse level, the 4-D
    force chain reaches the same optimal value (to the solves' 1e-11 relative residual)."""
    problem = NavigationProblem.from_toml(SUITE_DIR / "force-example2.toml")
    fields = analytic_operators(problem).fields
    grid = CellGrid.from_cells(problem.box, [12, 12, 14, 14])

    def build(g: CellGrid):
        return build_chain(problem, fields, g, n_inputs=2, hold=0.1)

    warm = solve_chain(build, grid)
    cold = solve_chain(build, grid, coarse_to_fine=False)
    assert [lv.shape for lv in warm.levels] == [(6, 6, 7, 7), (12, 12, 14, 14)]
    assert len(cold.levels) == 1
    assert warm.evaluation.value == pytest.approx(cold.evaluation.value, rel=1e-9)
