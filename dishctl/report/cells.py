"""How the report writes a number, a mean +- std, a Comp table cell, a model's name and a markdown
table; and the names it shares (the tasks, the models' display names)."""

from __future__ import annotations

import math
from typing import Any, Iterable

from dishctl.planning.evaluate import TRUE_PATH_METRICS
from dishctl.registry import DISH, MODELS
from dishctl.registry import TASKS as TASK_NAMES

TASKS = tuple(TASK_NAMES.names())
MODEL_NAMES = {e.name: e.facts["display"] for e in MODELS}


def fmt(v: Any, nd: int = 3) -> str:
    """A number with `nd` decimals ('–' for none, NaN or inf); a string as it is unless it reads as a number."""
    if v is None or v == "":
        return "–"
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            return v
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def table(header: list[str], rows: Iterable[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def mean_std(xs: list[float], nd: int = 3, signed: bool = False) -> str:
    if not xs:
        return "–"
    mu = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - mu) ** 2 for x in xs) / len(xs))
    return f"{mu:+.{nd}f} ± {sd:.{nd}f}" if signed else f"{mu:.{nd}f} ± {sd:.{nd}f}"


def cell(r: dict, m: str) -> str:
    """Our value of metric `m` in a Comp row: mean ± std, 'F' for a true-path metric of a row with a fall."""
    if r.get("fell") and m in TRUE_PATH_METRICS:
        return "F"
    v, s = r.get(m), r.get(f"{m}_std")
    if v is None:
        return "–"
    return f"{fmt(v)} ± {fmt(s)}"


def paper_cell(paper: dict | None, m: str) -> str:
    """The paper's value of one cell: 'F' where it reports a fall, '–' where it has no such row."""
    if paper is None or m not in paper:
        return "–"
    return "F" if paper[m] is None else fmt(paper[m], 3)


def model_label(model: str, iteration: int) -> str:
    base = MODEL_NAMES.get(model, model)
    if model == DISH:
        return "DISH" if iteration == 1 else ("DISH+" if iteration == 2 else f"DISH (L={iteration})")
    return base if iteration == 1 else f"{base} (L={iteration})"
