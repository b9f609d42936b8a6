"""The benchmark suite's table: one line per problem x method, notes on what did not run."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

_COLUMNS = (
    ("problem", "problem", "{}"),
    ("method", "method", "{}"),
    ("J", "objective", None),
    ("J predicted", "objective_predicted", "{:.4g}"),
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
        parts = [f"{u['occupation_discounted']:.2g}/{u['gamma']:g}"
                 for u in row.get("unsafe", [])]
        return ", ".join(parts) if parts else "-"
    value = row.get(key)
    if value is None:
        return "-"
    text = fmt.format(value)
    if key == "objective_predicted" and row.get("objective_predicted_interval"):
        lo, hi = row["objective_predicted_interval"]
        text += f" [{lo:.4g}, {hi:.4g}]"
    if key == "optimality_ratio" and _hard_violation(row):
        text += " (unsafe)"
    return text


def _problem_notes(rows: Sequence[dict[str, Any]], problem: str) -> list[str]:
    """The reference's make-up and the chain's trivial bound for one problem."""
    out = []
    ref = next((r for r in rows if r["problem"] == problem and r["method"] == "reference"
                and r.get("status") == "ok"), None)
    attained = (ref.get("info") or {}).get("attained_by") if ref else None
    if attained:
        who = ", ".join(f"{m} {f:.0%}" for m, f in sorted(attained.items(), key=lambda kv: -kv[1])
                        if f > 0)
        out.append(f"  J_ref: open loop {ref['info']['open_loop']:.4g}; best per state attained "
                   f"by {who or 'the open-loop optimiser only'}")
    bound = next(((r.get("info") or {}).get("objective_upper_bound") for r in rows
                  if r["problem"] == problem and (r.get("info") or {}).get("objective_upper_bound")
                  is not None), None)
    if bound is not None:
        out.append(f"  trivial bound mass0 max b / lambda = {bound:.4g}")
    return out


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
            out.extend(_problem_notes(rows, prev))
            out.append("")
        prev = r["problem"]
        out.append("  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)).rstrip())
    if prev is not None:
        out.extend(_problem_notes(rows, prev))
    notes = [f"  {r['problem']} / {r['method']}: {r['status']}" for r in rows
             if r.get("status", "ok") != "ok"]
    out.append("")
    out.append("J: (int delta_0) E[int_0^inf m(x(t), t) dt] (MC, tail beyond the horizon "
               "included); J predicted: the method's own prediction; J/J_ref on the reference's "
               "initial states, J_ref per state the best of the open-loop optimum and every "
               "admissible closed-loop rollout; (unsafe): enters a gamma = 0 set, so the ratio "
               "is not comparable; occupation: eq. (9) discounted like the objective, over the "
               "horizon / gamma.")
    if notes:
        out.append("not run:")
        out.extend(notes)
    return "\n".join(out)
