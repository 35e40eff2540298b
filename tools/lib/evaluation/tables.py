"""The paper's other tables in the evaluation report (``tools/evaluate --tables``).

* ``hysteresis``: Table I, the cyclic loading test at 0/50/100 g, run on the twin's parameter
  file now (tools/lib/hysteresisbench.py, a few seconds; definitions in docs/twin.md).
* ``ablation``: Table III, GRU vs LSTM × hidden × layers, from the JSON ``tools/train
  --ablation`` wrote (18 trainings do not fit the report's time budget: the report names the
  file, its settings and the command that made it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

TABLES = ("hysteresis", "ablation")
PAPER_TABLE3_NOTE = ("paper Table III: trained on the real robot's 20 400 samples on its "
                     "workstation; loss of its normalisation, not comparable in absolute value")


def hysteresis() -> dict[str, Any]:
    """Table I on the bundled twin parameters (seed 0, the tool's defaults)."""
    from hal.sim.twin import DEFAULT_PARAMS_PATH, Twin, TwinParams
    from tools.lib.hysteresisbench import table1

    params = TwinParams.from_toml(DEFAULT_PARAMS_PATH)
    return {"params": str(DEFAULT_PARAMS_PATH), "params_hash": Twin(params, 0).params_hash()[:16],
            "command": "tools/hysteresis --table-only", **table1(params)}


def ablation(path: str | Path) -> dict[str, Any]:
    """The rows ``tools/train --ablation`` wrote; ValueError when the file is not one."""
    try:
        doc = json.loads(Path(path).read_text())
        rows, settings = doc["configs"], doc["settings"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not an ablation file of tools/train --ablation ({exc})") from None
    return {"path": str(path), "settings": settings, "configs": rows}


def hysteresis_lines(res: dict[str, Any]) -> list[str]:
    lines = ["## Table I: tendon-sheath hysteresis on the twin", "",
             f"`{res['command']}` on `{Path(res['params']).name}` (params hash "
             f"`{res['params_hash']}`); cyclic test, definitions in docs/twin.md.", "",
             "| load | mean drift (mm) | paper | H_n | paper | mean stroke (mm) | paper |",
             "|---|---|---|---|---|---|---|"]
    for m in (0, 50, 100):
        k = f"table1_load{m}_"
        lines.append(f"| {m} g | {res[k + 'drift_mm']:.3f} | {res[k + 'drift_mm_paper']:.2f} | "
                     f"{res[k + 'hn']:.4f} | {res[k + 'hn_paper']:.4f} | "
                     f"{res[k + 'stroke_mm']:.2f} | {res[k + 'stroke_mm_paper']:.2f} |")
    return lines + [""]


def ablation_lines(res: dict[str, Any]) -> list[str]:
    from tools.lib.training.ablation import markdown_table

    settings = res["settings"]
    told = ", ".join(f"{k} {v}" for k, v in settings.items() if not isinstance(v, (dict, list)))
    return ["## Table III: GRU vs LSTM ablation", "",
            f"From `{res['path']}` ({told}). Loss and MAE of the normalised correction on the "
            f"validation split; the {PAPER_TABLE3_NOTE}.", "",
            markdown_table(res["configs"]).rstrip("\n"), ""]


LINES = {"hysteresis": hysteresis_lines, "ablation": ablation_lines}


def report_lines(tables: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for name in TABLES:
        if name in tables:
            lines = LINES[name](tables[name])
            out += lines[:2] + _carried_note(tables[name]) + lines[2:]   # heading, blank
    return out


def _carried_note(table: dict[str, Any]) -> list[str]:
    """Under the heading: where a table carried by ``--merge`` was made."""
    origin = table.get("carried_from")
    if not origin:
        return []
    return [f"† carried (`--merge`) from `{origin['command']}` on {origin['created']}, "
            f"commit `{origin['commit']}`.", ""]
