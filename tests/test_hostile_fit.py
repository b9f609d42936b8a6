"""Hostile inputs to ``densnav fit`` and ``densnav synthesize``: refused with one line naming
the culprit, exit 2, no traceback, every file as it was (checksums, nothing added)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_refused, write_dataset, zoh_single_integrator

from densnav.cli import main
from densnav_data.artifact import read_artifact, write_artifact
from synthesis.problem import NavigationProblem

REPO = Path(__file__).resolve().parents[1]


def _dataset_attr(w: Path, **changes) -> None:
    meta = w / "d.zarr" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"].update(changes)
    meta.write_text(json.dumps(doc))


def _corrupt_chunk(w: Path) -> None:
    chunk = w / "d.zarr" / "data" / "x" / "c" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))


def _garbage_chunk(w: Path) -> None:
    (w / "d.zarr" / "data" / "u" / "c" / "0" / "0").write_bytes(b"not a chunk")


FIT_SETUP = {
    "missing-dataset": (None, ["nope.zarr"], [], ["nope.zarr"]),
    "dataset-is-a-file": (lambda w: (w / "f.zarr").write_text("x"), ["f.zarr"], [], ["f.zarr"]),
    "plain-folder": (lambda w: (w / "plain").mkdir(), ["plain"], [], ["plain"]),
    "deleted-chunk": (lambda w: (w / "d.zarr/data/xdot/c/0/0").unlink(), ["d.zarr"], [],
                      ["data/xdot", "missing"]),
    "deleted-ends-chunk": (lambda w: (w / "d.zarr/meta/episode_ends/c/0").unlink(), ["d.zarr"],
                           [], ["meta/episode_ends", "missing"]),
    "corrupt-chunk": (_corrupt_chunk, ["d.zarr"], [], ["data/x", "corrupt"]),
    "garbage-chunk": (_garbage_chunk, ["d.zarr"], [], ["data/u", "corrupt"]),
    "root-json-garbage": (lambda w: (w / "d.zarr/zarr.json").write_text("{"), ["d.zarr"], [],
                          ["d.zarr"]),
    "other-schema": (lambda w: _dataset_attr(w, schema="other"), ["d.zarr"], [], ["schema"]),
    "dt-negative": (lambda w: _dataset_attr(w, dt=-1), ["d.zarr"], [], ["dt"]),
    "dt-text": (lambda w: _dataset_attr(w, dt="fast"), ["d.zarr"], [], ["dt"]),
    "names-empty": (lambda w: _dataset_attr(w, state_names=[]), ["d.zarr"], [], ["state_names"]),
    "dictionary-huge": (None, ["d.zarr"], ["--dictionary", "legendre:1000"], ["legendre:1000",
                                                                               "limit"]),
    "dictionary-bogus": (None, ["d.zarr"], ["--dictionary", "bogus:3"], ["bogus"]),
    "dictionary-negative": (None, ["d.zarr"], ["--dictionary", "legendre:-1"], ["legendre"]),
    "dictionary-text": (None, ["d.zarr"], ["--dictionary", "legendre:many"], ["legendre"]),
    "rbf-grid-zero": (None, ["d.zarr"], ["--dictionary", "rbf:grid=0"], ["grid"]),
    "holdout-one": (None, ["d.zarr"], ["--holdout", "1.5"], ["--holdout"]),
    "ridge-negative": (None, ["d.zarr"], ["--ridge", "-1"], ["ridge"]),
    "bootstrap-one": (None, ["d.zarr"], ["--bootstrap", "1"], ["--bootstrap"]),
    "out-exists": (None, ["d.zarr"], ["--out-is", "m.npz"], ["m.npz", "--overwrite"]),
    "out-is-a-folder": (lambda w: (w / "o.npz").mkdir(), ["d.zarr"],
                        ["--out-is", "o.npz", "--overwrite"], ["o.npz"]),
    "out-under-a-file": (lambda w: (w / "f").write_text("x"), ["d.zarr"], ["--out-is", "f/m.npz"],
                         ["f"]),
    "memory-limit": (None, ["d.zarr"], ["--dictionary", "legendre:20", "--memory", "100K"],
                     ["needs about", "MiB", "limit"]),
}


@pytest.mark.parametrize("case", sorted(FIT_SETUP))
def test_hostile_fit(capsys, w, monkeypatch, case):
    setup, dataset, extra, fragments = FIT_SETUP[case]
    if setup:
        setup(w)
    out = "new.npz"
    if "--out-is" in extra:
        k = extra.index("--out-is")
        out, extra = extra[k + 1], extra[:k] + extra[k + 2:]
    if "--memory" in extra:
        k = extra.index("--memory")
        monkeypatch.setenv("DENSNAV_MEMORY_LIMIT", extra[k + 1])
        extra = extra[:k] + extra[k + 2:]
    if "--dictionary" not in extra:
        extra = [*extra, "--dictionary", "legendre:2"]
    argv = ["fit", str(w / dataset[0]), "--out", str(w / out), "--quiet", *extra]
    assert_refused(capsys, w, argv, *fragments)


# ------------------------------------------------------------------ synthesize
def _edit(w: Path, old: str, new: str) -> None:
    p = w / "p.toml"
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new, 1))


def _append(w: Path, text: str) -> None:
    with (w / "p.toml").open("a") as fh:
        fh.write("\n" + text + "\n")


def _synthesis(w: Path, line: str) -> None:
    """A line added to the problem's existing [synthesis] table."""
    _edit(w, "[synthesis]\n", f"[synthesis]\n{line}\n")


