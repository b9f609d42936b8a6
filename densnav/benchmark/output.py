"""The benchmark suite's output: ``table.txt``, ``results.json``, figures; and what must be
reproducible (:func:`comparable`)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from densnav.benchmark.plots import plot_problem
from densnav.benchmark.registry import TIMING_KEYS
from densnav.benchmark.runner import SuiteResult
from densnav_data.jsonable import jsonable
from densnav_data.provenance import provenance


def is_bench_folder(path: Path) -> bool:
    """Whether ``path`` holds a suite's output (``results.json`` of the suite's schema)."""
    try:
        doc = json.loads((Path(path) / "results.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("schema") == "densnav.benchmark_suite"


def write_suite(
    result: SuiteResult, out_dir: str | Path, *, figures: bool = True
) -> dict[str, Path]:
    """Write ``table.txt``, ``results.json`` (rows + provenance) and ``figures/<problem>.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"table": out / "table.txt", "results": out / "results.json"}
    paths["table"].write_text(result.table() + "\n")
    doc = {
        "schema": "densnav.benchmark_suite",
        "schema_version": 1,
        "provenance": provenance(**result.settings.to_dict()),
        "rows": jsonable(result.rows),
    }
    paths["results"].write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if figures:
        for name in result.problems:
            fp = plot_problem(result, name, out / "figures" / f"{name}.png")
            if fp.exists():
                paths[f"figure:{name}"] = fp
    return paths


def comparable(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without wall-clock timings (keys ``*_seconds`` at any depth): what must be
    identical for a fixed seed."""

    def strip(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()
                    if k not in TIMING_KEYS and not str(k).endswith("_seconds")}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    return [strip(r) for r in jsonable(list(rows))]
