"""Looking after a store: re-hashing every payload (`verify`), the replaced artifacts kept aside
and putting one back (`replaced`, `kept_copies`, `restore`), deleting them (`gc`), and freezing a
run so that its finished artifacts are not replaced without --force (`freeze`)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, List

from dishctl.errors import ArtifactError, SchemaError
from dishctl.store import query
from dishctl.store.manifest import _HASHED, _REPLACED, FROZEN, MANIFEST, ArtifactKey, Entry, _split_id, problems
from dishctl.store.writer import _aside, lock_artifact


def is_frozen(root: Path, run: str) -> bool:
    return (root / run / FROZEN).is_file()


def freeze(root: Path, run: str, frozen: bool = True) -> None:
    p = root / run / FROZEN
    if not (root / run).is_dir():
        raise ArtifactError(f"run {run!r} not found under {root}")
    if frozen:
        p.write_text("Finished artifacts of this run are not replaced without --force "
                     f"(`dishctl artifacts freeze {run} --undo` removes this file).\n")
    else:
        p.unlink(missing_ok=True)


def verify(root: Path, aid: str | None = None) -> List[tuple[str, List[str]]]:
    """Re-hash payloads. Returns (id, problems) per complete or corrupt artifact (empty = intact)."""
    _HASHED.clear()  # verify re-reads every byte, whatever this process saw before
    if aid:
        try:
            arts: List[Any] = [query.get(root, aid, verify=False)]
        except (ArtifactError, SchemaError) as exc:
            try:
                present = (root / aid.strip("/") / MANIFEST).is_file()
            except OSError:
                present = False  # an unreadable folder: get's message says so
            if not present:
                raise
            return [(aid.strip("/"), [f"manifest: {exc}"])]
    else:
        arts = [e.artifact if e.artifact is not None else e for e in query.entries(root) if e.status != "partial"]
    results = []
    for a in arts:
        if isinstance(a, Entry):
            results.append((a.id, [f"manifest: {a.problem}"]))
        else:
            results.append((a.id, problems(a)))
    return results


def replaced(root: Path) -> List[Path]:
    """Folders of replaced artifacts kept aside (and leftovers of older dishctl versions)."""
    out: List[Path] = []
    if not root.is_dir():
        return out
    for run in (p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for it in (p for p in run.iterdir() if p.is_dir() and p.name.startswith("iter-")):
            out += sorted(p for p in (it / _REPLACED).glob("*") if p.is_dir()) if (it / _REPLACED).is_dir() else []
            out += sorted(p for p in it.glob(".trash-*") if p.is_dir())
    return out


def kept_copies(root: Path, aid: str) -> List[Path]:
    """The replaced copies of artifact `aid` kept under `.replaced/`, oldest first."""
    run, it, name = _split_id(aid)
    d = root / run / it / _REPLACED
    return sorted((p for p in d.glob(f"{name}-*") if p.is_dir() and p.name[len(name) + 1:][:1].isdigit()),
                  key=lambda p: p.name) if d.is_dir() else []


def restore(root: Path, aid: str, copy: str | None = None, lock_wait_s: float = 0.0) -> tuple[Path, Path | None]:
    """Put a replaced copy of `aid` back in place (see `ArtifactStore.restore`)."""
    run, it, name = _split_id(aid)
    kept = kept_copies(root, aid)
    if copy is not None:
        kept = [p for p in kept if p.name == copy]
    if not kept:
        raise ArtifactError(f"artifact {aid}: no replaced copy kept under {root / run / it / _REPLACED}"
                            + (f" named {copy!r}" if copy else ""))
    src = kept[-1]
    if not (src / MANIFEST).is_file():
        raise ArtifactError(f"{src}: not a finished artifact (no {MANIFEST})")
    fd = lock_artifact(root, ArtifactKey(run, int(it[5:]), name), lock_wait_s)
    try:
        final = root / run / it / name
        aside = None
        if final.exists():
            aside = _aside(final)
            os.replace(final, aside)
        os.replace(src, final)
    finally:
        os.close(fd)
    return final, aside


def gc(root: Path, dry_run: bool = False) -> List[tuple[Path, int]]:
    """Delete the replaced artifacts kept aside; returns (folder, bytes) of each."""
    out = []
    for p in replaced(root):
        size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
        if not dry_run:
            shutil.rmtree(p)
        out.append((p, size))
    return out