def _samples(w: Path, body: str) -> None:
    (w / "s.csv").write_text(body)
    _edit(w, '[initial]\nkind = "bump"\ncenter = [0.5, 0.5]\nradius = 2.8284271247461903',
          '[initial]\nkind = "samples"\nfile = "s.csv"')


def _model_header(w: Path, **changes) -> None:
    art = read_artifact(w / "m.npz")
    header = {k: v for k, v in art.header.items() if k not in ("schema", "schema_version")}
    for key, value in changes.items():
        target = header
        *path, last = key.split(".")
        for part in path:
            target = target[part]
        target[last] = value
    write_artifact(w / "m.npz", art.kind, header, art.arrays)


def _zip_bomb(w: Path) -> None:
    """A small file whose member declares an array of 12.8 GB (what a highly compressed array
    of zeros looks like to the reader before it inflates it)."""
    header = {"descr": "<f8", "fortran_order": False, "shape": (40_000, 40_000)}
    with zipfile.ZipFile(w / "m.npz", "a", compression=zipfile.ZIP_DEFLATED) as zf, \
            zf.open("huge.npy", "w") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(bytes(1024))


SYN = {
    "problem-missing": (lambda w: (w / "p.toml").unlink(), ["p.toml"]),
    "problem-latin1": (lambda w: (w / "p.toml").write_bytes(
        (w / "p.toml").read_text().replace("Paper", "P\xe4per").encode("latin-1")),
        ["p.toml", "UTF-8"]),
    "problem-binary": (lambda w: (w / "p.toml").write_bytes(bytes(range(256))), ["p.toml"]),
    "problem-syntax": (lambda w: _append(w, "[domain"), ["p.toml"]),
    "problem-a-folder": (lambda w: ((w / "p.toml").unlink(), (w / "p.toml").mkdir()), ["p.toml"]),
    "grid-negative": (lambda w: _synthesis(w, "grid = -5"), ["grid"]),
    "grid-text": (lambda w: _synthesis(w, 'grid = "many"'), ["grid"]),
    "grid-zero": (lambda w: _synthesis(w, "grid = 0"), ["grid"]),
    "grid-huge": (lambda w: _synthesis(w, "grid = 3000"), ["3000", "limit"]),
    "stabilization-kind": (lambda w: _append(w, '[stabilization]\nkind = "magic"'),
                           ["stabilization", "magic"]),
    "stabilization-key": (lambda w: _append(w, '[stabilization]\nkind = "none"\nfoo = 1'),
                          ["stabilization", "foo"]),
    "robot-tank": (lambda w: _edit(w, 'robot = "velocity"', 'robot = "tank"'), ["tank"]),
    "robot-missing-relative": (lambda w: _edit(w, 'robot = "velocity"', 'robot = "r.xml"'),
                               ["r.xml"]),
    "domain-missing": (lambda w: _edit(w, "[domain]", "[nodomain]"), ["domain"]),
    "domain-inverted": (lambda w: _edit(w, "lo = [-1.0, -1.0]", "lo = [1.0, 1.0]"), ["lo"]),
    "domain-nan": (lambda w: _edit(w, "lo = [-1.0, -1.0]", "lo = [nan, -1.0]"), ["lo"]),
    "u-max-negative": (lambda w: _edit(w, "u_max = 1.0", "u_max = -1.0"), ["u_max"]),
    "samples-text": (lambda w: _samples(w, "x,y\na,b\n"), ["s.csv"]),
    "samples-missing": (lambda w: _samples(w, "") or (w / "s.csv").unlink(), ["s.csv"]),
    "samples-binary": (lambda w: (_samples(w, ""), (w / "s.csv").write_bytes(b"\x00\xff" * 9)),
                       ["s.csv"]),
    "model-missing": (lambda w: (w / "m.npz").unlink(), ["m.npz"]),
    "model-is-csv": (lambda w: (w / "m.npz").write_text("a,b\n1,2\n"), ["m.npz"]),
    "model-is-controller": (lambda w: shutil.copy(w / "c.npz", w / "m.npz"), ["m.npz"]),
    "model-degree-huge": (lambda w: _model_header(w, **{"dictionary.degree": 10**6}),
                          ["degree", "limit"]),
    "model-degree-text": (lambda w: _model_header(w, **{"dictionary.degree": "8"}),
                          ["m.npz", "degree"]),
    "model-box-text": (lambda w: _model_header(w, **{"dictionary.box": "everywhere"}),
                       ["m.npz"]),
    "model-dictionary-int": (lambda w: _model_header(w, dictionary=7), ["m.npz", "dictionary"]),
    "model-data-list": (lambda w: _model_header(w, data=[1, 2]), ["m.npz"]),
    "model-zip-bomb": (_zip_bomb, ["m.npz", "limit"]),
    "model-truncated": (lambda w: (w / "m.npz").write_bytes((w / "m.npz").read_bytes()[:200]),
                        ["m.npz"]),
}


