"""Reading a ``recording.rrd`` back (``densnav replay --print``, the tests): entities,
properties and the stored blueprint's views, with rerun's chunk reader."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav.recording import TIMELINE
from densnav_data.errors import DensnavError

__all__ = ["EntityData", "RecordingContents", "decode_image", "read_recording"]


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
    #: view display name -> the entity queries it shows
    view_contents: dict[str, list[str]] = field(default_factory=dict)
    #: the blueprint's panels and viewport (e.g. ``/time_panel``) -> component values
    blueprint: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: every entity of the stored blueprint (views, their axes, containers) -> component values
    blueprint_rows: dict[str, dict[str, Any]] = field(default_factory=dict)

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
            bp_rows = _blueprint_rows(reader, blueprints[0]) if blueprints else {}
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
        n_blueprints=len(blueprints), properties=properties, entities=entities,
        views=_blueprint_views(bp_rows), view_contents=_view_contents(bp_rows),
        blueprint={k: v for k, v in bp_rows.items() if not k.startswith(("/view/",
                                                                          "/container/"))},
        blueprint_rows=bp_rows,
    )


def _blueprint_rows(reader, store) -> dict[str, dict[str, Any]]:
    """Every entity of a stored blueprint with its components' last values."""
    rows: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=store).to_chunks():
        table = chunk.to_record_batch()
        comps = rows.setdefault(chunk.entity_path, {})
        for n in table.schema.names:
            if n.startswith("rerun.controls") or n in chunk.timeline_names:
                continue
            values = table.column(n).to_pylist()
            if values:
                comps[n] = _unwrap(values[-1])
    return rows


def _blueprint_views(rows: dict[str, dict[str, Any]]) -> list[tuple[str, str]]:
    """(view class, display name) of every view in a stored blueprint."""
    return sorted((str(c["ViewBlueprint:class_identifier"]),
                   str(c.get("ViewBlueprint:display_name")))
                  for c in rows.values() if "ViewBlueprint:class_identifier" in c)


def _view_contents(rows: dict[str, dict[str, Any]]) -> dict[str, list[str]]:
    """View display name -> its contents queries."""
    out = {}
    for path, comps in rows.items():
        if "ViewBlueprint:class_identifier" in comps:
            query = rows.get(f"{path}/ViewContents", {}).get("ViewContents:query", [])
            out[str(comps.get("ViewBlueprint:display_name"))] = (
                [query] if isinstance(query, str) else list(query or []))
    return out


def decode_image(value: Any, fmt: Any) -> np.ndarray:
    """A DepthImage read back (buffer bytes + format) as a float array (height, width)."""
    buf = np.asarray(_unwrap(value) if not isinstance(value, (bytes, bytearray)) else value)
    fmt = _unwrap(fmt)
    dtype = {34: np.float32, 35: np.float64}.get(int(fmt["channel_datatype"]), np.float32)
    raw = np.asarray(buf, dtype=np.uint8).tobytes()
    return np.frombuffer(raw, dtype=dtype).reshape(int(fmt["height"]), int(fmt["width"]))
