"""Navigation problems: domain, equilibrium, delta_0, objective m(x,t), unsafe sets, u_max.

A problem is read from a TOML file (vocabulary in ``synthesis/problems/README.md``) or a dict,
validated on construction (every error names the field), and written back with ``to_dict()``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box, as_rows
from densnav_data.jsonable import jsonable
from densnav_data.limits import MAX_GRID_CELLS, check_count
from densnav_data.textfiles import read_utf8
from sim.robots import builtin_name
from synthesis.actuation import RobotKind, kind_of_robot, u_max_array
from synthesis.densities import InitialDensity, parse_initial
from synthesis.objective import ObjectiveTerm, parse_term
from synthesis.regions import Region, parse_region
from synthesis.spec import check_keys, number, vector

TOP_KEYS = ("name", "description", "robot", "robot_kind", "equilibrium", "u_max", "domain",
            "initial", "objective", "unsafe", "synthesis", "stabilization", "evaluation")
SYNTHESIS_KEYS = ("method", "cells", "interpolation", "dictionary", "solver", "grid",
                  "boundary_points", "quadrature_nodes", "floor", "ridge", "orthonormalize",
                  "certificate", "boundary_flux", "horizon", "levels")
EVALUATION_KEYS = ("horizon", "control_dt", "n_rollouts", "seed")


def _integer(value: Any, where: str, minimum: int) -> int:
    """An integer (not a bool, not a float) >= ``minimum``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise DensnavError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _check_synthesis(table: dict[str, Any], n: int, where: str) -> None:
    """Types and sizes of the ``[synthesis]`` grid sizes (``grid``: points per axis of the
    paper program's collocation grid; ``cells``: the chain grid, a number or one per axis)."""
    if "grid" in table:
        grid = _integer(table["grid"], f"{where}.grid", 2)
        check_count(f"{where}.grid = {grid} in {n} dimensions: the grid points", grid ** n,
                    MAX_GRID_CELLS)
    if "cells" in table:
        cells = table["cells"]
        per_axis = cells if isinstance(cells, list) else [cells] * n
        if len(per_axis) != n:
            raise DensnavError(f"{where}.cells: expected {n} numbers, got {cells!r}")
        total = 1
        for c in per_axis:
            total *= _integer(c, f"{where}.cells", 2)
        check_count(f"{where}.cells = {cells}: the grid cells", total, MAX_GRID_CELLS)


def _check_evaluation(table: dict[str, Any], where: str) -> None:
    """Types of the ``[evaluation]`` defaults."""
    for key in ("horizon", "control_dt"):
        if key in table:
            number(table[key], f"{where}.{key}", positive=True)
    if "n_rollouts" in table:
        _integer(table["n_rollouts"], f"{where}.n_rollouts", 2)
    if "seed" in table:
        _integer(table["seed"], f"{where}.seed", 0)


def _robot_file(robot: str, base_dir: Path, where: str) -> Path:
    """A user MJCF named by a problem file: a path relative to that file's folder (not to the
    working directory)."""
    path = Path(robot).expanduser()
    if not path.is_absolute():
        path = base_dir / path
    if not path.is_file():
        raise DensnavError(f"{where}: {robot!r} is neither a built-in robot (velocity, force, "
                           f"flow, flow:SPEC) nor an MJCF file ({path} not found)")
    return path


