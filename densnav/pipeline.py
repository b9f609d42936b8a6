"""The whole pipeline on one problem: dataset -> fit -> synthesise -> evaluate -> run folder.

``run_pipeline`` is what ``densnav demo`` runs on the default scenario, the paper's Example 2
(wide delta_0) on the velocity robot, from the shipped dataset ``datasets/velocity-robot.zarr``
(or a freshly collected one). The run folder holds::

    problem.toml      the problem (copied)
    model.npz         operator model (generator EDMD fit, artifact kind operator_model)
    controller.npz    recovered feedback (a policy artifact: synthesis.policies.load_policy)
    metrics.json      evaluation metrics (keys documented in the file and in metrics.METRIC_KEYS)
    recording.rrd     rerun recording with its blueprint (``densnav replay RUN_DIR``)
    figure.png        the paper's Fig. 1 for this controller
    pipeline.json     stage timings, settings and provenance
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from densnav.evaluation import evaluate, rollout_count
from densnav.metrics import is_run_folder
from densnav.paths import default_dataset_path, default_problem_path
from densnav_data.atomic import atomic_dir
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from sim.collect import collect as collect_data
from synthesis.concentration import synthesize_concentrated
from synthesis.methods import needs_clock, synthesize
from synthesis.problem import NavigationProblem
from synthesis.stabilization import stabilize
from synthesis.synthesizer import synthesize_paper


def fresh_run_dir(base: str | Path = "runs", prefix: str = "demo") -> Path:
    """A new, not yet existing folder ``base/prefix-YYYYmmdd-HHMMSS[-k]``."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(base)
    path = base / f"{prefix}-{stamp}"
    k = 1
    while path.exists():
        path = base / f"{prefix}-{stamp}-{k}"
        k += 1
    return path


