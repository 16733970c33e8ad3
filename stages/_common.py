"""What every stage shares: its result type, the progress callback, and the standard preamble."""

from __future__ import annotations

import importlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable, Iterator, Protocol

from dishctl.errors import NotBuiltError

from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter

TB_DIR = "tb"  # TensorBoard events inside an artifact, beside its CSV log


class Progress(Protocol):
    """Progress callback: `progress(done, total, description, **info)`; total may be None."""

    def __call__(self, done: float, total: float | None, description: str = "", **info: Any) -> None: ...


def no_progress(done: float, total: float | None, description: str = "", **info: Any) -> None:
    return None


@dataclass
class StageResult:
    """What a stage returns: the artifact, and whether it was already up to date."""

    artifact: Artifact
    up_to_date: bool = False
    summary: dict[str, Any] = field(default_factory=dict)


def reuse_or_none(store: ArtifactStore, key: ArtifactKey, stage_cfg: Any, inputs: list[Artifact],
                  force: bool) -> StageResult | None:
    """The 'up to date' short cut: same config and same inputs -> do nothing."""
    if force:
        return None
    done = store.up_to_date(key, stage_cfg, inputs)
    return StageResult(done, up_to_date=True) if done is not None else None


ProgressFn = Callable[..., None]


def note(progress: Any, text: str) -> None:
    """One line for the user now, through the progress callback's `note` if it has one (the CLI's
    adapter prints it above its bars)."""
    fn = getattr(progress, "note", None)
    if callable(fn):
        fn(text)


@contextmanager
def tensorboard_scalars(w: StageWriter, progress: Any, step_key: str, groups: list[tuple[str, tuple[str, ...]]],
                        **kw: Any) -> Iterator[Callable[[dict[str, Any]], None] | None]:
    """The row callback writing TensorBoard scalars into <artifact>/tb (None without the optional
    extra), announced through `note` as the run starts; closed (flushed) before the artifact is hashed."""
    from dishctl.tblog import open_scalar_log

    log, line = open_scalar_log(w.dir / TB_DIR, step_key, groups, watch=w.store.root / w.key.run, **kw)
    note(progress, line)
    try:
        yield log
    finally:
        if log is not None:
            log.close()


def load_stage(name: str) -> ModuleType:
    """The module `stages.<name>`; a stage that does not exist yet is a `NotBuiltError`."""
    try:
        return importlib.import_module(f"stages.{name}")
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("stages"):
            raise NotBuiltError(f"stage {name!r} is not built yet") from None
        raise
