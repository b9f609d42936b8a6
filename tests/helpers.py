"""Helpers shared by the tests (a module, not collected): synthetic exact data for the
estimation tests, central differences, and a CPU hog for the tests of results that must not
depend on load."""

from __future__ import annotations

import contextlib
import hashlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from densnav.cli import main
from densnav_data.dataset_writer import DatasetWriter
from densnav_data.geometry import Box


def central_differences(f, X: np.ndarray, h: float) -> np.ndarray:
    """``(f(X + h e_j) - f(X - h e_j)) / (2 h)`` for every coordinate j, stacked on a last axis
    (for rows X (N, n): the finite-difference Jacobian of f, (N, ..., n))."""
    return np.stack([(f(X + e) - f(X - e)) / (2 * h) for e in h * np.eye(X.shape[1])], axis=-1)


def uniform_samples(rng: np.random.Generator, N: int, box: Box | None = None, m: int = 2):
    """x uniform in the box, u uniform in [-1, 1]^m."""
    box = box or Box.cube(2)
    return box.sample(rng, N), rng.uniform(-1.0, 1.0, (N, m))


def zoh_single_integrator(rng, n_episodes: int, steps: int, dt: float, box: Box | None = None):
    """Episodes of x' = u under zero-order hold, rows at the end of each hold (CONTRACT rows).

    Returns X, U, XDOT, ends: row k of an episode holds x after hold k, the input u_k held during
    it and xdot = u_k (exact).
    """
    box = box or Box.cube(2)
    xs, us, ends, total = [], [], [], 0
    for _ in range(n_episodes):
        x0 = box.sample(rng, 1)[0] * 0.5
        u = rng.uniform(-1.0, 1.0, (steps, 2))
        xs.append(x0 + dt * np.cumsum(u, axis=0))
        us.append(u)
        total += steps
        ends.append(total)
    X, U = np.concatenate(xs), np.concatenate(us)
    return X, U, U.copy(), np.asarray(ends, dtype=np.int64)


def write_dataset(path: Path, X, U, Xdot, ends, dt: float, box: Box | None = None,
                  robot: str | None = None, chunk_rows: int = 4096) -> Path:
    """A TrajectoryDataset store with the given rows (xdot optional)."""
    box = box or Box.cube(X.shape[1])
    attrs = {"sampling": "end_of_hold", "control_hold": "zero_order"}
    if robot:
        attrs["robot"] = {"name": robot}
    w = DatasetWriter(path, state_names=[f"x{k}" for k in range(X.shape[1])],
                      control_names=[f"u{k}" for k in range(U.shape[1])], dt=dt,
                      has_xdot=Xdot is not None, attrs=attrs, box=box, chunk_rows=chunk_rows)
    start = 0
    for e in ends:
        w.append_episode(X[start:e], U[start:e], None if Xdot is None else Xdot[start:e])
        start = int(e)
    w.close()
    return path


@contextlib.contextmanager
def cpu_hog(processes: int | None = None) -> Iterator[None]:
    """Busy-loop subprocesses (default one per core) for the duration of the block; they are
    ended by their own handles when it exits."""
    count = processes or os.cpu_count() or 2
    procs = [subprocess.Popen([sys.executable, "-c", "while True:\n    pass"])
             for _ in range(count)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()


# ------------------------------------------------------------------ hostile inputs
def checksums(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (relative path -> digest); folders as ``DIR/``."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "DIR/" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def assert_refused(capsys, root: Path, argv: list[str], *fragments: str) -> str:
    """Run ``densnav ARGV`` in-process and check that it refused cleanly: exit 2, stderr ending
    with one ``densnav CMD: error: ...`` line holding every fragment, no traceback, and every
    file under ``root`` byte-identical afterwards with nothing added. Returns that line."""
    before = checksums(root)
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse rejects the command line
        rc = exc.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert "Traceback" not in err and lines, err
    last = lines[-1]
    assert last.startswith(f"densnav {argv[0]}: error: "), err
    for fragment in fragments:
        assert fragment in last, (fragment, last)
    after = checksums(root)
    assert {k: v for k, v in after.items() if k in before} == before, "a file changed"
    assert sorted(set(after) - set(before)) == [], "files left behind"
    return last


HOSTILE_PROBLEM_EVALUATION = "\n[evaluation]\nhorizon = 0.5\ncontrol_dt = 0.1\nn_rollouts = 4\n"


def build_hostile_base(root: Path, problem_text: str) -> Path:
    """Valid inputs for the hostile-input tests, small enough to be copied per case:
    ``p.toml`` (Example 2, a short evaluation), ``d.zarr`` (16 exact episodes of x' = u),
    ``m.npz`` (legendre:2 fit of it), ``c.npz`` (an 8 x 8 chain controller) and ``run/`` (a
    run folder of ``c.npz``)."""
    head, _, _ = problem_text.partition("[evaluation]")
    (root / "p.toml").write_text(head + HOSTILE_PROBLEM_EVALUATION)
    X, U, Xd, ends = zoh_single_integrator(np.random.default_rng(0), 16, 40, 0.05)
    write_dataset(root / "d.zarr", X, U, Xd, ends, 0.05, robot="velocity")
    steps = [
        ["fit", str(root / "d.zarr"), "--dictionary", "legendre:2", "--out", str(root / "m.npz"),
         "--quiet"],
        ["synthesize", "--problem", str(root / "p.toml"), "--model", "analytic:single-integrator",
         "--cells", "8", "--out", str(root / "c.npz")],
        ["evaluate", "--problem", str(root / "p.toml"), "--controller", str(root / "c.npz"),
         "--out", str(root / "run"), "--reference-rollouts", "0", "--quiet"],
    ]
    for argv in steps:
        assert main(argv) == 0, argv
    return root


def signal_when(proc: subprocess.Popen, ready, sig: int, pause: float = 0.0,
                timeout: float = 60) -> bytes:
    """Send ``sig`` to ``proc`` once ``ready()`` holds (after ``pause`` s), wait for it to end
    and return its stderr; the process is killed if anything fails on the way."""
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "the process never got ready"
            time.sleep(0.05)
        time.sleep(pause)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return err or b""