PIPELINE_METHODS = ("chain", "clock", "paper", "concentrated")


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` produced."""

    run_dir: Path
    paths: dict[str, Path]
    metrics: dict[str, Any]
    timings: dict[str, float]
    evaluation: Any = None
    synthesis: Any = None
    settings: dict[str, Any] = field(default_factory=dict)


def _dataset(run_dir: Path, prob: NavigationProblem, dataset: str | Path | None,
             collect: bool, episodes: int, steps: int, seed: int, progress: bool,
             log: Callable[[str], None]) -> Path:
    """The trajectory dataset: a fresh MuJoCo collection into the run folder, or a given one
    (default the shipped ``datasets/velocity-robot.zarr``)."""
    if collect:
        ds_path = run_dir / "dataset.zarr"
        log(f"[1/4] collecting {episodes} episodes x {steps} steps -> {ds_path}")
        collect_data(ds_path, prob.robot, n_episodes=episodes, n_steps=steps, box=prob.box,
                     seed=seed, overwrite=True, progress=progress)
        return ds_path
    ds_path = Path(dataset) if dataset is not None else default_dataset_path()
    if not ds_path.exists():
        raise DensnavError(f"{ds_path}: dataset not found (pass --collect to collect one)")
    log(f"[1/4] dataset {ds_path}")
    return ds_path


def _fit(run_dir: Path, final: Path, ds: TrajectoryDataset, ds_path: Path, fit_dictionary: str,
         fit_drift: bool, progress: bool, log: Callable[[str], None]
         ) -> tuple[Any, dict[str, Any]]:
    """Generator EDMD on the dataset, ``model.npz`` written into ``run_dir`` (the staging
    folder of the run folder ``final``, whose path the operators record); the "fields"
    operators and the data summary recorded with the model."""
    log(f"[2/4] generator EDMD ({fit_dictionary}, drift {'fitted' if fit_drift else 'known = 0'})"
        f" on {ds.n_samples} samples / {ds.n_episodes} episodes")
    est = GeneratorEDMD(fit_dictionary, fit_drift=fit_drift,
                        derivatives="xdot" if ds.has_xdot else "finite_difference",
                        progress=progress).fit_dataset(ds)
    data_summary = {
        "path": str(_final_path(ds_path, run_dir, final)), "n_samples": int(ds.n_samples),
        "n_episodes": int(ds.n_episodes),
        "dt": float(ds.dt), "robot": ds.robot_name,
        "model_hash": (ds.attrs.get("robot") or {}).get("model_hash"),
        "seed": ds.attrs.get("seed"), "schema": ds.attrs.get("schema"),
    }
    model = OperatorModel.from_estimator(
        est, data=data_summary,
        settings={"dictionary": fit_dictionary, "fit_drift": fit_drift},
    )
    model.save(run_dir / "model.npz")
    model.path = str(final / "model.npz")  # where it will be once the run folder is complete
    return model.operators("fields"), data_summary


def _final_path(path: Path, run_dir: Path, final: Path) -> Path:
    """``path`` as it will be once the staging folder ``run_dir`` is renamed to ``final``."""
    try:
        return final / Path(path).relative_to(run_dir)
    except ValueError:
        return Path(path)


def _synthesize(prob: NavigationProblem, operators: Any, dictionary: str | None,
                solver: str | None, method: str, log: Callable[[str], None]
                ) -> tuple[Any, str | None, str | None]:
    """The problem's stabilising mechanism when it names one, else ``method``; the result,
    the synthesis dictionary (paper methods) and the solver."""
    if method not in PIPELINE_METHODS:
        raise DensnavError(f"method {method!r}: expected one of {', '.join(PIPELINE_METHODS)}")
    kind = str(prob.stabilization.get("kind", "none"))
    syn_dict = dictionary or prob.synthesis.get("dictionary")
    if method == "clock" or (method == "chain" and needs_clock(prob)):
        log("[3/4] synthesis (clock program: u(x, t))")
        return synthesize(prob, operators, method="clock"), None, None
    if method == "chain" and kind == "none":
        log(f"[3/4] synthesis (chain program{f', solver {solver}' if solver else ''})")
        return synthesize(prob, operators, method="chain",
                          **({"solver": solver} if solver else {})), None, solver
    syn_solver = solver or prob.synthesis.get("solver", "highs")
    log(f"[3/4] synthesis ({method if kind == 'none' else 'stabilized'}, "
        f"{syn_dict or 'default dictionary'}, {syn_solver}, stabilization {kind})")
    if kind != "none":  # the paper's stabilising mechanisms (absorbing set, alternating)
        return stabilize(prob, operators, syn_dict), syn_dict, syn_solver
    if method == "concentrated":
        syn = synthesize_concentrated(prob, operators, solver=syn_solver)
        return syn, syn.controller.dictionary.spec, syn_solver
    return (synthesize_paper(prob, operators, dictionary=syn_dict, solver=syn_solver), syn_dict,
            syn_solver)


def run_pipeline(
    out: str | Path,
    *,
    problem: str | Path | None = None,
    dataset: str | Path | None = None,
    collect: bool = False,
    collect_episodes: int = 300,
    collect_steps: int = 200,
    fit_dictionary: str = "legendre:8",
    fit_drift: bool = False,
    dictionary: str | None = None,
    solver: str | None = None,
    method: str = "chain",
    n_rollouts: int | None = None,
    horizon: float | None = None,
    control_dt: float | None = None,
    seed: int = 0,
    reference_rollouts: int = 200,
    progress: bool = True,
    log: Callable[[str], None] = print,
    overwrite: bool = False,
) -> PipelineResult:
    """Run dataset -> fit -> synthesise -> evaluate and write the run folder ``out``.

    Parameters
    ----------
    out
        Run folder, written atomically: built under a staging name beside it and renamed into
        place when complete (a failure or Ctrl-C leaves ``out`` as it was). An existing
        ``out`` is refused unless it is empty, or a run folder and ``overwrite``.
    problem
        Problem TOML (default the shipped ``example2-wide``).
    dataset
        Trajectory dataset (default the shipped ``datasets/velocity-robot.zarr``).
    collect
        Collect a fresh dataset into ``out/dataset.zarr`` instead (``collect_episodes`` x
        ``collect_steps`` periods, uniform excitation, seeded by ``seed``).
    fit_dictionary
        Estimation dictionary of the generator EDMD.
    fit_drift
        Fit a drift generator (default False: the velocity robot's known structure x' = u).
    dictionary, solver
        Synthesis dictionary and solver (default: the problem's ``[synthesis]`` section). A
        problem whose ``[stabilization]`` kind is not ``none`` is synthesised with
        ``synthesis.stabilization.stabilize`` instead of ``synthesize``.
    method
        ``"chain"`` (default): the exact occupancy program on a Markov-chain discretisation
        (:func:`synthesis.chain.synthesize.synthesize_chain`); ``"paper"``: the paper's program
        as printed on ``dictionary`` (legendre:8 for Example 2); ``"concentrated"``: the
        paper's program on a multi-resolution RBF dictionary refined on the objective's peaks
        (:func:`synthesis.concentration.synthesize_concentrated`).
    n_rollouts, horizon, control_dt, seed, reference_rollouts
        Evaluation settings (default: the problem's ``[evaluation]`` section, else 500 / 500 s /
        0.1 s).
    progress
        Progress bars.
    log
        Where stage messages go.
    overwrite
        Replace an existing run folder ``out``.
    """
    problem_path = Path(problem) if problem is not None else default_problem_path()
    prob = NavigationProblem.from_toml(problem_path)
    n_rollouts = rollout_count(n_rollouts, prob)  # checked before anything runs
    final = Path(out)
    with atomic_dir(final, overwrite=overwrite, is_ours=is_run_folder, what="a run folder"
                    ) as run_dir:
        res = _stages(run_dir, final, prob, problem_path, dataset=dataset, collect=collect,
                      collect_episodes=collect_episodes, collect_steps=collect_steps,
                      fit_dictionary=fit_dictionary, fit_drift=fit_drift,
                      dictionary=dictionary, solver=solver, method=method,
                      n_rollouts=n_rollouts, horizon=horizon, control_dt=control_dt, seed=seed,
                      reference_rollouts=reference_rollouts, progress=progress, log=log)
    res.paths = {k: _final_path(v, run_dir, final) for k, v in res.paths.items()}
    res.run_dir = final
    return res


def _stages(run_dir: Path, final: Path, prob: NavigationProblem, problem_path: Path, *,
            dataset: str | Path | None, collect: bool, collect_episodes: int, collect_steps: int,
            fit_dictionary: str, fit_drift: bool, dictionary: str | None, solver: str | None,
            method: str, n_rollouts: int | None, horizon: float | None,
            control_dt: float | None, seed: int, reference_rollouts: int, progress: bool,
            log: Callable[[str], None]) -> PipelineResult:
    """The four stages of :func:`run_pipeline`, writing into the staging folder ``run_dir``."""
    if method not in PIPELINE_METHODS:
        raise DensnavError(f"method {method!r}: expected one of {', '.join(PIPELINE_METHODS)}")
    timings: dict[str, float] = {}
    paths: dict[str, Path] = {}
    shutil.copyfile(problem_path, run_dir / "problem.toml")
    paths["problem"] = run_dir / "problem.toml"

    # 1. data
    t0 = time.perf_counter()
    ds_path = _dataset(run_dir, prob, dataset, collect, collect_episodes, collect_steps, seed,
                       progress, log)
    ds = TrajectoryDataset.open(ds_path)
    paths["dataset"] = ds_path
    timings["data"] = time.perf_counter() - t0

    # 2. fit
    t0 = time.perf_counter()
    operators, data_summary = _fit(run_dir, final, ds, ds_path, fit_dictionary, fit_drift,
                                   progress, log)
    paths["model"] = run_dir / "model.npz"
    timings["fit"] = time.perf_counter() - t0

    # 3. synthesise
    t0 = time.perf_counter()
    syn, syn_dict, syn_solver = _synthesize(prob, operators, dictionary, solver, method, log)
    controller = syn.controller
    controller.save(run_dir / "controller.npz")
    paths["controller"] = run_dir / "controller.npz"
    timings["synthesis"] = time.perf_counter() - t0
    log(f"      status {syn.status}, predicted objective {syn.objective_predicted:.6g} "
        f"({syn.solve_seconds:.2f} s)")

    # 4. evaluate
    t0 = time.perf_counter()
    n_rollouts = rollout_count(n_rollouts, prob)
    log(f"[4/4] MuJoCo closed loop: {n_rollouts} rollouts")
    result = evaluate(
        prob, controller, n_rollouts=n_rollouts, horizon=horizon, control_dt=control_dt,
        seed=seed, reference_rollouts=reference_rollouts, progress=progress,
    )
    timings["evaluate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds_record = _final_path(ds_path, run_dir, final)
    result.provenance["settings"].update({"dataset": str(ds_record),
                                          "fit_dictionary": fit_dictionary,
                                          "synthesis_dictionary": syn_dict, "solver": syn_solver})
    saved = result.save(run_dir, extra_properties={"dataset": data_summary})
    paths.update(saved)
    timings["write"] = time.perf_counter() - t0
    settings = {
        "problem": str(problem_path), "dataset": str(ds_record), "collect": collect,
        "fit_dictionary": fit_dictionary, "fit_drift": fit_drift, "dictionary": syn_dict,
        "solver": syn_solver, "method": method, "n_rollouts": n_rollouts, "seed": seed,
    }
    doc = {"timings_seconds": timings, "synthesis": syn.summary(),
           "provenance": provenance(**settings)}
    (run_dir / "pipeline.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    paths["pipeline"] = run_dir / "pipeline.json"
    return PipelineResult(run_dir=run_dir, paths=paths, metrics=result.metrics, timings=timings,
                          evaluation=result, synthesis=syn, settings=settings)
