"""Reading the users' text files (CSV logs, problem TOML): UTF-8, with one-line refusals.

A leading byte-order mark (Excel's "CSV UTF-8") is dropped; a UTF-16 file, a binary file or a
byte that is not UTF-8 is refused naming the file and the line.
"""

from __future__ import annotations

from pathlib import Path

from densnav_data.errors import DensnavError

__all__ = ["read_utf8"]


def read_utf8(p: Path, what: str = "text") -> str:
    """The text of the file ``p`` (a ``what`` file: ``"CSV"``, ``"TOML"``), decoded as UTF-8.

    Raises
    ------
    DensnavError
        UTF-16 (a UTF-16 byte-order mark), binary data (NUL bytes), or a byte that is not
        UTF-8 (its line named).
    """
    raw = p.read_bytes()
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise DensnavError(f"{p}: the file is UTF-16; save it as UTF-8 (for a CSV in Excel: "
                           "CSV UTF-8)")
    if b"\x00" in raw:
        raise DensnavError(f"{p}: binary data (NUL bytes), not a UTF-8 {what} text file")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise DensnavError(
            f"{p}: line {line} is not UTF-8 (byte 0x{raw[exc.start]:02x}); save the {what} "
            "file as UTF-8"
        ) from None
