"""The benchmark suite's table: one line per problem x method, notes on what did not run."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

_COLUMNS = (
    ("problem", "problem", "{}"),
    ("method", "method", "{}"),
    ("J", "objective", None),
    ("J/J_ref", "optimality_ratio", "{:.3f}"),
    ("unsafe entry", "unsafe_entry_fraction", "{:.3f}"),
    ("occupation / gamma", "occupation", None),
    ("converged", "converged_fraction", "{:.3f}"),
    ("solve s", "solve_seconds", "{:.2f}"),
)


def _hard_violation(row: dict[str, Any]) -> bool:
    """A gamma = 0 set was entered by some rollout."""
    return any(u["gamma"] == 0 and u["entry_fraction"] > 0 for u in row.get("unsafe") or [])


def _cell(row: dict[str, Any], key: str, fmt: str | None) -> str:
    if row.get("status", "ok") != "ok" and key not in ("problem", "method"):
        return row["status"].split(":")[0] + " (see notes)" if key == "objective" else ""
    if key == "objective":
        if row.get("objective_mc") is None:
            return "-"
        return f"{row['objective_mc']:.4g} +- {row['objective_mc_stderr']:.2g}"
    if key == "occupation":
        parts = [f"{u['occupation']:.2g}/{u['gamma']:g}" for u in row.get("unsafe", [])]
        return ", ".join(parts) if parts else "-"
    value = row.get(key)
    if value is None:
        return "-"
    text = fmt.format(value)
    if key == "optimality_ratio" and _hard_violation(row):
        text += " (unsafe)"
    return text


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The suite table as aligned text (one line per problem x method), with notes below
    naming every method that did not run (n/a or failed) and why."""
    header = [c[0] for c in _COLUMNS]
    body = [[_cell(r, key, fmt) for _, key, fmt in _COLUMNS] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(header)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [line, "-" * len(line)]
    prev = None
    for r, b in zip(rows, body, strict=True):
        if prev is not None and r["problem"] != prev:
            out.append("")
        prev = r["problem"]
        out.append("  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)).rstrip())
    notes = [f"  {r['problem']} / {r['method']}: {r['status']}" for r in rows
             if r.get("status", "ok") != "ok"]
    out.append("")
    out.append("J: (int delta_0) E[int_0^inf m(x(t), t) dt] (MC, tail beyond the horizon "
               "included); J/J_ref on the reference's initial states; (unsafe): enters a "
               "gamma = 0 set, so the ratio is not comparable; occupation: eq. (9) over the "
               "horizon / gamma.")
    if notes:
        out.append("not run:")
        out.extend(notes)
    return "\n".join(out)
