"""Where the shipped problems and the shipped dataset are (the checkout's ``synthesis/problems``
and ``datasets``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from densnav_data.errors import DensnavError

DEFAULT_PROBLEM = "example2-wide"
DEFAULT_DATASET = "datasets/velocity-robot.zarr"

__all__ = ["DEFAULT_DATASET", "DEFAULT_PROBLEM", "default_dataset_path", "default_problem_path",
           "repo_root"]


DEFAULT_PROBLEM = "example2-wide"
DEFAULT_DATASET = "datasets/velocity-robot.zarr"


def repo_root() -> Path:
    """The checkout holding the packages (where ``datasets/`` lives)."""
    return Path(__file__).resolve().parent.parent


def default_problem_path(name: str = DEFAULT_PROBLEM) -> Path:
    """Path of a problem shipped in ``synthesis/problems`` (by name, without ``.toml``)."""
    path = Path(str(resources.files("synthesis").joinpath("problems", f"{name}.toml")))
    if not path.is_file():
        raise DensnavError(f"{path}: shipped problem {name!r} not found")
    return path


def default_dataset_path() -> Path:
    """The shipped dataset (``datasets/velocity-robot.zarr`` in the checkout)."""
    return repo_root() / DEFAULT_DATASET
