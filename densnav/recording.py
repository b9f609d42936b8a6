"""rerun recording of an evaluation: ``recording.rrd`` with its blueprint stored in it.

Everything is written to a file (``RecordingStream.save``); nothing is spawned or connected, so
tests and CI make no network attempt (``CI=1`` also keeps rerun's analytics off).

Display frame. rerun's 2-D view has its y axis pointing down and places an image's pixel
(col, row) at ``[col, col + 1] x [row, row + 1]``. All 2-D content is logged in the pixel frame of
the density images, ``px = (x1 - lo1) / h1``, ``py = (hi2 - x2) / h2`` with ``h = width / P``
(P pixels per axis), so the images and the overlays line up without relying on transforms and
the state's second coordinate points up on screen. :class:`DisplayFrame` converts both ways; the
mapping is also stored as the recording property ``display_frame``.

Entities (timeline ``sim_time``, a duration in seconds):

``/domain/objective_density``  DepthImage of m(x, t) on the P x P grid, per frame (viridis)
``/domain/vector_field``       Arrows2D of the closed-loop field u(x, t) (per frame)

For n > 2 (force robot) everything is drawn in the plane of the first two coordinates, with the
other coordinates at the equilibrium for the fields (m, u, rho) and projected for the rollouts.
``/domain/unsafe/<name>``      LineStrips2D outline of every unsafe set (static)
``/domain/boundary``           LineStrips2D of the domain (static)
``/domain/equilibrium``        Points2D target equilibrium (static)
``/domain/objective_peaks``    Points2D centres of the objective's bases, if any (static)
``/domain/rollouts/robots``    Points2D of the shown rollouts, per frame
``/domain/rollouts/trails``    LineStrips2D of each shown rollout's recent path, per frame
``/domain/rollouts/paths``     LineStrips2D of the full decimated paths (static)
``/domain/center_trajectory``  LineStrips2D of the rollout from the centre of delta_0 (static)
``/occupancy/empirical``       DepthImage: histogram of all rollouts over [0, T] (eq. 9 measure)
``/occupancy/transported``     DepthImage: histogram of the rollouts at each frame (P_t delta_0)
``/occupancy/controller``      DepthImage: the controller's rho, when it exposes one (static)
``/metrics/series/<name>``     Scalars over sim_time (running objective, fractions, |u|)
``/metrics/final/<key>``       Scalars at sim_time = T, equal to metrics.json
``/summary``                   TextDocument with the metrics table (static)

Recording properties: ``problem``, ``controller``, ``dataset``, ``evaluation``,
``display_frame`` (JSON strings).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav.metrics import format_metrics_table
from densnav_data.errors import DensnavError

APPLICATION_ID = "densnav"
TIMELINE = "sim_time"


@dataclass(frozen=True)
class DisplayFrame:
    """Pixel frame of a P x P density grid over a 2-D box (see the module docstring)."""

    lo: tuple[float, float]
    hi: tuple[float, float]
    pixels: int

    @property
    def h(self) -> np.ndarray:
        return (np.asarray(self.hi) - np.asarray(self.lo)) / self.pixels

    def to_display(self, X: np.ndarray) -> np.ndarray:
        """World rows (..., 2) -> display rows (..., 2)."""
        X = np.asarray(X, dtype=float)
        h = self.h
        return np.stack([(X[..., 0] - self.lo[0]) / h[0], (self.hi[1] - X[..., 1]) / h[1]], -1)

    def to_world(self, P: np.ndarray) -> np.ndarray:
        """Display rows (..., 2) -> world rows (..., 2)."""
        P = np.asarray(P, dtype=float)
        h = self.h
        return np.stack([self.lo[0] + P[..., 0] * h[0], self.hi[1] - P[..., 1] * h[1]], -1)

    def cell_centers(self) -> np.ndarray:
        """(P * P, 2) world points of the pixel centres, row-major (row = image row)."""
        h = self.h
        x1 = self.lo[0] + (np.arange(self.pixels) + 0.5) * h[0]
        x2 = self.hi[1] - (np.arange(self.pixels) + 0.5) * h[1]
        G2, G1 = np.meshgrid(x2, x1, indexing="ij")
        return np.stack([G1.ravel(), G2.ravel()], axis=1)

    def histogram(self, X: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """(P, P) image of counts (or weights) of world points X (N, 2), rows top to bottom."""
        D = self.to_display(X)
        col = np.clip(np.floor(D[:, 0]).astype(int), 0, self.pixels - 1)
        row = np.clip(np.floor(D[:, 1]).astype(int), 0, self.pixels - 1)
        img = np.zeros((self.pixels, self.pixels))
        np.add.at(img, (row, col), 1.0 if weights is None else weights)
        return img

    def to_dict(self) -> dict[str, Any]:
        return {
            "lo": list(self.lo), "hi": list(self.hi), "pixels": self.pixels,
            "mapping": "px = (x1 - lo1) / h1, py = (hi2 - x2) / h2, h = (hi - lo) / pixels",
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DisplayFrame:
        return cls(tuple(d["lo"]), tuple(d["hi"]), int(d["pixels"]))


def plane_lift(problem) -> Callable[[np.ndarray], np.ndarray]:
    """Map points of the (x1, x2) plane to full states (other coordinates at the equilibrium).

    Problems with n > 2 (e.g. the force robot, x = (q, q')) are drawn in the plane of the first
    two coordinates with the remaining ones at the equilibrium's values (zero velocity)."""
    eq = np.asarray(problem.equilibrium, dtype=float)

    def lift(P: np.ndarray) -> np.ndarray:
        P = np.asarray(P, dtype=float)
        X = np.tile(eq, (P.shape[0], 1))
        X[:, :2] = P
        return X

    return lift


def _controller_rho(policy, X: np.ndarray) -> np.ndarray | None:
    """The controller's occupancy density rho at X, if it exposes one (``densities(X)[0]``)."""
    fn = getattr(policy, "densities", None)
    if not callable(fn):
        return None
    try:
        v = np.asarray(fn(X)[0], dtype=float).reshape(-1)
    except (DensnavError, ValueError, TypeError, IndexError):
        return None
    if v.shape[0] != X.shape[0] or not np.all(np.isfinite(v)):
        return None
    return v


def _properties(result, extra: dict[str, Any] | None) -> dict[str, dict[str, str]]:
    problem, policy = result.problem, result.policy
    ctrl: dict[str, Any] = {"type": type(policy).__name__}
    for attr in ("objective_predicted", "dictionary_spec", "solver", "status"):
        v = getattr(policy, attr, None)
        if isinstance(v, (int, float, str)):
            ctrl[attr] = v
    prov = getattr(policy, "provenance", None)
    if isinstance(prov, dict):
        ctrl["provenance"] = prov
    props = {
        "problem": {"name": str(problem.name),
                    "spec_json": json.dumps(problem.to_dict(), sort_keys=True, default=str)},
        "controller": {"summary_json": json.dumps(ctrl, sort_keys=True, default=str)},
        "evaluation": {"provenance_json": json.dumps(result.provenance, sort_keys=True,
                                                     default=str)},
    }
    extra = dict(extra or {})
    props["dataset"] = {"summary_json": json.dumps(extra.pop("dataset", None), sort_keys=True,
                                                   default=str)}
    for key, value in extra.items():
        props[key] = {"json": json.dumps(value, sort_keys=True, default=str)}
    return props


def write_recording(
    path: str | Path,
    result,
    *,
    pixels: int = 100,
    n_frames: int = 200,
    n_show: int = 64,
    arrows: int = 15,
    trail_frames: int = 10,
    extra_properties: dict[str, Any] | None = None,
) -> Path:
    """Write the rerun recording of an :class:`~densnav.evaluation.EvaluationResult`.

    Parameters
    ----------
    path
        Destination ``.rrd`` (written atomically: temporary file, then rename).
    result
        The evaluation.
    pixels
        Grid resolution P of the density images (P x P).
    n_frames
        Number of animation frames over the horizon.
    n_show
        Number of rollouts drawn (the first ones).
    arrows
        Vector-field arrows per axis.
    trail_frames
        Length of the animated trails, in frames.
    extra_properties
        More recording properties (e.g. ``dataset``: a JSON-able provenance summary).
    """
    import rerun as rr
    import rerun.blueprint as rrb

    os.environ.setdefault("CI", "1")
    problem = result.problem
    box = problem.box
    if box.n < 2:
        raise DensnavError(f"recording: needs a domain of dimension >= 2, the problem has n = "
                           f"{box.n}")
    lift = plane_lift(problem)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frame = DisplayFrame(tuple(box.lo[:2]), tuple(box.hi[:2]), int(pixels))
    sim = result.rollouts
    t, X_full = sim.t, sim.X
    X = X_full[..., :2]
    R, K, _ = X.shape
    fidx = np.unique(np.round(np.linspace(0, K - 1, min(n_frames, K))).astype(int))
    show = X[: min(n_show, R)]

    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(
                origin="/domain", name="domain: m(x,t), vector field, rollouts",
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics/series", name="metrics over time"),
                rrb.Spatial2DView(
                    origin="/", name="occupancy density rho",
                    contents=["/occupancy/**", "/domain/unsafe/**", "/domain/equilibrium",
                              "/domain/boundary"],
                ),
                rrb.TextDocumentView(origin="/summary", name="metrics"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )
    rec = rr.RecordingStream(APPLICATION_ID, send_properties=True)
    rec.save(str(tmp), default_blueprint=blueprint)
    rec.send_recording_name(f"{problem.name}: {type(result.policy).__name__}")
    props = _properties(result, extra_properties)
    props["display_frame"] = {"json": json.dumps(frame.to_dict())}
    for name, values in props.items():
        rec.send_property(name, rr.AnyValues(**values))

    # static geometry
    corners = np.array([[box.lo[0], box.lo[1]], [box.hi[0], box.lo[1]], [box.hi[0], box.hi[1]],
                        [box.lo[0], box.hi[1]], [box.lo[0], box.lo[1]]])
    rec.log("domain/boundary", rr.LineStrips2D([frame.to_display(corners)],
                                                colors=[200, 200, 200]), static=True)
    for region in problem.unsafe:
        name = rr.escape_entity_path_part(str(region.name))
        rec.log(f"domain/unsafe/{name}",
                rr.LineStrips2D([frame.to_display(region.shape.outline())], colors=[230, 40, 40],
                                radii=0.6,
                                labels=[f"{region.name} (gamma {region.gamma:g})"]),
                static=True)
    eq = np.asarray(problem.equilibrium, float)
    rec.log("domain/equilibrium", rr.Points2D(frame.to_display(eq[None, :2]), radii=1.5,
                                               colors=[255, 255, 255], labels=["equilibrium"]),
            static=True)
    peaks = [np.asarray(tm.basis.center, float)[:2] for tm in problem.terms
             if getattr(tm.basis, "center", None) is not None]
    if peaks:
        rec.log("domain/objective_peaks", rr.Points2D(frame.to_display(np.array(peaks)),
                                                       radii=1.5, colors=[255, 200, 0],
                                                       labels=["objective peak"] * len(peaks)),
                static=True)
    if result.center_rollout is not None:
        rec.log("domain/center_trajectory",
                rr.LineStrips2D([frame.to_display(result.center_rollout[:, :2])],
                                colors=[255, 255, 255],
                                radii=0.5, labels=["from the centre of delta_0"]), static=True)
    paths = frame.to_display(show[:, fidx])
    rec.log("domain/rollouts/paths", rr.LineStrips2D(list(paths), colors=[120, 180, 255, 90],
                                                    radii=0.2), static=True)

    # densities
    grid = lift(frame.cell_centers())
    mass = float(problem.initial.mass)
    cell_area = float(np.prod(frame.h))
    occ = frame.histogram(X.reshape(-1, 2), np.repeat(
        np.r_[0.5, np.ones(K - 2), 0.5][None] * sim.control_dt, R, axis=0).reshape(-1))
    occ *= mass / (R * cell_area)
    rec.log("occupancy/empirical", rr.DepthImage(occ.astype(np.float32), colormap="inferno"),
            static=True)
    rho_c = _controller_rho(result.policy, grid)
    if rho_c is not None:
        img = rho_c.reshape(frame.pixels, frame.pixels).astype(np.float32)
        rec.log("occupancy/controller", rr.DepthImage(img, colormap="inferno"), static=True)
    B = problem.bases(grid)  # (P*P, n_terms)
    W = problem.weights(t[fidx])  # (F, n_terms)
    m_frames = (W @ B.T).reshape(len(fidx), frame.pixels, frame.pixels).astype(np.float32)
    m_range = (float(min(0.0, m_frames.min())), float(max(m_frames.max(), 1e-12)))

    # vector field grid (display coordinates), evaluated per frame
    ax1 = np.linspace(box.lo[0], box.hi[0], arrows + 2)[1:-1]
    ax2 = np.linspace(box.lo[1], box.hi[1], arrows + 2)[1:-1]
    G1, G2 = np.meshgrid(ax1, ax2, indexing="xy")
    Xa = np.stack([G1.ravel(), G2.ravel()], 1)
    Xa_full = lift(Xa)
    spacing = 0.8 * min(np.diff(ax1)[0], np.diff(ax2)[0]) if arrows > 1 else 0.1
    u_max = float(np.max(problem.u_max))
    origins = frame.to_display(Xa)

    colors = (np.array(_palette(show.shape[0])) * 255).astype(np.uint8)
    for j, k in enumerate(fidx):
        rec.set_time(TIMELINE, duration=float(t[k]))
        rec.log("domain/objective_density",
                rr.DepthImage(m_frames[j], colormap="viridis", depth_range=m_range))
        Ua = np.asarray(result.policy(Xa_full, float(t[k])), dtype=float)[:, :2]
        tips = frame.to_display(Xa + Ua * spacing / u_max) - origins
        rec.log("domain/vector_field", rr.Arrows2D(vectors=tips, origins=origins,
                                                   colors=[220, 220, 220, 160], radii=0.15))
        rec.log("domain/rollouts/robots",
                rr.Points2D(frame.to_display(show[:, k]), radii=0.8, colors=colors))
        k0 = fidx[max(0, j - trail_frames)]
        seg = show[:, k0:k + 1]
        step = max(1, seg.shape[1] // 30)
        seg = np.concatenate([seg[:, ::step], seg[:, -1:]], axis=1) if seg.shape[1] > 1 else (
            np.repeat(seg, 2, axis=1))
        rec.log("domain/rollouts/trails",
                rr.LineStrips2D(list(frame.to_display(seg)), colors=colors, radii=0.3))
        rec.log("occupancy/transported",
                rr.DepthImage((frame.histogram(X[:, k]) * mass / (R * cell_area)).astype(
                    np.float32), colormap="inferno"))

    # metrics
    times = rr.TimeColumn(TIMELINE, duration=t)
    for name, values in result.series.items():
        rec.send_columns(f"metrics/series/{name}", indexes=[times],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
    rec.set_time(TIMELINE, duration=float(t[-1]))
    for key, value in final_scalars(result.metrics).items():
        rec.log(f"metrics/final/{key}", rr.Scalars(value))
    rec.log("summary", rr.TextDocument("```\n" + format_metrics_table(result.metrics) + "\n```",
                                       media_type="text/markdown"), static=True)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return path


def final_scalars(metrics: dict[str, Any]) -> dict[str, float]:
    """The numeric scalar metrics logged under ``/metrics/final`` (key -> value)."""
    out: dict[str, float] = {}
    for key, value in metrics.items():
        if isinstance(value, bool):
            out[key] = float(value)
        elif isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value):
            out[key] = float(value)
    for u in metrics.get("unsafe", []) or []:
        name = _safe(str(u["name"]))
        for k in ("entry_fraction", "occupation", "gamma"):
            out[f"unsafe/{name}/{k}"] = float(u[k])
    return out


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _palette(n: int) -> list[tuple[float, float, float]]:
    import colorsys

    return [colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.65, 1.0) for i in range(max(n, 1))][:n]


# ----------------------------------------------------------------------------- reading back
@dataclass
class EntityData:
    """Rows of one entity read back: times (or None for static) and component values."""

    path: str
    static: bool = False
    times: list[float] = field(default_factory=list)
    components: dict[str, list[Any]] = field(default_factory=dict)

    @property
    def n_rows(self) -> int:
        return max((len(v) for v in self.components.values()), default=0)


@dataclass
class RecordingContents:
    """What a ``recording.rrd`` holds (from :func:`read_recording`)."""

    path: Path
    application_id: str
    recording_id: str
    n_blueprints: int
    properties: dict[str, dict[str, Any]]
    entities: dict[str, EntityData]
    views: list[tuple[str, str]] = field(default_factory=list)

    def values(self, entity: str, component: str) -> list[Any]:
        """Component values of an entity, in time order."""
        ent = self.entities.get(entity)
        if ent is None:
            raise DensnavError(f"{self.path}: recording has no entity {entity!r}")
        if component not in ent.components:
            raise DensnavError(
                f"{self.path}: entity {entity!r} has no component {component!r} "
                f"(has {sorted(ent.components)})"
            )
        return ent.components[component]

    def scalar(self, entity: str) -> float:
        """The last Scalars value of an entity."""
        return float(np.asarray(self.values(entity, "Scalars:scalars")[-1]).reshape(-1)[0])

    def summary(self) -> str:
        """Human-readable description (``densnav replay --print``)."""
        lines = [f"recording {self.path}", f"  application {self.application_id}, recording id "
                 f"{self.recording_id}, {self.n_blueprints} blueprint(s) stored"]
        for kind, title in self.views:
            lines.append(f"  view {kind}: {title}")
        for name, props in sorted(self.properties.items()):
            text = ", ".join(f"{k}={_clip(v)}" for k, v in sorted(props.items()))
            lines.append(f"  property {name}: {text}")
        lines.append(f"  {len(self.entities)} entities:")
        for path, ent in sorted(self.entities.items()):
            span = "static" if ent.static or not ent.times else (
                f"{len(ent.times)} rows, {TIMELINE} {min(ent.times):g}..{max(ent.times):g} s")
            comps = ", ".join(sorted(c.split(":")[0] for c in ent.components)[:1]) or "-"
            lines.append(f"    {path:<40} {comps:<12} {span}")
        return "\n".join(lines)


def _clip(v: Any, n: int = 60) -> str:
    s = str(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def _unwrap(value: Any) -> Any:
    while isinstance(value, list) and len(value) == 1:
        value = value[0]
    return value


def read_recording(path: str | Path) -> RecordingContents:
    """Read a ``.rrd`` back with rerun's chunk reader (``rerun.chunk.RrdReader``).

    Raises
    ------
    DensnavError
        Missing, truncated or non-rerun file, or one without a recording store.
    """
    import rerun.chunk as rc

    path = Path(path)
    if path.is_dir():
        path = path / "recording.rrd"
    if not path.is_file():
        raise DensnavError(f"{path}: no such recording (run `densnav evaluate` first)")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = rc.RrdReader(path)
            recordings = reader.recordings()
            blueprints = reader.blueprints()
            if not recordings:
                raise DensnavError(f"{path}: rerun file holds no recording")
            chunks = list(reader.stream(store=recordings[0]).to_chunks())
            views = _blueprint_views(reader, blueprints[0]) if blueprints else []
    except (RuntimeError, ValueError, OSError) as exc:
        if isinstance(exc, DensnavError):
            raise
        msg = " ".join(str(exc).split())
        raise DensnavError(f"{path}: not a readable rerun recording ({msg})") from exc
    entities: dict[str, EntityData] = {}
    properties: dict[str, dict[str, Any]] = {}
    for chunk in chunks:
        ent_path = chunk.entity_path
        table = chunk.to_record_batch()
        names = [n for n in table.schema.names if n != "rerun.controls.RowId"]
        if ent_path.startswith("/__properties"):
            key = ent_path[len("/__properties"):].strip("/") or "recording"
            props = properties.setdefault(key, {})
            for n in names:
                props[n] = _unwrap(table.column(n).to_pylist())
            continue
        ent = entities.setdefault(ent_path, EntityData(ent_path, static=chunk.is_static))
        times = None
        if TIMELINE in names:
            col = table.column(TIMELINE).cast("int64").to_numpy()
            times = (col.astype(float) * 1e-9).tolist()
        for n in names:
            if n in chunk.timeline_names or n in ("log_time", "log_tick"):
                continue
            ent.components.setdefault(n, []).extend(table.column(n).to_pylist())
        if times is not None:
            ent.times.extend(times)
    # time order
    for ent in entities.values():
        if ent.times and all(len(v) == len(ent.times) for v in ent.components.values()):
            order = np.argsort(ent.times, kind="stable")
            ent.times = [ent.times[i] for i in order]
            ent.components = {k: [v[i] for i in order] for k, v in ent.components.items()}
    rec0 = recordings[0]
    return RecordingContents(
        path=path, application_id=rec0.application_id, recording_id=rec0.recording_id,
        n_blueprints=len(blueprints), properties=properties, entities=entities, views=views,
    )


def _blueprint_views(reader, store) -> list[tuple[str, str]]:
    """(view class, display name) of every view in a stored blueprint."""
    views = []
    for chunk in reader.stream(store=store).to_chunks():
        table = chunk.to_record_batch()
        names = table.schema.names
        if "ViewBlueprint:class_identifier" not in names:
            continue
        kinds = table.column("ViewBlueprint:class_identifier").to_pylist()
        titles = (table.column("ViewBlueprint:display_name").to_pylist()
                  if "ViewBlueprint:display_name" in names else [None] * len(kinds))
        views += [(str(_unwrap(k)), str(_unwrap(t))) for k, t in zip(kinds, titles, strict=True)]
    return sorted(views)


def decode_image(value: Any, fmt: Any) -> np.ndarray:
    """A DepthImage read back (buffer bytes + format) as a float array (height, width)."""
    buf = np.asarray(_unwrap(value) if not isinstance(value, (bytes, bytearray)) else value)
    fmt = _unwrap(fmt)
    dtype = {34: np.float32, 35: np.float64}.get(int(fmt["channel_datatype"]), np.float32)
    raw = np.asarray(buf, dtype=np.uint8).tobytes()
    return np.frombuffer(raw, dtype=dtype).reshape(int(fmt["height"]), int(fmt["width"]))
