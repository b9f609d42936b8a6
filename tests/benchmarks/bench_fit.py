"""Benchmark of the generator-EDMD fit (issue 3).

Prints one table: for N = 1e5 and 1e6 in-memory samples (and 1e7 rows from a zarr store through
dask, chunked), D = 45 (legendre:8) and 153 (legendre:16) in 2-D with m = 2 inputs, the wall and
CPU time (best of ``--repeat`` runs without tracemalloc) and peak memory (one more run under
tracemalloc: numpy allocations made during the call; the input arrays themselves are excluded)
of

* ``bare``: evaluating the dictionary plus one GEMM ``Psi^T Psi`` over the same rows, in chunks
  of 65536 rows (the baseline; same process, same run),
* ``fit``: ``GeneratorEDMD(d).fit`` (moment engine, estimation.statistics): the bilinear
  regression ``dPsi ~ L (w (x) Psi)``, ``w = (1, u)``: P = 3 D regressors,
* ``fit-direct``: the same fit with the generic BLAS engine (N = 1e5 only),
* ``pykoopman``: ``pykoopman 1.2.1`` ``Koopman(Polynomial(degree=8), EDMDc())`` on the SAME
  samples (saved to .npy and loaded before the clock starts), as discrete pairs
  ``(x, u, y = x + dt xdot)`` with dt = 0.05, run in a separate venv (``--pykoopman``; D = 45
  only). Same dictionary span (total degree 8 in 2-D, 45 functions), but EDMDc's model is
  LINEAR in u: ``Psi(y) ~ A Psi(x) + B u``, D + m = 47 regressors against our 3 D = 135, so it
  solves a smaller regression; it also evaluates Psi on y.

The summary below the table gives, per N, pykoopman / fit ratios of CPU time, wall time and peak
memory from this same run (targets of issue 3: >= 20x faster, <= 1/10 of the memory).

Run: ``python tests/benchmarks/bench_fit.py [--quick] [--no-1e7] [--repeat K] [--pykoopman PY]``.
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
os.environ.update(PINNED)  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from densnav_data.dataset import DatasetWriter, TrajectoryDataset  # noqa: E402
from densnav_data.geometry import Box  # noqa: E402
from estimation.dictionaries import make_dictionary  # noqa: E402
from estimation.distributed import fit_dask  # noqa: E402
from estimation.edmd import GeneratorEDMD  # noqa: E402

BOX = Box.cube(2)
CHUNK = 65536

DT = 0.05
PYKOOPMAN_SCRIPT = r"""
import json, sys, time, tracemalloc
import numpy as np
import pykoopman as pk
path, repeat, dt = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
X, U, Xd = (np.load(f"{path}/{k}.npy") for k in ("x", "u", "xdot"))
Y = X + dt * Xd  # exact discrete pairs of x' = u under a held input
best = {"seconds": float("inf"), "cpu": float("inf")}
def fit():
    model = pk.Koopman(observables=pk.observables.Polynomial(degree=8),
                       regressor=pk.regression.EDMDc())
    return model.fit(X, y=Y, u=U)
for r in range(repeat):  # times without tracemalloc, as for the densnav rows
    c = time.process_time()
    t = time.perf_counter()
    model = fit()
    best["seconds"] = min(best["seconds"], time.perf_counter() - t)
    best["cpu"] = min(best["cpu"], time.process_time() - c)
