"""Derivatives from positions only (estimation.positions) on exact zero-order-hold solutions of
the double integrator, with and without damping."""

from __future__ import annotations

import numpy as np
import pytest

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.diagnostics import field_error
from estimation.edmd import GeneratorEDMD
from estimation.operators import double_integrator
from estimation.positions import position_differences, positions_box

BOX = Box((-1.0, -1.0, -1.5, -1.5), (1.0, 1.0, 1.5, 1.5))


def zoh_double_integrator(rng, episodes, steps, h, damping):
    """Exact ZOH samples of q'' = u - d q' at the end of each hold (end_of_hold rows)."""
    Q, U, ends = [], [], []
    a = np.exp(-damping * h)
    for _ in range(episodes):
        q, v = rng.uniform(-0.5, 0.5, 2), rng.uniform(-1, 1, 2)
        u = rng.uniform(-1, 1, (steps, 2))
        rows = np.empty((steps, 2))
        for k in range(steps):
            if damping == 0:
                q, v = q + v * h + u[k] * h * h / 2, v + u[k] * h
            else:
                vinf = u[k] / damping
                q, v = q + vinf * h + (v - vinf) * (1 - a) / damping, vinf + (v - vinf) * a
            rows[k] = q
        Q.append(rows)
        U.append(u)
        ends.append(steps * (len(ends) + 1))
    return np.vstack(Q), np.vstack(U), np.array(ends)


@pytest.mark.parametrize("spec", ["legendre:1", "legendre:2"])
@pytest.mark.parametrize("sampling", ["end_of_hold", "start_of_hold"])
def test_undamped_double_integrator_is_exact(spec, sampling):
    """Without damping the hat-kernel mean of q'' is exactly the mean input, and the kink in v
    only enters the state, which the regression of q' = v reproduces: exact to rounding."""
    Q, U, ends = zoh_double_integrator(np.random.default_rng(0), 60, 30, 0.05, 0.0)
    if sampling == "start_of_hold":  # the same trajectory, u_k logged at the start of its hold
        U = np.vstack([np.vstack([u[1:], u[-1:]]) for u in np.split(U, ends[:-1])])
    est = GeneratorEDMD(spec, box=BOX, derivatives="positions").fit(
        Q, U, episode_ends=ends, dt=0.05, attrs={"sampling": sampling})
    assert est.derivatives_ == f"positions:{sampling}"
    err = field_error(est.predict_fields, double_integrator(2, 0.0, 1.0), BOX)
    assert err["max"] <= 1e-12, err


def test_damped_double_integrator_is_second_order():
    """With damping the samples carry O(h) terms in du that average out: the fields' error is
    O(h^2), a factor 4 per halving of the hold (3..5.3 for the sampling noise)."""
    errs = []
    for h in (0.1, 0.05, 0.025):
        Q, U, ends = zoh_double_integrator(np.random.default_rng(1), 300, int(2 / h), h, 1.0)
        est = GeneratorEDMD("legendre:1", box=BOX, derivatives="positions").fit(
            Q, U, episode_ends=ends, dt=h, attrs={"sampling": "end_of_hold"})
        errs.append(field_error(est.predict_fields, double_integrator(2, 1.0, 1.0), BOX)["max"])
    assert errs[0] <= 2e-3
    for a, b in zip(errs, errs[1:], strict=False):
        assert 3.0 <= a / b <= 5.3, errs


def test_full_state_rows_use_their_positions_only():
    Q, U, ends = zoh_double_integrator(np.random.default_rng(2), 20, 20, 0.05, 0.0)
    X = np.hstack([Q, np.full_like(Q, 123.0)])  # velocity columns that must be ignored
    a = GeneratorEDMD("legendre:1", box=BOX, derivatives="positions").fit(
        X, U, episode_ends=ends, dt=0.05, attrs={"sampling": "end_of_hold"})
    b = GeneratorEDMD("legendre:1", box=BOX, derivatives="positions").fit(
        Q, U, episode_ends=ends, dt=0.05, attrs={"sampling": "end_of_hold"})
    np.testing.assert_array_equal(a.generators_, b.generators_)


def test_positions_errors_name_the_culprit():
    Q, U, ends = zoh_double_integrator(np.random.default_rng(3), 5, 2, 0.05, 0.0)
    with pytest.raises(DensnavError, match="episodes of >= 3 rows .* the longest has 2"):
        position_differences(Q, U, ends, 0.05)
    with pytest.raises(DensnavError, match="sampling must be one of end_of_hold"):
        position_differences(Q, U, ends, 0.05, "middle")
    with pytest.raises(DensnavError, match="dictionary dimension 4, rows of shape \\(10, 3\\)"):
        GeneratorEDMD("legendre:1", box=BOX, derivatives="positions").fit(
            np.zeros((10, 3)), U, episode_ends=ends, dt=0.05)
    with pytest.raises(DensnavError, match="give --velocity-bound V"):
        positions_box(Box.cube(2), None, None)
    assert positions_box(Box.cube(2), {"state_kind": "position"}, 1.5) == BOX
    assert positions_box(BOX, {"state_kind": "full"}, None) == BOX
