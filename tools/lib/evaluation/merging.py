"""Carry the results of an earlier evaluation into this one (``tools/evaluate --merge``).

Why: a full evaluation runs in real time on the twin, about 4.5 minutes per controller and
run on the 2-core VM, so re-running every controller after retraining one model costs hours.
Only the results of controller-task pairs this run did not measure are carried, each marked
with the command, commit and time that measured it, and only from a run made with the same
protocol (source, task speed, quick, sample rate): numbers from another protocol would not
compare. The other tables (``--tables``) this run did not make are carried the same way, so
re-running two controllers does not drop Table I and III from the report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

PROTOCOL_KEYS = ("source", "speed_mm_s", "quick", "sample_hz")


class MergeError(ValueError):
    """The earlier results cannot be carried; the message says why."""


def load(path: str | Path) -> dict[str, Any]:
    """An earlier ``--json``; MergeError when it is unreadable or not one."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise MergeError(f"--merge {path}: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), list) \
            or any(k not in doc for k in (*PROTOCOL_KEYS, "command", "commit", "created")):
        raise MergeError(f"--merge {path}: not the JSON of tools/evaluate --json")
    return doc


def check_protocol(earlier: dict[str, Any], now: dict[str, Any], path: str | Path) -> None:
    """MergeError unless ``earlier`` was measured as ``now`` (the keys ``now`` has of
    PROTOCOL_KEYS: the tool checks what it knows before it runs, the source after)."""
    differ = [k for k in PROTOCOL_KEYS if k in now and earlier[k] != now[k]]
    if differ:
        raise MergeError(f"--merge {path}: measured with another protocol ("
                         + ", ".join(f"{k} {earlier[k]!r}, now {now[k]!r}" for k in differ)
                         + ")")


def merge(doc: dict[str, Any], earlier: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """``doc`` with the earlier results of the controller-task pairs it lacks put first, and
    the earlier tables it lacks, each with ``carried_from`` (an entry carried before keeps its
    original provenance)."""
    check_protocol(earlier, doc, path)
    have = {(e["controller"], e["task"]) for e in doc["results"]}
    origin = {"file": str(path), "command": earlier["command"], "commit": earlier["commit"],
              "created": earlier["created"]}
    carried = [dict(e, carried_from=e.get("carried_from") or origin)
               for e in earlier["results"] if (e["controller"], e["task"]) not in have]
    tables = dict(doc.get("tables") or {})
    for name, table in (earlier.get("tables") or {}).items():
        if name not in tables:
            tables[name] = dict(table, carried_from=table.get("carried_from") or origin)
    return dict(doc, results=carried + doc["results"], tables=tables)
