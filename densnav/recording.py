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
``/domain/unsafe/<name>``      LineStrips2D outline of every unsafe set (a moving one per frame)
``/domain/boundary``           LineStrips2D of the domain (static)
``/domain/equilibrium``        Points2D target equilibrium (static)
``/domain/objective_peaks``    Points2D centres of the objective's bases, if any (static)
``/domain/rollouts/robots``    Points2D of the shown rollouts, per frame
``/domain/rollouts/trails``    LineStrips2D of each shown rollout's recent path, per frame
``/domain/rollouts/paths``     LineStrips2D of the full decimated paths (static)
``/domain/center_trajectory``  LineStrips2D of the rollout from the centre of delta_0 (static)
``/domain/center_start``       Points2D its start (static)
``/domain/labels``             Points2D the white labels of the points above, coinciding ones
                               merged (static)
``/occupancy/empirical``       DepthImage: histogram of all rollouts over [0, T] (eq. 9 measure)
``/occupancy/transported``     DepthImage: histogram of the rollouts at each frame (P_t delta_0),
                               on cells 4 pixels wide
``/occupancy/controller``      DepthImage: the controller's rho, when it exposes one (static)

The occupancy images' colour range is clipped at the 95th percentile of their occupied cells
(the cell the robots park in holds nearly all the occupation); the values are unchanged.
The robots at t are drawn with the colour range of each frame. Labels of points that would
overlap (a target on the equilibrium) are merged into one.
``/metrics/series/<name>``     Scalars over sim_time (running objective, fractions, |u|)
``/metrics/final/<key>``       Scalars at sim_time = T, equal to metrics.json
``/summary``                   TextDocument with the metrics table (static)

Recording properties: ``problem``, ``controller``, ``dataset``, ``evaluation``,
``display_frame`` (JSON strings).

The stored blueprint (:func:`_blueprint`) opens paused at the first time with the side panels
collapsed; the running objective has its own plot, apart from the series of order one.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from densnav.display import DisplayFrame, plane_lift
from densnav.metrics import format_metrics_table
from densnav_data.errors import DensnavError

APPLICATION_ID = "densnav"
TIMELINE = "sim_time"

__all__ = ["APPLICATION_ID", "TIMELINE", "final_scalars", "frame_indices", "write_recording"]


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


#: the metric series drawn on one axis with the running objective kept apart (0..J vs 0..~1)
OBJECTIVE_SERIES = "objective_running"
#: share of the occupied cells below the top of the occupancy images' colour range (the target
#: cell holds almost all the occupation and would make every other cell black)
OCCUPANCY_QUANTILE = 0.95
#: the transported histogram P_t delta_0 is drawn on cells this many pixels wide
TRANSPORT_BLOCK = 4
#: 2-D draw order (higher on top): the full paths under the trails, the markers, the trajectory
#: from the centre of delta_0, the robots (parked on the target at the end) and the labels
#: (rerun's defaults: images -10, lines 20, points 30)
DRAW_ORDER = {"paths": 10.0, "centre": 35.0, "robots": 38.0, "labels": 40.0}


def _blueprint(rr: Any, rrb: Any, series: dict[str, np.ndarray], has_rho: bool,
               horizon: float, pixels: int) -> Any:
    """The stored layout: the domain on the left; on the right the running objective, the other
    series on their own axis, the occupancy images side by side, the metrics table. The side
    panels start collapsed and the time panel paused (the viewer opens at the first time)."""
    others = [f"/metrics/series/{n}" for n in series if n != OBJECTIVE_SERIES]
    values = [np.asarray(v, float) for n, v in series.items() if n != OBJECTIVE_SERIES]
    finite = np.concatenate([v[np.isfinite(v)] for v in values] or [np.zeros(1)])
    low, high = min(0.0, float(finite.min(initial=0.0))), float(finite.max(initial=1.0))
    # twice the data's height: the legend in the top right corner stays above the curves
    y_axis = rrb.ScalarAxis(range=(low, low + 2.0 * max(high - low, 1e-12)))
    marks = ["/domain/unsafe/**", "/domain/boundary", "/domain/equilibrium",
             "/domain/objective_peaks"]
    pad = 0.02 * pixels  # the same framing at every time, the domain's outline just inside
    bounds = rrb.VisualBounds2D(x_range=[-pad, pixels + pad], y_range=[-pad, pixels + pad])
    whole = rrb.TimeAxis(view_range=rr.TimeRange(  # the plots show [0, T], not around the cursor
        start=rr.TimeRangeBoundary.absolute(seconds=0.0),
        end=rr.TimeRangeBoundary.absolute(seconds=float(horizon))))
    occupancy = [
        rrb.Spatial2DView(origin="/", name="occupation over [0, T]",
                          contents=["/occupancy/empirical", *marks], visual_bounds=bounds),
        rrb.Spatial2DView(origin="/", name="robots at t (P_t delta_0)",
                          contents=["/occupancy/transported", *marks], visual_bounds=bounds),
    ]
    if has_rho:
        occupancy.append(rrb.Spatial2DView(origin="/", name="controller's rho",
                                           contents=["/occupancy/controller", *marks],
                                           visual_bounds=bounds))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/domain",
                              name="domain: m(x,t) (viridis), closed-loop field, rollouts",
                              visual_bounds=bounds),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics/series", name="running objective int m dt",
                                   contents=[f"/metrics/series/{OBJECTIVE_SERIES}"],
                                   axis_x=whole, plot_legend=rrb.PlotLegend(visible=False)),
                rrb.TimeSeriesView(origin="/metrics/series",
                                   name="rate m, |u|, distance to equilibrium, fractions",
                                   contents=others, axis_x=whole, axis_y=y_axis,
                                   plot_legend=rrb.PlotLegend(corner="RightTop")),
                rrb.Horizontal(*occupancy),
                rrb.TextDocumentView(origin="/summary", name="metrics"),
                row_shares=[0.9, 1.3, 1.3, 0.6],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, play_state="paused"),
        collapse_panels=False,
    )


