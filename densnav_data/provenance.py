"""Provenance recorded in every artifact: package versions, seeds, settings, time."""

from __future__ import annotations

import datetime as _dt
import platform
from importlib import metadata
from typing import Any

_PACKAGES = (
    "densnav",
    "numpy",
    "scipy",
    "cvxpy",
    "osqp",
    "clarabel",
    "highspy",
    "mujoco",
    "rerun-sdk",
    "zarr",
    "dask",
)


def package_versions() -> dict[str, str]:
    """Installed versions of densnav and the libraries whose behaviour affects results."""
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def provenance(**settings: Any) -> dict[str, Any]:
    """A provenance record: creation time (UTC), package versions and the given settings."""
    return {
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "versions": package_versions(),
        "settings": settings,
    }