class NavigationProblem:
    """A validated navigation problem (see the module docstring).

    Attributes
    ----------
    name, robot : str
    robot_kind : RobotKind (velocity or force; :mod:`synthesis.actuation`)
    box : Box
    equilibrium : (n,) array
    n_inputs : int, m (one input per position coordinate)
    u_max : (m,) array (a number in the file is broadcast)
    initial : InitialDensity (``pdf``, ``sample``, ``mass``)
    terms : list[ObjectiveTerm] (each ``.basis(X)``, ``.weight.value(t)``, ``.order``)
    unsafe : list[Region] (each ``.contains(X)``, ``.gamma``, ``.name``)
    synthesis, stabilization, evaluation : dict (optional defaults, free-form sections)
    """

    def __init__(self, spec: dict[str, Any], *, source: str = "problem",
                 base_dir: Path | None = None) -> None:
        self._spec = spec
        self.source = source
        check_keys(spec, TOP_KEYS, source, ("domain", "initial", "objective", "u_max"))
        self.name = str(spec.get("name", "problem"))
        self.description = str(spec.get("description", ""))
        self.robot = str(spec.get("robot", "velocity"))
        dom = spec["domain"]
        check_keys(dom, ("lo", "hi"), f"{source}: domain", ("lo", "hi"))
        lo = vector(dom["lo"], None, f"{source}: domain.lo")
        hi = vector(dom["hi"], len(lo), f"{source}: domain.hi")
        try:
            self.box = Box(tuple(lo), tuple(hi))
        except DensnavError as exc:
            raise DensnavError(f"{source}: domain: {exc}") from None
        n = self.box.n
        self.equilibrium = vector(spec.get("equilibrium", np.zeros(n)), n, f"{source}: equilibrium")
        if not self.box.contains(self.equilibrium[None])[0]:
            raise DensnavError(f"{source}: equilibrium {self.equilibrium.tolist()} lies outside "
                               f"the domain {self.box.to_dict()}")
        kind = spec.get("robot_kind")
        self.robot_kind: RobotKind = kind_of_robot(self.robot, None if kind is None else str(kind),
                                                   f"{source}: robot_kind")
        self.n_inputs = self.robot_kind.n_inputs(n)
        um = spec["u_max"]
        if isinstance(um, list):
            um = vector(um, None, f"{source}: u_max")
            if np.any(um <= 0):
                raise DensnavError(f"{source}: u_max must be > 0, got {spec['u_max']!r}")
        else:
            um = number(um, f"{source}: u_max", positive=True)
        self.u_max: np.ndarray = u_max_array(um, self.n_inputs, f"{source}: u_max")
        self._u_max_scalar = not isinstance(spec["u_max"], list)
        self.initial: InitialDensity = parse_initial(spec["initial"], self.box,
                                                     f"{source}: initial", base_dir)
        if self.initial.mass <= 0:
            raise DensnavError(f"{source}: initial density has no mass inside the domain")
        obj = spec["objective"]
        if isinstance(obj, dict):
            obj = [obj]
        if not isinstance(obj, list) or not obj:
            raise DensnavError(
                f"{source}: objective must be a non-empty list of [[objective]] terms")
        self.terms: list[ObjectiveTerm] = [
            parse_term(t, self.box, f"{source}: objective[{k}]") for k, t in enumerate(obj)]
        uns = spec.get("unsafe", [])
        if isinstance(uns, dict):
            uns = [uns]
        self.unsafe: list[Region] = [
            parse_region(r, self.box, f"{source}: unsafe[{k}]", k) for k, r in enumerate(uns)]
        self.synthesis = dict(spec.get("synthesis", {}))
        check_keys(self.synthesis, SYNTHESIS_KEYS, f"{source}: synthesis")
        _check_synthesis(self.synthesis, n, f"{source}: synthesis")
        self.stabilization = dict(spec.get("stabilization", {"kind": "none"}))
        self.stabilization.setdefault("kind", "none")
        self.evaluation = dict(spec.get("evaluation", {}))
        check_keys(self.evaluation, EVALUATION_KEYS, f"{source}: evaluation")
        _check_evaluation(self.evaluation, f"{source}: evaluation")
        if builtin_name(self.robot) is None and base_dir is not None:  # a file, not a mapping
            self.robot = str(_robot_file(self.robot, base_dir, f"{source}: robot"))
        for r in self.unsafe:
            if r.gamma == 0 and r.contains(self.equilibrium[None])[0]:
                raise DensnavError(f"{source}: unsafe region {r.name!r} (gamma = 0) contains the "
                                   "equilibrium")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_toml(cls, path: str | Path) -> NavigationProblem:
        """Read and validate a problem file."""
        path = Path(path)
        if not path.is_file():
            raise DensnavError(f"{path}: no such problem file")
        try:
            spec = tomllib.loads(read_utf8(path, "TOML"))
        except tomllib.TOMLDecodeError as exc:
            raise DensnavError(f"{path}: not valid TOML ({exc})") from exc
        return cls(spec, source=str(path), base_dir=path.parent)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NavigationProblem:
        """Validate a problem given as a mapping (inverse of :meth:`to_dict`)."""
        return cls(dict(d), source=f"problem {d.get('name', '')!s}".strip())

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-able specification (as given, validated)."""
        return jsonable(self._spec)

    # ------------------------------------------------------------------ properties
    @property
    def n_dims(self) -> int:
        return self.box.n

    @property
    def n_positions(self) -> int:
        """Position coordinates p (the first p state coordinates): n, or n / 2 for force."""
        return self.robot_kind.n_positions(self.n_dims)

    @property
    def u_max_as_given(self) -> float | list[float]:
        """u_max as the problem file states it (a number or a list), for reports."""
        return float(self.u_max[0]) if self._u_max_scalar else self.u_max.tolist()

    def u_max_vector(self, m: int) -> np.ndarray:
        """u_max for a model with ``m`` inputs: :attr:`u_max` when m is the robot's input count;
        a bound given as one number also serves any other m."""
        if m == self.n_inputs:
            return self.u_max.copy()
        if self._u_max_scalar:
            return np.full(m, float(self.u_max[0]))
        raise DensnavError(
            f"{self.source}: u_max has {self.u_max.size} entries, the model has {m} inputs")

    def weights(self, t: np.ndarray | float) -> np.ndarray:
        """w_i(t) for all terms, shape (len(t), n_terms)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack([term.weight.value(t) for term in self.terms], axis=1)

    def bases(self, X: np.ndarray) -> np.ndarray:
        """b_i(X) for all terms, shape (N, n_terms)."""
        X = as_rows(X, self.n_dims, f"{self.source}: objective")
        return np.stack([term.basis(X) for term in self.terms], axis=1)

    def objective_density(self, X: np.ndarray, t: float | np.ndarray) -> np.ndarray:
        """m(x, t) = sum_i w_i(t) b_i(x) at the rows of X; t scalar or (N,)."""
        B = self.bases(X)
        t = np.asarray(t, dtype=float)
        if t.ndim == 0:
            return B @ self.weights(t)[0]
        return np.sum(B * self.weights(t), axis=1)

    @property
    def max_order(self) -> int:
        return max(term.order for term in self.terms)

    def __repr__(self) -> str:
        return (f"NavigationProblem(name={self.name!r}, n={self.n_dims}, terms={len(self.terms)}, "
                f"unsafe={len(self.unsafe)}, u_max={self.u_max})")