def _clipped_range(images: np.ndarray) -> tuple[float, float]:
    """Colour range (0, the OCCUPANCY_QUANTILE of the occupied cells' values) of density images:
    the cells the robots only pass through stay visible next to the one they park in."""
    occupied = images[images > 0]
    if occupied.size == 0:
        return 0.0, 1.0
    return 0.0, float(max(np.quantile(occupied, OCCUPANCY_QUANTILE), 1e-300))


def _labelled(points: list[tuple[str, np.ndarray]], reach: np.ndarray) -> list[str]:
    """One label per point with the labels of points closer than ``reach`` (display units,
    per axis) merged onto the first of them (the others get an empty label): a target on
    the equilibrium reads "equilibrium = objective peak" instead of two labels on top of
    each other."""
    labels = [name for name, _ in points]
    for i, (_, pi) in enumerate(points):
        if not labels[i]:
            continue
        for j in range(i + 1, len(points)):
            if labels[j] and np.all(np.abs(points[j][1] - pi) < reach):
                labels[i] = f"{labels[i]} = {labels[j]}"
                labels[j] = ""
    return labels


@dataclass
class _Scene:
    """What every part of the recording draws from: the evaluation in the display frame."""

    result: Any
    frame: DisplayFrame
    lift: Any
    X: np.ndarray  # (R, K, 2) rollouts in the (x1, x2) plane
    show: np.ndarray  # the drawn rollouts
    fidx: np.ndarray  # the animation frames' sample indices
    rho: np.ndarray | None = None  # the controller's occupancy density on the pixel centres

    @property
    def problem(self) -> Any:
        return self.result.problem


def _log_geometry(rr: Any, rec: Any, sc: _Scene) -> None:
    """Static: the domain, unsafe sets, equilibrium, objective peaks, the paths, the trajectory
    from the centre of delta_0 (labelled at its start; coinciding labels merged)."""
    problem, frame = sc.problem, sc.frame
    rec.log("domain/boundary", rr.LineStrips2D([frame.to_display(problem.box.outline())],
                                                colors=[200, 200, 200]), static=True)
    for region in problem.unsafe:
        if region.moving:  # drawn per frame at its position (_log_frames)
            continue
        name = rr.escape_entity_path_part(str(region.name))
        rec.log(f"domain/unsafe/{name}",
                rr.LineStrips2D([frame.to_display(region.shape.outline())], colors=[230, 40, 40],
                                radii=0.6, labels=[f"{region.name} (gamma {region.gamma:g})"]),
                static=True)
    eq = frame.to_display(np.asarray(problem.equilibrium, float)[None, :2])[0]
    peaks = [frame.to_display(np.asarray(tm.basis.center, float)[:2]) for tm in problem.terms
             if getattr(tm.basis, "center", None) is not None]
    centre = sc.result.center_rollout
    start = [] if centre is None else [("start: centre of delta_0",
                                        frame.to_display(centre[0, :2]))]
    points = [("equilibrium", eq), *(("objective peak", p) for p in peaks), *start]
    # a label is about 30 x 4 display units at the default size (100 pixels per axis)
    labels = _labelled(points, np.array([0.3, 0.06]) * frame.pixels)
    keep = [i for i, text in enumerate(labels) if text]
    rec.log("domain/labels", rr.Points2D(np.array([points[i][1] for i in keep]), radii=0.01,
                                          colors=[255, 255, 255],
                                          draw_order=DRAW_ORDER["labels"],
                                          labels=[labels[i] for i in keep]), static=True)
    rec.log("domain/equilibrium", rr.Points2D(eq[None], radii=1.5, colors=[255, 255, 255]),
            static=True)
    if peaks:
        rec.log("domain/objective_peaks", rr.Points2D(np.array(peaks), radii=1.5,
                                                       colors=[255, 200, 0]), static=True)
    if centre is not None:
        rec.log("domain/center_trajectory",
                rr.LineStrips2D([frame.to_display(centre[:, :2])], colors=[255, 150, 0],
                                radii=0.6, draw_order=DRAW_ORDER["centre"]), static=True)
        rec.log("domain/center_start", rr.Points2D(start[0][1][None], radii=1.2,
                                                    colors=[255, 150, 0]), static=True)
    paths = frame.to_display(sc.show[:, sc.fidx])
    rec.log("domain/rollouts/paths", rr.LineStrips2D(list(paths), colors=[120, 170, 240, 110],
                                                    radii=0.12, draw_order=DRAW_ORDER["paths"]),
            static=True)


