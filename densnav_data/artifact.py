"""Self-describing artifact files: named numpy arrays plus a JSON header, in one ``.npz``.

Operator models, controllers and other small results are stored this way. The header always
holds ``schema`` (``"densnav.<kind>"``), ``schema_version`` and whatever the kind adds (dictionary
spec, provenance...). Files are written atomically (temporary file, then rename), so a crash
never leaves a half-written artifact, and read with ``allow_pickle=False``.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.atomic import usual_mode
from densnav_data.errors import DensnavError
from densnav_data.limits import check_memory

_HEADER_KEY = "__header__"


@dataclass
class Artifact:
    """An artifact read from disk: its JSON ``header`` and its ``arrays``."""

    header: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    path: Path | None = None

    @property
    def kind(self) -> str:
        """The declared kind: ``header["schema"]`` without its ``"densnav."`` prefix."""
        return str(self.header.get("schema", "")).removeprefix("densnav.")

    def array(self, name: str) -> np.ndarray:
        """The array ``name``, or a :class:`DensnavError` naming the file and the missing key."""
        try:
            return self.arrays[name]
        except KeyError:
            raise DensnavError(
                f"{self.path}: artifact of kind {self.header.get('schema')!r} has no array "
                f"{name!r} (has {sorted(self.arrays)})"
            ) from None


def write_artifact(
    path: str | os.PathLike,
    kind: str,
    header: dict[str, Any],
    arrays: dict[str, np.ndarray],
    *,
    schema_version: int = 1,
    overwrite: bool = True,
) -> Path:
    """Write an artifact of ``kind`` to ``path`` (``.npz``), atomically.

    Parameters
    ----------
    path
        Destination file.
    kind
        Artifact kind, e.g. ``"operator_model"`` or ``"controller"``.
    header
        JSON-serialisable metadata.
    arrays
        Named numeric arrays.
    schema_version
        Version of this kind's layout.
    overwrite
        If False and ``path`` exists, raise :class:`DensnavError`.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise DensnavError(f"{path}: already exists (pass overwrite=True / --overwrite)")
    if _HEADER_KEY in arrays:
        raise DensnavError(f"artifact array name {_HEADER_KEY!r} is reserved")
    full_header = {"schema": f"densnav.{kind}", "schema_version": schema_version, **header}
    try:
        blob = json.dumps(full_header, sort_keys=True, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise DensnavError(f"{path}: header is not JSON-serialisable: {exc}") from exc
    payload = {name: np.asarray(a) for name, a in arrays.items()}
    for name, a in payload.items():
        if a.dtype == object:
            raise DensnavError(f"{path}: array {name!r} has dtype object; only numeric arrays")
    payload[_HEADER_KEY] = np.frombuffer(blob, dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **payload)
        os.chmod(tmp, usual_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


@contextlib.contextmanager
def header_fields(path: Any, kind: str) -> Iterator[None]:
    """Turn a loader's TypeError / KeyError / ValueError / IndexError / AttributeError on a
    crafted header (a field of the wrong JSON type, a missing field) into one
    :class:`DensnavError` line naming the file."""
    try:
        yield
    except DensnavError as exc:
        if str(path) in str(exc):
            raise
        raise DensnavError(f"{path}: {exc}") from exc
    except KeyError as exc:
        raise DensnavError(f"{path}: malformed {kind} artifact (missing field {exc})") from exc
    except (TypeError, ValueError, IndexError, AttributeError) as exc:
        first = (str(exc).splitlines() or [""])[0][:160]
        raise DensnavError(f"{path}: malformed {kind} artifact (a field of the wrong type or "
                           f"shape: {first})") from exc


def _unpacked_bytes(path: Path) -> int:
    """The bytes the arrays of the ``.npz`` file ``path`` take once read, from their ``.npy``
    headers (read before any data, so a small file of huge compressed arrays is refused)."""
    total = 0
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            total += int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    return total


def read_artifact(path: str | os.PathLike, kind: str | None = None, *,
                  max_schema_version: int = 1) -> Artifact:
    """Read and validate an artifact of ``kind`` (None: of any kind; see :attr:`Artifact.kind`).

    Raises
    ------
    DensnavError
        If the file is missing, not an artifact, of another kind, or of a newer schema version.
    """
    path = Path(path)
    if not path.is_file():
        raise DensnavError(f"{path}: no such file")
    try:
        check_memory(f"{path}: reading the artifact's arrays", _unpacked_bytes(path),
                     "is this file a densnav artifact?")
        with np.load(path, allow_pickle=False) as npz:
            if _HEADER_KEY not in npz.files:
                raise DensnavError(f"{path}: not a densnav artifact (no header)")
            header = json.loads(npz[_HEADER_KEY].tobytes().decode())
            if not isinstance(header, dict):
                raise DensnavError(f"{path}: artifact header is not a JSON object")
            arrays = {k: npz[k] for k in npz.files if k != _HEADER_KEY}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, UnicodeDecodeError) as exc:
        if isinstance(exc, DensnavError):
            raise
        raise DensnavError(f"{path}: not a readable densnav artifact ({exc})") from exc
    schema = header.get("schema")
    if kind is None:
        expected = str(schema)
        ok = isinstance(schema, str) and schema.startswith("densnav.")
    else:
        expected = f"densnav.{kind}"
        ok = schema == expected
    if not ok:
        raise DensnavError(
            f"{path}: expected a {expected if kind else 'densnav.<kind>'!r} artifact, found "
            f"{schema!r}"
        )
    version = header.get("schema_version")
    if not isinstance(version, int) or version > max_schema_version:
        raise DensnavError(
            f"{path}: {expected} schema version {version!r} is not supported "
            f"(this densnav reads <= {max_schema_version})"
        )
    return Artifact(header=header, arrays=arrays, path=path)