tracemalloc.start()
fit()
best["peak"] = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
best["n_observables"] = int(model.A.shape[0])
print(json.dumps(best))
"""


def measure(fn, repeat: int = 1):
    """(wall seconds, peak bytes, CPU seconds of this process) of fn().

    Times are the best of ``repeat`` runs WITHOUT tracemalloc (it charges every traced
    allocation, small views included, and would penalise code that makes many small arrays);
    the peak comes from one more run under tracemalloc.
    """
    sec = cpu = np.inf
    for _ in range(repeat):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        sec = min(sec, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return sec, peak, cpu


def data(N: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (N, 2))
    U = rng.uniform(-1, 1, (N, 2))
    return X, U, U.copy()  # x' = u: exact derivative data


def bare(d, X):
    S = np.zeros((d.n_features, d.n_features))
    for s in range(0, X.shape[0], CHUNK):
        P = d.eval(X[s:s + CHUNK])
        S += P.T @ P
    return S


def bare_dask(d, x):
    import dask

    def block(xb):
        P = d.eval(np.asarray(xb))
        return P.T @ P

    parts = [dask.delayed(block)(b) for b in x.to_delayed().ravel()]
    return dask.compute(dask.delayed(sum)(parts), scheduler="threads")[0]


def pykoopman_row(python: str, X, U, Xd, repeat: int):
    """pykoopman's fit on the same samples, in a subprocess (its own venv)."""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name, a in (("x", X), ("u", U), ("xdot", Xd)):
                np.save(Path(tmp) / f"{name}.npy", a)
            out = subprocess.run([python, "-c", PYKOOPMAN_SCRIPT, tmp, str(repeat), str(DT)],
                                 capture_output=True, text=True, timeout=1800, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (OSError, subprocess.SubprocessError, ValueError, IndexError) as exc:
        return {"error": f"{type(exc).__name__}: {str(exc)[:200]}"}


def make_store(path: Path, N: int, episode_rows: int = 1000):
    rng = np.random.default_rng(1)
    w = DatasetWriter(path, state_names=["x", "y"], control_names=["ux", "uy"], dt=0.05,
                      attrs={"sampling": "end_of_hold"}, box=BOX, chunk_rows=CHUNK)
    for _ in range(N // episode_rows):
        x = rng.uniform(-1, 1, (episode_rows, 2))
        u = rng.uniform(-1, 1, (episode_rows, 2))
        w.append_episode(x, u, u)
    w.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 1e4, 1e5 and 1e6 from zarr")
    ap.add_argument("--no-1e7", action="store_true", help="skip the zarr/dask row")
    ap.add_argument("--repeat", type=int, default=3, help="best of K runs (in-memory rows)")
    ap.add_argument("--pykoopman", default=os.environ.get("PYKOOPMAN_PYTHON", ""),
                    help="python of a venv with pykoopman 1.2.1 (default $PYKOOPMAN_PYTHON; "
                         "'' skips the row)")
    args = ap.parse_args()
    sizes = [10_000, 100_000] if args.quick else [100_000, 1_000_000]
    big = 1_000_000 if args.quick else 10_000_000
    k = max(1, args.repeat)
    print(f"BLAS threads pinned: {PINNED}; best of {k} runs (in-memory rows)")
    try:
        import threadpoolctl

        print("threadpoolctl:", threadpoolctl.threadpool_info())
    except ImportError:
        print("threadpoolctl: not installed (env vars only)")
    rows, versus = [], []
    for spec in ("legendre:8", "legendre:16"):
        d = make_dictionary(spec, BOX)
        P = 3 * d.n_features
        for N in sizes:
            X, U, Xd = data(N)
            tb, mb, cb = measure(lambda d=d, X=X: bare(d, X), k)
            tf, mf, cf = measure(lambda d=d, X=X, U=U, Xd=Xd: GeneratorEDMD(d).fit(X, U, Xd), k)
            rows.append((spec, d.n_features, N, "bare", tb, mb, cb, cb))
            rows.append((spec, d.n_features, N, f"fit ({P} regr.)", tf, mf, cf, cb))
            if N == sizes[0]:
                td, md, cd = measure(lambda d=d, X=X, U=U, Xd=Xd:
                                     GeneratorEDMD(d, method="direct").fit(X, U, Xd), k)
                rows.append((spec, d.n_features, N, f"fit-direct ({P} regr.)", td, md, cd, cb))
            if spec == "legendre:8" and args.pykoopman:
                r = pykoopman_row(args.pykoopman, X, U, Xd, k)
                if "error" in r:
                    print(f"pykoopman N={N}: {r['error']}")
                else:
                    what = f"pykoopman ({r['n_observables'] + U.shape[1]} regr.)"
                    rows.append((spec, d.n_features, N, what, r["seconds"], r["peak"],
                                 r["cpu"], cb))
                    versus.append((N, r["cpu"] / cf, r["seconds"] / tf, r["peak"] / mf))
            del X, U, Xd
    if not args.no_1e7:

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "big.zarr"
            t = time.perf_counter()
            make_store(path, big)
            print(f"wrote {big} rows to a temporary zarr store in {time.perf_counter() - t:.1f} s")
            ds = TrajectoryDataset.open(path, check_values=False)
            x = ds.to_dask()["x"]
            for spec in ("legendre:8", "legendre:16"):
                d = make_dictionary(spec, BOX)
                tb, mb, cb = measure(lambda d=d: bare_dask(d, x))
                tf, mf, cf = measure(lambda d=d: fit_dask(GeneratorEDMD(d), ds))
                rows.append((spec, d.n_features, big, "bare (zarr+dask)", tb, mb, cb, cb))
                rows.append((spec, d.n_features, big, "fit (zarr+dask)", tf, mf, cf, cb))
    print()
    print("x bare = CPU seconds / CPU seconds of the bare baseline at the same size (robust to")
    print("the load of a shared machine); wall seconds beside it. pykoopman runs in a subprocess")
    print("on the same samples; 'regr.' = regressors of the least-squares problem.")
    print(f"{'dictionary':<12} {'D':>4} {'N':>9} {'what':<24} {'wall s':>8} {'cpu s':>8} "
          f"{'peak MB':>9} {'x bare':>7} {'us/row':>7}")
    for spec, D, N, what, sec, peak, cpu, base in rows:
        print(f"{spec:<12} {D:>4} {N:>9.0e} {what:<24} {sec:>8.3f} {cpu:>8.3f} "
              f"{peak / 2**20:>9.1f} {cpu / base:>7.2f} {cpu / N * 1e6:>7.3f}")
    if versus:
        print()
        print("pykoopman EDMDc (linear in u, 47 regr.) / densnav fit (bilinear, 135 regr.),")
        print("same samples, same degree-8 span, this run (targets: >= 20x time, >= 10x memory):")
        for N, rc, rw, rm in versus:
            print(f"  N = {N:>8.0e}: CPU time {rc:6.1f}x   wall time {rw:6.1f}x   "
                  f"peak memory {rm:6.1f}x")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