@pytest.mark.parametrize("case", sorted(SYN))
def test_hostile_synthesize(capsys, w, case):
    setup, fragments = SYN[case]
    setup(w)
    argv = ["synthesize", "--problem", str(w / "p.toml"), "--model", str(w / "m.npz"),
            "--cells", "8", "--out", str(w / "new.npz")]
    assert_refused(capsys, w, argv, *fragments)


SYN_ARGS = {
    "cells-table-text": (["--problem-line", 'cells = "lots"'], ["cells"]),
    "cells-table-float": (["--problem-line", "cells = 8.5"], ["cells"]),
    "cells-table-huge": (["--problem-line", "cells = [4000, 4000]"], ["cells", "limit"]),
    "cells-zero": (["--cells", "0"], ["cells"]),
    "cells-negative": (["--cells", "-3"], ["cells"]),
    "cells-huge": (["--cells", "100000"], ["100000", "limit"]),
    "analytic-bogus": (["--model", "analytic:teleport"], ["teleport"]),
    "out-exists": (["--out", "c.npz"], ["c.npz", "--overwrite"]),
    "out-is-a-folder": (["--out", "run", "--overwrite"], ["run"]),
    "hold-negative": (["--hold", "-1"], ["hold"]),
    "dictionary-bogus": (["--method", "paper", "--dictionary", "bogus:2"], ["bogus"]),
    "dictionary-huge": (["--method", "paper", "--dictionary", "legendre:1000"], ["legendre"]),
    "rbf-grid-zero": (["--method", "paper", "--dictionary", "rbf:grid=0,width=0.2"], ["grid"]),
    "robot-kind-tank": (["--problem-line-top", 'robot = "tank"\nrobot_kind = "velocity"'],
                        ["tank", "neither"]),
    "evaluation-rollouts-text": (["--problem-eval", "n_rollouts = 4", 'n_rollouts = "many"'],
                                 ["n_rollouts"]),
    "evaluation-horizon-zero": (["--problem-eval", "horizon = 0.5", "horizon = 0"], ["horizon"]),
    "evaluation-seed-negative": (["--problem-eval", "n_rollouts = 4", "n_rollouts = 4\nseed = -1"],
                                 ["seed"]),
}


