"""``densnav fit``: estimate control-affine generators from a trajectory dataset.

Generator EDMD with control (estimation.edmd) over the dataset chunk by chunk (or over its
dask arrays on a ``dask.distributed`` scheduler), held-out diagnostics, and an operator-model
artifact (estimation.model) that ``densnav synthesize`` reads.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.jsonable import jsonable
from estimation import diagnostics as diag
from estimation.dictionaries import make_dictionary
from estimation.discrete import DiscreteEDMD
from estimation.distributed import fit_dask
from estimation.edmd import GeneratorEDMD, finite_differences, pick_difference
from estimation.model import OperatorModel

EPILOG = """\
examples:
  densnav fit datasets/velocity-robot.zarr --dictionary legendre:8 --out model.npz
  densnav fit data.zarr --dictionary monomial:8 --out model.npz --no-drift --json
  densnav fit logs.zarr --dictionary legendre:6 --out model.npz --derivatives backward
  densnav fit big.zarr --dictionary legendre:8 --out model.npz --scheduler tcp://10.0.0.5:8786

--derivatives: xdot (logged qvel), backward / central (finite differences of x inside
episodes; backward matches zero-order-hold logs sampled at the end of each hold), discrete
(bilinear discrete EDMD, generator by second-order inversion), auto (xdot when present, else
the difference scheme the dataset's sampling attributes call for).
The last --holdout fraction of the episodes is held out for the diagnostics.
"""

ANALYTIC_FOR_ROBOT = {"velocity": "analytic:single-integrator"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fit", help="estimate Koopman / PF generators from a dataset (generator EDMD)",
        description="Estimate control-affine Koopman / Perron-Frobenius generators from a "
        "trajectory dataset (generator EDMD with control) and write an operator model.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="trajectory dataset (zarr store)")
    p.add_argument("--dictionary", default="legendre:8",
                   help="dictionary spec: legendre:DEG (default legendre:8), monomial:DEG, "
                        "rbf:grid=K,width=W, ortho:<spec>")
    p.add_argument("--out", required=True, help="operator-model file to write (.npz)")
    p.add_argument("--ridge", type=float, default=0.0, help="ridge on G/N (default 0)")
    p.add_argument("--no-drift", action="store_true",
                   help="known structure: no drift (L_0 = 0), fit input generators only")
    p.add_argument("--derivatives", default="auto",
                   choices=("auto", "xdot", "backward", "forward", "central", "discrete"))
    p.add_argument("--holdout", type=float, default=0.1,
                   help="fraction of episodes held out for diagnostics (default 0.1)")
    p.add_argument("--scheduler", default=None,
                   help="dask.distributed scheduler address (tcp://HOST:PORT)")
    p.add_argument("--json", action="store_true", help="print the fit report as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run)


def _split(n_episodes: int, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    if not 0.0 <= fraction < 1.0:
        raise DensnavError(f"--holdout must be in [0, 1), got {fraction}")
    n_hold = int(round(fraction * n_episodes)) if n_episodes >= 2 else 0
    train = np.ones(n_episodes, dtype=bool)
    if n_hold:
        train[n_episodes - n_hold:] = False
    return train, ~train


def _heldout(ds, held: np.ndarray, max_rows: int = 200_000) -> list[dict[str, np.ndarray]]:
    out, rows = [], 0
    for k in np.flatnonzero(held):
        ep = ds.episode(int(k))
        out.append(ep)
        rows += len(ep["x"])
        if rows >= max_rows:
            break
    return out


def _fit(args: argparse.Namespace, ds: TrajectoryDataset, dictionary: Any, train: np.ndarray
         ) -> tuple[Any, str]:
    """The estimator ``--derivatives`` asks for, fitted on the training episodes (in process or
    on the ``--scheduler``); and the derivative mode it resolved to."""
    progress = not (args.quiet or args.json)
    mode = args.derivatives
    if mode == "xdot" and not ds.has_xdot:
        raise DensnavError(
            f"{args.dataset}: has no data/xdot; use --derivatives backward|forward|central|discrete"
        )
    if mode == "auto":
        mode = "xdot" if ds.has_xdot else pick_difference(ds.attrs)
    if mode == "discrete":
        est = DiscreteEDMD(dictionary, ridge=args.ridge, fit_drift=not args.no_drift,
                           progress=progress)
        if args.scheduler:
            raise DensnavError(
                "--scheduler supports xdot/backward/central derivatives, not discrete"
            )
        est.fit_dataset(ds, episodes=train)
        return est, mode
    est = GeneratorEDMD(
        dictionary, ridge=args.ridge, fit_drift=not args.no_drift,
        derivatives="xdot" if mode == "xdot" else "finite_difference",
        difference="auto" if mode == "xdot" else mode, progress=progress,
    )
    if args.scheduler:
        fit_dask(est, ds, episodes=train, scheduler=args.scheduler)
    else:
        est.fit_dataset(ds, episodes=train)
    return est, mode


def _heldout_report(ds: TrajectoryDataset, held: np.ndarray, mode: str, L: np.ndarray,
                    dictionary: Any) -> dict[str, Any]:
    """Held-out one-step dPsi error and multistep state prediction error (empty without
    held-out episodes)."""
    heldout: dict[str, Any] = {}
    if held.any():
        eps = _heldout(ds, held)
        X = np.concatenate([e["x"] for e in eps])
        U = np.concatenate([e["u"] for e in eps])
        ends = np.cumsum([len(e["x"]) for e in eps])
        if ds.has_xdot:
            Xe, Ue, Xde = X, U, np.concatenate([e["xdot"] for e in eps])
            source = "xdot"
        else:
            source = mode if mode in ("backward", "forward", "central") else pick_difference(
                ds.attrs
            )
            Xe, Ue, Xde = finite_differences(X, U, ends, ds.dt, source)
        heldout["dpsi_relative_error"] = diag.dpsi_error(L, dictionary, Xe, Ue, Xde)
        heldout["dpsi_reference"] = source
        heldout["multistep"] = diag.multistep_error(L, dictionary, eps[:50], ds.dt, horizon=10)
    return heldout


def fit_report(args: argparse.Namespace) -> dict[str, Any]:
    """Run the fit described by ``args``; write the model; return the report."""
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise DensnavError(f"{out}: already exists; pass --overwrite to replace it")
    t0 = time.perf_counter()
    ds = TrajectoryDataset.open(args.dataset)
    box = ds.box
    if box is None:
        raise DensnavError(f"{args.dataset}: dataset has no domain box (attribute 'domain')")
    dictionary = make_dictionary(args.dictionary, box)
    if dictionary.n_dims != ds.n_state:
        raise DensnavError(
            f"{args.dataset}: state dimension {ds.n_state} does not match dictionary "
            f"{dictionary.spec} (dimension {dictionary.n_dims})"
        )
    train, held = _split(ds.n_episodes, args.holdout)
    est, mode = _fit(args, ds, dictionary, train)
    fit_seconds = time.perf_counter() - t0

    L = est.generators_
    report: dict[str, Any] = {
        "dataset": str(args.dataset),
        "dictionary": dictionary.spec,
        "D": dictionary.n_features,
        "n_inputs": int(L.shape[0] - 1),
        "samples": int(est.n_samples_),
        "train_episodes": int(train.sum()),
        "heldout_episodes": int(held.sum()),
        "derivatives": est.derivatives_,
        "ridge": args.ridge,
        "fit_drift": not args.no_drift,
        "condition_number_G": float(est.condition_number_),
        "rank_G": int(est.rank_),
        "seconds_fit": fit_seconds,
    }
    heldout = _heldout_report(ds, held, mode, L, dictionary)
    report["heldout"] = heldout
    report["spectrum"] = diag.spectrum(L)
    analytic = ANALYTIC_FOR_ROBOT.get(ds.robot_name or "")
    if analytic and L.shape[0] - 1 == dictionary.n_dims:
        report["generator_error"] = diag.generator_error(L, dictionary, analytic)
        robot = ds.attrs.get("robot") or {}
        if robot.get("time_constant") and robot.get("timestep"):
            report["expected_lag_bias"] = diag.servo_lag_bias(
                robot["time_constant"], robot["timestep"], ds.dt
            )
    else:
        report["generator_error"] = None
    model = OperatorModel.from_estimator(
        est,
        data={"dataset": str(args.dataset), "n_samples": report["samples"],
              "n_episodes": ds.n_episodes, "train_episodes": report["train_episodes"],
              "heldout_episodes": report["heldout_episodes"], "dt": ds.dt,
              "robot": ds.robot_name, "state_names": ds.state_names,
              "control_names": ds.control_names, "derivatives": est.derivatives_},
        diagnostics={k: report[k] for k in ("condition_number_G", "rank_G", "heldout", "spectrum",
                                            "generator_error")},
        settings={"dictionary": dictionary.spec, "ridge": args.ridge,
                  "fit_drift": not args.no_drift, "derivatives": args.derivatives,
                  "holdout": args.holdout, "scheduler": args.scheduler},
    )
    model.save(out, overwrite=args.overwrite)
    report["out"] = str(out)
    report["seconds"] = time.perf_counter() - t0
    return report


def _print_report(r: dict[str, Any]) -> None:
    p = print
    p(f"fit {r['dataset']} -> {r['out']}")
    p(f"  dictionary {r['dictionary']} (D = {r['D']}), m = {r['n_inputs']}, derivatives "
      f"{r['derivatives']}, ridge {r['ridge']:g}, "
      f"drift {'fitted' if r['fit_drift'] else 'fixed 0'}")
    p(f"  samples {r['samples']} ({r['train_episodes']} episodes; {r['heldout_episodes']} held out)"
      f"  G: cond {r['condition_number_G']:.3g}, rank {r['rank_G']}")
    h = r.get("heldout") or {}
    if h:
        ms = h["multistep"]
        p(f"  held-out: dPsi rel. error {h['dpsi_relative_error']:.3g} (vs {h['dpsi_reference']}),"
          f" {ms['horizon_steps']}-step state prediction rel. error {ms['relative']:.3g}"
          f" (rmse {ms['rmse']:.3g})")
    s = r["spectrum"]
    p(f"  drift spectrum: max Re {s['drift_max_real']:.3g}")
    g = r.get("generator_error")
    if g:
        per = ", ".join(f"{v:.2e}" for v in g["per_operator"])
        p(f"  vs {g['reference']}: rel. error per L_j [{per}], overall {g['overall']:.2e}")
        b = r.get("expected_lag_bias")
        if b:
            p(f"  actuator lag (tau = {b['time_constant']:g} s): expected bias "
              f"xdot {b['xdot']:.2e},"
              f" backward differences {b['backward']:.2e}")
    p(f"  {r['seconds']:.2f} s (fit {r['seconds_fit']:.2f} s)")


def run(args: argparse.Namespace) -> int:
    report = fit_report(args)
    if args.json:
        sys.stdout.write(json.dumps(jsonable(report, "string"), sort_keys=True) + "\n")
    else:
        _print_report(report)
    return 0
