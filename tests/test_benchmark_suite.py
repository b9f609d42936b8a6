"""The benchmark suite (densnav/benchmark, `densnav bench`), reduced settings."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import cpu_hog

from densnav import benchmark as bs
from densnav.cli import main
from densnav_data.errors import DensnavError

# reduced configuration: few rollouts, a shorter horizon (the tail beyond it is accounted for),
# problems whose reference bound has a closed form (fast)
FAST = dict(n_rollouts=16, n_reference=6, horizon=120.0, control_dt=0.1, quiet=True)
PROBLEMS = ["example2-wide", "disk-probabilistic"]
BASELINES = ["proportional", "potential-field", "density-feedback", "reference"]
METHODS = ["densnav-model", *BASELINES]
DENSE_DICTIONARY = "ortho:rbf:grid=10,width=0.25"


def _run() -> bs.SuiteResult:
    """densnav's chain program (analytic fields) on Example 2, the baselines on both
    problems."""
    a = bs.run_suite(PROBLEMS[:1], METHODS, bs.SuiteSettings(**FAST))
    b = bs.run_suite(PROBLEMS[1:], BASELINES, bs.SuiteSettings(**FAST))
    return bs.SuiteResult(rows=a.rows + b.rows, trajectories={**a.trajectories, **b.trajectories},
                          problems={**a.problems, **b.problems}, settings=a.settings)


def _dense_run() -> list[dict]:
    """paper-model on the RBF dictionary whose LP the dense interior-point path answers
    after a crossover (the path that used to depend on a time budget)."""
    settings = bs.SuiteSettings(**FAST, dictionary=DENSE_DICTIONARY)
    return bs.run_suite(PROBLEMS[:1], ["paper-model"], settings).rows


@pytest.fixture(scope="module")
def run_twice():
    """The same runs twice, the second under a CPU hog (one busy loop per core)."""
    first = _run(), _dense_run()
    with cpu_hog():
        second = _run(), _dense_run()
    return first[0], second[0], first[1], second[1]


def test_suite_problems_parse_and_have_cards():
    names = [p.stem for p in bs.suite_problems()]
    assert set(names) >= {"example2-wide", "example2-narrow", "disk-hard", "disk-probabilistic",
                          "two-targets", "u-trap", "force-example2", "maze", "narrow-gap",
                          "mixed-obstacles", "close-start", "crossing-zone"}
    card = (bs.SUITE_DIR / "README.md").read_text()
    for name in names:
        problem = bs.load_problem(name)
        assert problem.name == name
        assert f"`{name}`" in card, f"no card for {name}"
    hard = bs.load_problem("disk-hard")
    assert [r.gamma for r in hard.unsafe] == [0.0]
    assert bs.load_problem("disk-probabilistic").unsafe[0].gamma > 0
    assert bs.load_problem("two-targets").max_order == 2
    assert bs.load_problem("force-example2").box.n == 4


@pytest.mark.slow
def test_table_is_reproducible_for_a_fixed_seed_under_load(run_twice, tmp_path):
    """Same seed, same figures but timings, the second run under a CPU hog: no algorithm
    choice and no sample count depends on elapsed time (docs/solvers.md)."""
    a, b, dense_a, dense_b = run_twice
    assert dense_a[0]["status"] == "ok"
    assert bs.comparable(dense_a) == bs.comparable(dense_b)
    assert [(r["problem"], r["method"]) for r in a.rows] == [
        (PROBLEMS[0], m) for m in METHODS] + [(PROBLEMS[1], m) for m in BASELINES]
    assert all(r["status"] == "ok" for r in a.rows), [r["status"] for r in a.rows]
    assert bs.comparable(a.rows) == bs.comparable(b.rows)  # same seed, same bits
    # the printed table differs at most in the solve-time column
    strip = [line.rsplit("  ", 1)[0] for line in a.table().splitlines()]
    assert strip == [line.rsplit("  ", 1)[0] for line in b.table().splitlines()]
    paths = bs.write_suite(a, tmp_path)
    doc = json.loads(paths["results"].read_text())
    assert doc["schema"] == "densnav.benchmark_suite"
    assert doc["provenance"]["settings"]["seed"] == 0
    assert len(doc["rows"]) == len(a.rows)
    assert paths["table"].read_text().strip() == a.table().strip()
    import matplotlib.image as mpimg

    for name in PROBLEMS:
        img = mpimg.imread(paths[f"figure:{name}"])
        assert img.shape[0] > 100 and img[..., :3].std() > 0.05  # not blank


@pytest.mark.slow
def test_every_method_starts_from_the_same_samples(run_twice):
    a = run_twice[0]
    for name, problem in a.problems.items():
        X0 = bs.initial_states(problem, FAST["n_rollouts"], 0)
        starts = [X[:, 0, :] for (p, _m), X in a.trajectories.items() if p == name]
        n_closed = len(METHODS if name == PROBLEMS[0] else BASELINES) - 1  # not the reference
        assert len(starts) == n_closed
        for S in starts:
            np.testing.assert_array_equal(S, X0[: S.shape[0]])


@pytest.mark.slow
def test_ratios_and_safety_figures_are_consistent(run_twice):
    a = run_twice[0]
    rows = {(r["problem"], r["method"]): r for r in a.rows}
    ref = rows[("example2-wide", "reference")]
    assert ref["optimality_ratio"] == pytest.approx(1.0)
    for (prob, method), r in rows.items():
        # J / J_ref is the mean objective on the reference's initial states over the reference
        assert r["optimality_ratio"] == pytest.approx(
            r["objective_on_reference_states"] / r["objective_reference"])
        if method != "reference" and r.get("safety_satisfied", True):
            # J_ref takes per state the best admissible rollout: no admissible method exceeds it
            assert r["optimality_ratio"] <= 1.0 + 1e-12, (prob, method)
    # saturated P-control is within 1% of the bound on Example 2 (the measured 99.6%),
    # and so is densnav's chain program, whose prediction is within 1 % of what it achieves
    assert rows[("example2-wide", "proportional")]["optimality_ratio"] > 0.99
    chain = rows[("example2-wide", "densnav-model")]
    assert chain["optimality_ratio"] > 0.99
    assert abs(chain["objective_relative_gap"]) < 0.01
    assert "safety_filter" not in chain["info"] and chain["info"]["cells"] == [128, 128]
    # probabilistic obstacle: P-control goes straight through it, the obstacle-aware ones do not
    p_row = rows[("disk-probabilistic", "proportional")]
    assert p_row["unsafe_entry_fraction"] > 0.9
    assert p_row["unsafe"][0]["occupation"] > p_row["unsafe"][0]["gamma"]
    for m in ("potential-field", "density-feedback"):
        assert rows[("disk-probabilistic", m)]["unsafe_entry_fraction"] == 0.0
        assert rows[("disk-probabilistic", m)]["unsafe"][0]["occupation"] == 0.0


@pytest.mark.slow
def test_reference_is_the_best_admissible_value_per_state():
    """On u-trap the open-loop optimiser starts from the chain's trajectories: J_ref per state is
    the best of its value and the admissible rollouts' (P-control goes through the U: not
    admissible), and densnav's chain feedback is within 1 % of it."""
    s = bs.SuiteSettings(**{**FAST, "n_rollouts": 12, "n_reference": 2, "horizon": 40.0},
                         cells=64)
    res = bs.run_suite(["u-trap"], ["densnav-model", "proportional", "proportional-barrier",
                                    "reference"], s)
    rows = {r["method"]: r for r in res.rows}
    chain, prop, ref = rows["densnav-model"], rows["proportional"], rows["reference"]
    assert chain["unsafe_entry_fraction"] == 0.0 and prop["unsafe_entry_fraction"] > 0.5
    assert set(ref["info"]["attained_by"]) == {"densnav-model", "proportional-barrier"}
    assert chain["optimality_ratio"] <= 1.0 + 1e-12
    assert ref["objective_mc"] >= ref["info"]["open_loop"] - 1e-12
    assert chain["optimality_ratio"] > 0.99  # the chain's feedback is near the best known
    text = res.table()
    assert "J_ref: open loop" in text and "trivial bound mass0 max b / lambda" in text


