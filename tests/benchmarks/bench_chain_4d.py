"""Benchmark: 4-D chain synthesis of the force robot (issue 14's target: <= 30 s and <= 4 GB on
2 cores at >= 20 cells per axis), with a same-process baseline.

For each row, ``densnav synthesize`` runs in a child process (whole command: model loading,
chain build with the braking test, coarse-to-fine policy iteration, controller recovery and
writing); its CPU seconds are the child's own (``resource.RUSAGE_CHILDREN``), its peak
resident memory the one the command prints. The baseline is a bare single-threaded DGEMM
(1500 x 1500) run in this process right before each row, best of 3: ``ratio`` = synthesis
CPU s / GEMM CPU s is what to compare across machines and loads (a loaded machine slows
both). The fitted rows fit
the shipped ``datasets/force-robot.zarr`` on ``legendre:3`` first (not timed).

    python tests/benchmarks/bench_chain_4d.py [--problems force-example2 force-pillar]
        [--fields model fit]
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
os.environ.update(PINNED)  # before numpy is imported
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import re  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SUITE = ROOT / "synthesis" / "problems" / "suite"
DATASET = ROOT / "datasets" / "force-robot.zarr"
GEMM_N = 1500


def gemm_seconds(repeat: int = 3) -> float:
    """Best CPU seconds of one (GEMM_N x GEMM_N) @ (GEMM_N x GEMM_N) product."""
    rng = np.random.default_rng(0)
    A, B = rng.standard_normal((GEMM_N, GEMM_N)), rng.standard_normal((GEMM_N, GEMM_N))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        A @ B
        best = min(best, time.process_time() - t0)
    return best


def densnav(*args: str) -> str:
    """Run the densnav CLI in a child process; its stdout (raises on failure)."""
    out = subprocess.run([sys.executable, "-m", "densnav", *args], capture_output=True,
                         text=True, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(f"densnav {' '.join(args)} failed:\n{out.stderr}")
    return out.stdout


def children_cpu() -> float:
    """CPU seconds of the finished children so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=["force-example2", "force-pillar"])
    ap.add_argument("--fields", nargs="+", default=["model", "fit"], choices=["model", "fit"])
    args = ap.parse_args()
    print("pinned:", ", ".join(f"{k}={v}" for k, v in PINNED.items()))
    with tempfile.TemporaryDirectory() as tmp:
        fitted = Path(tmp) / "force-fit.npz"
        if "fit" in args.fields:
            densnav("fit", str(DATASET), "--dictionary", "legendre:3", "--out", str(fitted))
        header = (f"{'problem':15s} {'fields':24s} {'grid':>13s} {'viable':>8s} "
                  f"{'J predicted':>11s} {'CPU s':>6s} {'wall s':>6s} {'peak MB':>7s} "
                  f"{'GEMM s':>6s} {'ratio':>6s}")
        print(header)
        print("-" * len(header))
        for problem in args.problems:
            for kind in args.fields:
                model = "analytic:robot" if kind == "model" else str(fitted)
                label = "analytic:robot" if kind == "model" else "fit legendre:3 (shipped)"
                base = gemm_seconds()
                cpu0 = children_cpu()
                t0 = time.perf_counter()
                text = densnav("synthesize", "--problem", str(SUITE / f"{problem}.toml"),
                               "--model", model, "--out", str(Path(tmp) / f"{problem}.npz"),
                               "--overwrite", "--no-interval")
                wall = time.perf_counter() - t0
                cpu = children_cpu() - cpu0
                peak = re.search(r"peak memory (\d+) MB", text)
                grid = re.search(r"\((\d+x\d+x\d+x\d+) cells", text)
                viable = re.search(r"\(([\d,]+) viable\)", text)
                value = re.search(r"predicted objective ([-\d.e+]+)", text)
                print(f"{problem:15s} {label:24s} {grid.group(1) if grid else '?':>13s} "
                      f"{viable.group(1) if viable else '-':>8s} "
                      f"{value.group(1) if value else '?':>11s} {cpu:6.1f} {wall:6.1f} "
                      f"{peak.group(1) if peak else '?':>7s} {base:6.3f} {cpu / base:6.0f}",
                      flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (2 cores shared)")


if __name__ == "__main__":
    main()