@pytest.mark.parametrize("case", sorted(SYN_ARGS))
def test_hostile_synthesize_options(capsys, w, case):
    extra, fragments = SYN_ARGS[case]
    argv = ["synthesize", "--problem", str(w / "p.toml"), "--model", "analytic:single-integrator",
            "--out", str(w / "new.npz")]
    if extra[0] == "--problem-line":
        _synthesis(w, extra[1])
        extra = []
    elif extra[0] == "--problem-line-top":
        _edit(w, 'robot = "velocity"', extra[1])
        extra = []
    elif extra[0] == "--problem-eval":
        _edit(w, extra[1], extra[2])
        extra = []
    if "--method" not in extra and "--cells" not in extra:
        argv += ["--cells", "8"]
    for k in range(0, len(extra), 2):  # later options replace the defaults above
        if extra[k] in argv:
            i = argv.index(extra[k])
            argv[i + 1] = str(w / extra[k + 1]) if extra[k] == "--out" else extra[k + 1]
        else:
            argv += extra[k:k + 2]
    assert_refused(capsys, w, argv, *fragments)


def test_relative_robot_path_is_the_problem_files(w, monkeypatch, tmp_path_factory):
    """robot = "r.xml" in a problem file means r.xml beside that file, whatever the working
    directory."""
    (w / "sub").mkdir()
    (w / "sub" / "r.xml").write_text("<mujoco/>")
    text = (w / "p.toml").read_text().replace('robot = "velocity"',
                                              'robot = "r.xml"\nrobot_kind = "velocity"')
    (w / "sub" / "p.toml").write_text(text)
    monkeypatch.chdir(tmp_path_factory.mktemp("elsewhere"))
    assert NavigationProblem.from_toml(w / "sub" / "p.toml").robot == str(w / "sub" / "r.xml")


@pytest.mark.parametrize("method", [["--method", "paper", "--dictionary", "legendre:3"],
                                    ["--solver", "lp"]], ids=["paper-highs", "chain-lp"])
def test_synthesize_json_is_one_json_document(w, method):
    """No solver banner on stdout (C-level writes included: a subprocess): stdout parses."""
    proc = subprocess.run(
        [sys.executable, "-m", "densnav.cli", "synthesize", "--problem", str(w / "p.toml"),
         "--model", "analytic:single-integrator", "--out", str(w / "j.npz"), "--json", *method]
        + ([] if "paper" in method else ["--cells", "8"]),
        capture_output=True, text=True, env=os.environ | {"PYTHONPATH": str(REPO)}, check=False)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["status"] == "optimal"


def test_samples_outside_the_box_are_reported(capsys, w, tmp_path):
    """A dataset whose rows leave its recorded domain: fit warns, naming the count and box."""
    X, U, Xd, ends = zoh_single_integrator(np.random.default_rng(1), 16, 40, 0.05)
    write_dataset(tmp_path / "o.zarr", X * 3.0, U, Xd * 3.0, ends, 0.05)
    assert main(["fit", str(tmp_path / "o.zarr"), "--dictionary", "legendre:2", "--out",
                 str(tmp_path / "o.npz"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "outside its domain box" in err and "o.zarr" in err