@pytest.mark.slow
def test_rk4_backend_and_registry_extension():
    calls = []

    @bs.register_method("zero")
    def _zero(problem, X0, ctx):
        calls.append(X0.shape)
        return bs.MethodOutcome(policy=lambda X, t: np.zeros((X.shape[0], 2)))

    try:
        s = bs.SuiteSettings(**{**FAST, "backend": "rk4"})
        res = bs.run_suite(["example2-narrow"], ["zero", "proportional"], s)
    finally:
        bs.METHODS.pop("zero")
    assert calls == [(FAST["n_rollouts"], 2)]
    zero, prop = res.rows
    # standing still from x0: J = mass E[b(x0)] / lambda exactly (tail included)
    problem = res.problems["example2-narrow"]
    X0 = bs.initial_states(problem, FAST["n_rollouts"], 0)
    expect = problem.initial.mass * np.mean(problem.bases(X0)[:, 0]) / 0.01
    # trapezoid rule on e^{-lambda t}: relative error (dt lambda)^2 / 12 (eval's quadrature)
    dt_lam = FAST["control_dt"] * 0.01
    assert zero["objective_mc"] == pytest.approx(expect, rel=2 * dt_lam**2 / 12)
    assert prop["objective_mc"] > zero["objective_mc"]
    assert zero["optimality_ratio"] is None  # no reference requested


