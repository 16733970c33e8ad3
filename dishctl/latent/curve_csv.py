"""The fit's curve as CSV: one row per epoch, the union of the rows' columns (an evaluation's
columns are empty on the epochs without one)."""

from __future__ import annotations

from pathlib import Path


def write_curve_csv(curve: list[dict[str, float]], path: str | Path) -> None:
    keys: list[str] = []
    for r in curve:
        keys += [k for k in r if k not in keys]
    with open(path, "w") as f:
        f.write(",".join(keys) + "\n")
        for r in curve:
            f.write(",".join("" if k not in r else f"{r[k]:.6g}" for k in keys) + "\n")
