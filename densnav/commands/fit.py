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
from typing import Any

import numpy as np

from densnav import fit_report as fr
from densnav.commands.options import add_dictionary_option
from densnav_data.atomic import check_output_file
from densnav_data.dataset import CHUNK_ROWS, TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.jsonable import jsonable
from densnav_data.limits import check_memory
from estimation import diagnostics as diag
from estimation.bootstrap import bootstrap_dataset
from estimation.dictionaries import make_dictionary
from estimation.discrete import DiscreteEDMD
from estimation.distributed import fit_dask
from estimation.edmd import GeneratorEDMD
from estimation.episodes import finite_differences, pick_difference
from estimation.model import OperatorModel
from estimation.positions import positions_box

EPILOG = """\
examples:
  densnav fit datasets/velocity-robot.zarr --dictionary legendre:8 --out model.npz
  densnav fit data.zarr --dictionary monomial:8 --out model.npz --no-drift --json
  densnav fit logs.zarr --dictionary legendre:6 --out model.npz --derivatives backward
  densnav fit big.zarr --dictionary legendre:8 --out model.npz --scheduler tcp://10.0.0.5:8786
  densnav fit datasets/force-robot.zarr --dictionary legendre:3 --out model.npz --bootstrap 200
  densnav fit positions.zarr --dictionary legendre:3 --out model.npz --derivatives positions \\
      --velocity-bound 1.5

--derivatives: xdot (logged qvel), backward / central (finite differences of x inside
episodes; backward matches zero-order-hold logs sampled at the end of each hold), discrete
(bilinear discrete EDMD, generator by second-order inversion), auto (xdot when present, else
the difference scheme the dataset's sampling attributes call for), positions (a mechanical
system logged by its positions: the state (q, v) and its derivative from central differences of
q matched to the sampling convention; the velocity columns and xdot, if logged, are not used
and the report compares with the fit on them).
The last --holdout fraction of the episodes is held out for the diagnostics.
--bootstrap B resamples the training episodes B times (per-episode statistics, one pass) and
stores the replicates' vector fields in the model; the report gives the interval widths.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fit", help="estimate Koopman / PF generators from a dataset (generator EDMD)",
        description="Estimate control-affine Koopman / Perron-Frobenius generators from a "
        "trajectory dataset (generator EDMD with control) and write an operator model.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="trajectory dataset (zarr store)")
    add_dictionary_option(p, "legendre:8", "dictionary spec (default legendre:8)")
    p.add_argument("--out", required=True, help="operator-model file to write (.npz)")
    p.add_argument("--ridge", type=float, default=0.0, help="ridge on G/N (default 0)")
    p.add_argument("--no-drift", action="store_true",
                   help="known structure: no drift (L_0 = 0), fit input generators only")
    p.add_argument("--derivatives", default="auto",
                   choices=("auto", "xdot", "backward", "forward", "central", "discrete",
                            "positions"),
                   help="how x' is obtained: auto (default: logged xdot, else the difference "
                        "scheme the dataset's sampling calls for), xdot, backward / forward / "
                        "central differences, discrete (discrete-time EDMD), positions "
                        "(positions-only log of a mechanical robot); details below")
    p.add_argument("--velocity-bound", type=float, default=None, metavar="V",
                   help="--derivatives positions on a log of positions only: the velocity box "
                        "[-V, V] of the (q, v) fit")
    p.add_argument("--bootstrap", type=int, default=0, metavar="B",
                   help="episode bootstrap with B replicates: confidence intervals on the "
                        "vector fields, replicates stored in the model (default 0: none)")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the resampling (0)")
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
    if args.bootstrap and (args.bootstrap < 2 or mode == "discrete" or args.scheduler):
        raise DensnavError(
            f"--bootstrap {args.bootstrap}: needs B >= 2 and a generator fit without --scheduler "
            "(not --derivatives discrete)"
        )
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
        derivatives={"xdot": "xdot", "positions": "positions"}.get(mode, "finite_difference"),
        difference=mode if mode in ("backward", "forward", "central") else "auto",
        progress=progress,
    )
    if args.scheduler:
        fit_dask(est, ds, episodes=train, scheduler=args.scheduler)
    else:
        est.fit_dataset(ds, episodes=train)
    return est, mode


def _heldout_report(ds: TrajectoryDataset, held: np.ndarray, mode: str, est: Any,
                    dictionary: Any) -> dict[str, Any]:
    """Held-out one-step dPsi error and multistep state prediction error (empty without
    held-out episodes; positions-only fits: the dPsi error on their own samples, no multistep
    prediction of the logged rows)."""
    heldout: dict[str, Any] = {}
    if held.any():
        L = est.generators_
        eps = _heldout(ds, held)
        X = np.concatenate([e["x"] for e in eps])
        U = np.concatenate([e["u"] for e in eps])
        ends = np.cumsum([len(e["x"]) for e in eps])
        if mode == "positions":
            Xe, Ue, Xde, _, _ = est.samples(X, U, None, ends, ds.dt, ds.attrs)
            source = est.derivatives_
        elif ds.has_xdot:
            Xe, Ue, Xde = X, U, np.concatenate([e["xdot"] for e in eps])
            source = "xdot"
        else:
            source = mode if mode in ("backward", "forward", "central") else pick_difference(
                ds.attrs
            )
            Xe, Ue, Xde = finite_differences(X, U, ends, ds.dt, source)
        heldout["dpsi_relative_error"] = diag.dpsi_error(L, dictionary, Xe, Ue, Xde)
        heldout["dpsi_reference"] = source
        heldout["multistep"] = None if mode == "positions" else diag.multistep_error(
            L, dictionary, eps[:50], ds.dt, horizon=10)
    return heldout


def _dictionary(args: argparse.Namespace, ds: TrajectoryDataset) -> tuple[Any, Any]:
    """The dictionary and the box it is on: the dataset's box; for ``--derivatives positions``
    the (q, v) box (the dataset's own for a full-state log, else its positions times
    ``--velocity-bound``)."""
    box = ds.box
    if box is None:
        raise DensnavError(f"{args.dataset}: dataset has no domain box (attribute 'domain')")
    positions = args.derivatives == "positions"
    if positions:
        box = positions_box(box, ds.attrs.get("robot") or {}, args.velocity_bound)
    dictionary = make_dictionary(args.dictionary, box)
    if not positions and dictionary.n_dims != ds.n_state:
        raise DensnavError(
            f"{args.dataset}: state dimension {ds.n_state} does not match dictionary "
            f"{dictionary.spec} (dimension {dictionary.n_dims})"
        )
    return dictionary, box


def _comparisons(report: dict[str, Any], est: Any, ds: TrajectoryDataset, fit: tuple[Any, Any],
                 mode: str, train: np.ndarray, boot: Any) -> None:
    """The report's coverage, analytic-model errors, positions-vs-qvel and bootstrap parts
    (``fit``: the dictionary and its box)."""
    dictionary, box = fit
    report["coverage"] = fr.sample_coverage(ds, box, train)
    analytic = fr.analytic_errors(est.generators_, est.predict_fields, dictionary,
                                  ds.attrs.get("robot") or {}, ds.dt)
    report["analytic"] = analytic
    report["generator_error"] = analytic["generator_error"] if analytic else None
    report["field_error"] = analytic["field_error"] if analytic else None
    if analytic and "expected_lag_bias" in analytic:
        report["expected_lag_bias"] = analytic["expected_lag_bias"]
    report["positions_vs_qvel"] = (fr.positions_vs_xdot(est, ds, train)
                                   if mode == "positions" else None)
    report["bootstrap"] = boot.summary(est.fields_) if boot is not None else None


def check_fit_memory(dictionary: Any, ds: TrajectoryDataset) -> None:
    """Refuse a fit whose largest arrays exceed the memory limit (:mod:`densnav_data.limits`):
    per chunk of rows the dictionary values and derivatives, (rows, D, n + 2), and the Gram
    and cross-moment matrices of the D (m + 1) regressors, a few copies."""
    D, n, m = dictionary.n_features, ds.n_state, ds.n_inputs
    rows = min(ds.n_samples, CHUNK_ROWS)
    need = 8.0 * (rows * D * (n + 2) * (m + 1) + 4 * (D * (m + 1)) ** 2)
    check_memory(f"fit with {dictionary.spec} ({D:,} functions) on {ds.n_samples:,} samples",
                 need, "use a smaller --dictionary")


def fit_report(args: argparse.Namespace) -> dict[str, Any]:
    """Run the fit described by ``args``; write the model; return the report."""
    out = check_output_file(args.out, args.overwrite)
    t0 = time.perf_counter()
    ds = TrajectoryDataset.open(args.dataset)
    dictionary, box = _dictionary(args, ds)
    check_fit_memory(dictionary, ds)
    if ds.n_samples == 0:
        raise DensnavError(f"{args.dataset}: no samples to fit (0 committed episodes)")
    outside = warn_outside_box(ds)
    train, held = _split(ds.n_episodes, args.holdout)
    est, mode = _fit(args, ds, dictionary, train)
    fit_seconds = time.perf_counter() - t0
    boot = None
    if args.bootstrap:
        boot = bootstrap_dataset(est, ds, args.bootstrap, args.bootstrap_seed, episodes=train)

    L = est.generators_
    report: dict[str, Any] = {
        "dataset": str(args.dataset),
        "samples_outside_box": outside,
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
    report["heldout"] = _heldout_report(ds, held, mode, est, dictionary)
    report["spectrum"] = diag.spectrum(L)
    _comparisons(report, est, ds, (dictionary, box), mode, train, boot)
    model = OperatorModel.from_estimator(
        est,
        data={"dataset": str(args.dataset), "n_samples": report["samples"],
              "n_episodes": ds.n_episodes, "train_episodes": report["train_episodes"],
              "heldout_episodes": report["heldout_episodes"], "dt": ds.dt,
              "robot": ds.robot_name, "state_names": ds.state_names,
              "control_names": ds.control_names, "derivatives": est.derivatives_},
        diagnostics={k: report[k] for k in ("condition_number_G", "rank_G", "heldout", "spectrum",
                                            "generator_error", "field_error", "coverage",
                                            "positions_vs_qvel", "bootstrap")},
        settings={"dictionary": dictionary.spec, "ridge": args.ridge,
                  "fit_drift": not args.no_drift, "derivatives": args.derivatives,
                  "holdout": args.holdout, "scheduler": args.scheduler,
                  "velocity_bound": args.velocity_bound, "bootstrap": args.bootstrap,
                  "bootstrap_seed": args.bootstrap_seed},
    )
    model.bootstrap = boot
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
        p(f"  held-out: dPsi rel. error {h['dpsi_relative_error']:.3g} (vs {h['dpsi_reference']})"
          + (f", {ms['horizon_steps']}-step state prediction rel. error {ms['relative']:.3g}"
             f" (rmse {ms['rmse']:.3g})" if ms else ""))
    c = r.get("coverage")
    if c:
        p(f"  coverage: {c['occupied']:.1%} of {c['cells']} cells ({c['bins']} per axis) hold "
          f"a sample, {c['occupied_5']:.1%} at least 5")
    s = r["spectrum"]
    p(f"  drift spectrum: max Re {s['drift_max_real']:.3g}")
    g = r.get("generator_error")
    if g:
        per = ", ".join(f"{v:.2e}" for v in g["per_operator"])
        p(f"  vs {g['reference']}: rel. error per L_j [{per}], overall {g['overall']:.2e}")
        f = r.get("field_error")
        if f:
            per = ", ".join(f"{v:.2e}" for v in f["per_field"])
            p(f"  vs {f['reference']}: vector fields f_j, RMS error over the box / RMS [{per}]")
        b = r.get("expected_lag_bias")
        if b:
            p(f"  actuator lag (tau = {b['time_constant']:g} s): expected bias "
              f"xdot {b['xdot']:.2e},"
              f" backward differences {b['backward']:.2e}")
    q = r.get("positions_vs_qvel")
    if q:
        per = ", ".join(f"{v:.2e}" for v in q["field_error"]["per_field"])
        p(f"  positions only vs the fit on the logged qvel: vector fields [{per}]")
    bs = r.get("bootstrap")
    if bs:
        per = ", ".join(f"{v:.3g}" for v in bs["halfwidth_rms"])
        p(f"  bootstrap ({bs['replicates']} episode resamples of {bs['episodes']}, seed "
          f"{bs['seed']}): {bs['level']:.0%} interval half-width, RMS over the box, per f_j "
          f"[{per}]")
    p(f"  {r['seconds']:.2f} s (fit {r['seconds_fit']:.2f} s)")


def warn_outside_box(ds: TrajectoryDataset) -> int:
    """Warn on stderr when samples lie outside the dataset's domain box (the dictionary is
    scaled to it: a polynomial grows fast outside); returns their count."""
    box = ds.box
    if box is None or ds.n_samples == 0:
        return 0
    outside = int((~box.contains(ds.x)).sum())
    if outside:
        print(f"densnav fit: warning: {outside:,} of {ds.n_samples:,} samples of {ds.path} lie "
              f"outside its domain box lo={list(box.lo)} hi={list(box.hi)} (noisy positions "
              "near the edge do this; a dictionary is scaled to the box): check the attribute "
              "'domain'", file=sys.stderr)
    return outside


def run(args: argparse.Namespace) -> int:
    report = fit_report(args)
    if args.json:
        sys.stdout.write(json.dumps(jsonable(report, "string"), sort_keys=True) + "\n")
    else:
        _print_report(report)
    return 0