def test_cli_bench_writes_table_and_figures(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = main(["bench", "--problems", "example2-narrow", "--methods", "proportional", "reference",
               "--rollouts", "8", "--horizon", "60", "--out", str(out), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "example2-narrow" in text and "proportional" in text and "J/J_ref" in text
    assert (out / "table.txt").exists() and (out / "results.json").exists()
    assert (out / "figures" / "example2-narrow.png").stat().st_size > 10_000


def test_bad_input_is_one_line(tmp_path, capsys):
    with pytest.raises(DensnavError, match="unknown method"):
        bs.run_suite(["example2-wide"], ["nope"], bs.SuiteSettings(**FAST))
    with pytest.raises(DensnavError, match="no problem file 'nowhere'"):
        bs.load_problem("nowhere")
    rc = main(["bench", "--problems", "nowhere", "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]
    assert main(["bench", "--rollouts", "1", "--out", str(tmp_path)]) == 2


def test_registry_lists_the_methods_and_their_na_rows():
    assert {"densnav", "densnav-model", "densnav-fine", "paper", "reference"} <= set(
        bs.DEFAULT_METHODS)
    paper = ("paper-concentrated", "paper-absorbing")
    assert set(paper) <= set(bs.METHODS)
    ctx = bs.BenchContext(bs.SuiteSettings(**FAST))
    force, hard = bs.load_problem("force-example2"), bs.load_problem("disk-hard")
    for m in paper:  # decided before any fit or solve
        assert bs.METHODS[m](force, np.zeros((2, 4)), ctx).status.startswith("n/a:")
    skipped = bs.METHODS["paper-absorbing"](hard, np.zeros((2, 2)), ctx)
    assert "skipped by default" in skipped.status
    two = bs.load_problem("two-targets")
    assert "K = 1" in bs.METHODS["paper-absorbing"](two, np.zeros((2, 2)), ctx).status
    assert "skipped by default" in bs.METHODS["paper-concentrated"](two, np.zeros((2, 2)),
                                                                    ctx).status
