"""A report folder: ``summary.md`` (markdown sections, tables, linked PNGs) + PNGs + ``results.json``.

    rep = Report("reports/roundtrip", "Tokenizer depth round trip")
    rep.section("Table I a", markdown_text)
    rep.image(plots.plot_roc(roc, rep.path("roc.png")), "ROC")
    rep.write(results_dict)          # -> summary.md, results.json; returns the folder

JSON: numpy scalars/arrays become numbers/lists, tuples lists; NaN becomes ``null`` and +-inf the
strings ``"inf"`` / ``"-inf"`` (strict JSON has neither).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_path


def to_jsonable(x: Any) -> Any:
    """Recursively convert numpy / torch / tuples / non-finite floats for strict JSON."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        if math.isnan(x):
            return None
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return x
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(path, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


class Report:
    """Collects markdown sections and images, then writes ``summary.md`` and ``results.json`` in ``folder``."""

    def __init__(self, folder, title: str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.title = title
        self.parts: list[str] = []

    def path(self, name: str) -> Path:
        """Where a file of the report goes (inside the folder)."""
        return self.folder / name

    def section(self, heading: str, body: str) -> "Report":
        self.parts.append(f"## {heading}\n\n{body.rstrip()}\n")
        return self

    def text(self, body: str) -> "Report":
        self.parts.append(body.rstrip() + "\n")
        return self

    def image(self, path, caption: str) -> "Report":
        rel = Path(path).resolve().relative_to(self.folder.resolve()).as_posix()
        self.parts.append(f"![{caption}]({rel})\n\n*{caption}*\n")
        return self

    def write(self, results: Any = None) -> Path:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        md = f"# {self.title}\n\n_generated {stamp} by sawam.analysis_\n\n" + "\n".join(self.parts)
        with atomic_path(self.folder / "summary.md") as tmp:
            tmp.write_text(md)
        if results is not None:
            write_json(self.folder / "results.json", results)
        return self.folder