def _log_occupancy(rr: Any, rec: Any, sc: _Scene) -> None:
    """Static: the empirical occupancy of all rollouts over [0, T] and the controller's rho,
    each with its colour range clipped at :data:`OCCUPANCY_QUANTILE` of its occupied cells."""
    frame, X = sc.frame, sc.X
    R, K, _ = X.shape
    mass = float(sc.problem.initial.mass)
    cell_area = float(np.prod(frame.h))
    occ = frame.histogram(X.reshape(-1, 2), np.repeat(
        np.r_[0.5, np.ones(K - 2), 0.5][None] * sc.result.rollouts.control_dt, R,
        axis=0).reshape(-1))
    occ *= mass / (R * cell_area)
    rec.log("occupancy/empirical", rr.DepthImage(occ.astype(np.float32), colormap="inferno",
                                                 depth_range=_clipped_range(occ)), static=True)
    if sc.rho is not None:
        img = sc.rho.reshape(frame.pixels, frame.pixels).astype(np.float32)
        rec.log("occupancy/controller", rr.DepthImage(img, colormap="inferno",
                                                      depth_range=_clipped_range(img)),
                static=True)


def _transported(sc: _Scene) -> np.ndarray:
    """(F, P, P) density images of the rollouts at each frame (P_t delta_0), histogrammed on
    cells :data:`TRANSPORT_BLOCK` pixels wide (64 robots on 100 x 100 pixels are single dots)
    and drawn back on the pixel grid; each integrates to the mass of delta_0."""
    frame, X = sc.frame, sc.X
    R = X.shape[0]
    b = TRANSPORT_BLOCK if frame.pixels % TRANSPORT_BLOCK == 0 else 1
    coarse = DisplayFrame(frame.lo, frame.hi, frame.pixels // b)
    scale = float(sc.problem.initial.mass) / (R * float(np.prod(coarse.h)))
    ones = np.ones((b, b))
    return np.stack([np.kron(coarse.histogram(X[:, k]), ones) * scale
                     for k in sc.fidx]).astype(np.float32)


def _log_frames(rr: Any, rec: Any, sc: _Scene, arrows: int, trail_frames: int) -> None:
    """Per frame: m(x, t), the closed-loop field, the robots, their trails, P_t delta_0."""
    problem, frame, show, fidx = sc.problem, sc.frame, sc.show, sc.fidx
    box, t = problem.box, sc.result.rollouts.t
    transported = _transported(sc)
    B = problem.bases(sc.lift(frame.cell_centers()))  # (P*P, n_terms)
    W = problem.weights(t[fidx])  # (F, n_terms)
    m_frames = (W @ B.T).reshape(len(fidx), frame.pixels, frame.pixels).astype(np.float32)
    m_range = (float(min(0.0, m_frames.min())), float(max(m_frames.max(), 1e-12)))
    # vector field grid (display coordinates), evaluated per frame
    ax1 = np.linspace(box.lo[0], box.hi[0], arrows + 2)[1:-1]
    ax2 = np.linspace(box.lo[1], box.hi[1], arrows + 2)[1:-1]
    G1, G2 = np.meshgrid(ax1, ax2, indexing="xy")
    Xa = np.stack([G1.ravel(), G2.ravel()], 1)
    Xa_full = sc.lift(Xa)
    spacing = 0.8 * min(np.diff(ax1)[0], np.diff(ax2)[0]) if arrows > 1 else 0.1
    u_max = float(np.max(problem.u_max))
    origins = frame.to_display(Xa)
    colors = (np.array(_palette(show.shape[0])) * 255).astype(np.uint8)
    for j, k in enumerate(fidx):
        rec.set_time(TIMELINE, duration=float(t[k]))
        rec.log("domain/objective_density",
                rr.DepthImage(m_frames[j], colormap="viridis", depth_range=m_range))
        Ua = np.asarray(sc.result.policy(Xa_full, float(t[k])), dtype=float)[:, :2]
        tips = frame.to_display(Xa + Ua * spacing / u_max) - origins
        rec.log("domain/vector_field", rr.Arrows2D(vectors=tips, origins=origins,
                                                   colors=[255, 255, 255], radii=0.3))
        rec.log("domain/rollouts/robots",
                rr.Points2D(frame.to_display(show[:, k]), radii=1.1, colors=colors,
                            draw_order=DRAW_ORDER["robots"]))
        for region in problem.unsafe:
            if region.moving:
                outline = region.shape.outline() + region.offset(float(t[k]))[0][:2]
                rec.log(f"domain/unsafe/{rr.escape_entity_path_part(str(region.name))}",
                        rr.LineStrips2D([frame.to_display(outline)], colors=[230, 40, 40],
                                        radii=0.6, labels=[f"{region.name} (moving)"]))
        k0 = fidx[max(0, j - trail_frames)]
        seg = show[:, k0:k + 1]
        step = max(1, seg.shape[1] // 30)
        seg = np.concatenate([seg[:, ::step], seg[:, -1:]], axis=1) if seg.shape[1] > 1 else (
            np.repeat(seg, 2, axis=1))
        rec.log("domain/rollouts/trails",
                rr.LineStrips2D(list(frame.to_display(seg)), colors=colors, radii=0.25))
        rec.log("occupancy/transported", rr.DepthImage(  # colour range per frame
            transported[j], colormap="inferno",
            depth_range=(0.0, float(max(transported[j].max(), 1e-300)))))


def _log_metrics(rr: Any, rec: Any, result: Any) -> None:
    """The metric series over sim_time, the final scalars and the summary table."""
    t = result.rollouts.t
    times = rr.TimeColumn(TIMELINE, duration=t)
    for name, values in result.series.items():
        rec.send_columns(f"metrics/series/{name}", indexes=[times],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
    rec.set_time(TIMELINE, duration=float(t[-1]))
    for key, value in final_scalars(result.metrics).items():
        rec.log(f"metrics/final/{key}", rr.Scalars(value))
    rec.log("summary", rr.TextDocument("```\n" + format_metrics_table(result.metrics) + "\n```",
                                       media_type="text/markdown"), static=True)


def write_recording(
    path: str | Path,
    result: Any,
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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frame = DisplayFrame(tuple(box.lo[:2]), tuple(box.hi[:2]), int(pixels))
    X = result.rollouts.X[..., :2]
    R, K, _ = X.shape
    fidx = frame_indices(X, n_frames)
    lift = plane_lift(problem)
    scene = _Scene(result, frame, lift, X, X[: min(n_show, R)], fidx,
                   _controller_rho(result.policy, lift(frame.cell_centers())))
    rec = rr.RecordingStream(APPLICATION_ID, send_properties=True)
    rec.save(str(tmp), default_blueprint=_blueprint(rr, rrb, result.series,
                                                    scene.rho is not None,
                                                    float(result.rollouts.t[-1]), frame.pixels))
    rec.send_recording_name(f"{problem.name}: {type(result.policy).__name__}")
    props = _properties(result, extra_properties)
    props["display_frame"] = {"json": json.dumps(frame.to_dict())}
    for name, values in props.items():
        rec.send_property(name, rr.AnyValues(**values))
    _log_geometry(rr, rec, scene)
    _log_occupancy(rr, rec, scene)
    _log_frames(rr, rec, scene, arrows, trail_frames)
    _log_metrics(rr, rec, result)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return path


def frame_indices(X: np.ndarray, n_frames: int, motion_share: float = 0.75) -> np.ndarray:
    """Sample indices of the animation frames: every sample when there are at most
    ``n_frames``, else ``motion_share`` of the frames spread by the robots' mean motion and
    the rest evenly in time. Robots that park early (most of the horizon is the tail of the
    discounted objective) then move a little in every frame instead of jumping to the
    target between the first two.

    Parameters
    ----------
    X
        (R, K, 2) rollouts in the display plane.
    n_frames
        The most frames.
    """
    K = X.shape[1]
    if K <= n_frames:
        return np.arange(K)
    step = np.linalg.norm(np.diff(X, axis=1), axis=2).mean(axis=0)  # (K - 1,)
    motion = np.r_[0.0, np.cumsum(step)]
    motion = motion / motion[-1] if motion[-1] > 0 else np.linspace(0.0, 1.0, K)
    progress = motion_share * motion + (1.0 - motion_share) * np.linspace(0.0, 1.0, K)
    idx = np.searchsorted(progress, np.linspace(0.0, 1.0, n_frames), side="left")
    return np.unique(np.r_[0, np.clip(idx, 0, K - 1), K - 1])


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
