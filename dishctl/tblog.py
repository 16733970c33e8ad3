"""TensorBoard scalars beside a stage's CSV log: the optional `tensorboard` extra.

`open_scalar_log(log_dir, step_key, groups)` returns `(log, note)`: `log(row)` is called with
every row the training loop writes to its CSV (a dict of column -> number) and adds each finite
number as the scalar `<group>/<column>` at step `row[step_key]`; `note` is one line for the user
saying where the scalars go, or, without the extra, how to get them. Without the extra `log` is
None and training runs as before: TensorBoard is a view of the CSV, never a requirement.

A resumed run rewrites the CSV rows past its checkpoint; here the writer opens at the first row
with TensorBoard's `purge_step`, so the scalars a killed run wrote past that step are dropped too.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

INSTALL_HINT = "pip install 'dishctl[tensorboard]'"


class ScalarLog:
    """Rows of numbers -> TensorBoard scalars (see the module docstring). Close it (or use it as a
    context manager) before the folder is hashed: events are buffered."""

    def __init__(self, log_dir: str | Path, step_key: str, groups: Iterable[tuple[str, tuple[str, ...]]] = (),
                 default_group: str = "charts", strip_prefix: bool = False):
        self.log_dir = Path(log_dir)
        self.step_key = step_key
        self.groups = list(groups)
        self.default_group = default_group
        self.strip_prefix = strip_prefix
        self._writer: Any = None

    def tag(self, key: str) -> str:
        """'<group>/<key>': the first group with a prefix that `key` starts with, else the default.
        With `strip_prefix` the matched prefix is dropped (`held_elbo` -> `held/elbo`)."""
        for group, prefixes in self.groups:
            for p in prefixes:
                if key.startswith(p):
                    name = key[len(p):].lstrip("_") if self.strip_prefix and key != p else key
                    return f"{group}/{name or key}"
        return f"{self.default_group}/{key}"

    def __call__(self, row: dict[str, Any]) -> None:
        step = int(row[self.step_key])
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.log_dir), purge_step=step, flush_secs=10)
        for k, v in row.items():
            if k == self.step_key or not isinstance(v, (int, float)) or not math.isfinite(v):
                continue
            self._writer.add_scalar(self.tag(k), float(v), step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "ScalarLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def available() -> str | None:
    """None when TensorBoard scalars can be written here, else why not (one short phrase)."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:  # torch's wrapper needs the `tensorboard` package
        return "the tensorboard package is not installed"
    except Exception as exc:  # noqa: BLE001  (a broken install, e.g. a protobuf it does not support)
        first = (str(exc).strip().splitlines() or [""])[0][:120]
        return f"torch.utils.tensorboard does not import: {type(exc).__name__}: {first}"
    return None


def open_scalar_log(log_dir: str | Path, step_key: str, groups: Iterable[tuple[str, tuple[str, ...]]] = (),
                    watch: str | Path | None = None, **kw: Any) -> tuple[ScalarLog | None, str]:
    """(the logger, or None without the extra; the one line to show when the run starts).
    `watch`: the folder to give `tensorboard --logdir` (default: log_dir)."""
    why = available()
    if why is not None:
        return None, f"TensorBoard scalars: off ({why}: {INSTALL_HINT} for live curves; the CSV log has every number)"
    return ScalarLog(log_dir, step_key, groups, **kw), \
        f"TensorBoard scalars: {log_dir} (watch with `tensorboard --logdir {watch or log_dir}`)"

