"""`ArtifactStore`: the artifacts under one root folder, the one object stages and commands use.
Each method is the store's narrow public surface over the module that holds its concern
(`writer`, `query`, `maintenance`)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, List

from dishctl.errors import ArtifactError
from dishctl.store import maintenance, query
from dishctl.store.manifest import Artifact, ArtifactKey, Entry, problems, read_manifest
from dishctl.store.writer import StageWriter, lock_artifact, run_lock


class ArtifactStore:
    """Artifacts under one root folder (default `artifacts/`).

    `lock_wait_s`: how long a second writer of the same artifact waits for the first (0: refuse)."""

    def __init__(self, root: str | Path, lock_wait_s: float = 0.0):
        self.root = Path(root)
        self.lock_wait_s = float(lock_wait_s)
        if self.root.exists() and not self.root.is_dir():
            raise ArtifactError(f"artifact root {self.root}: is a file, not a folder")

    def path_of(self, key: ArtifactKey) -> Path:
        return self.root / key.run / f"iter-{key.iteration}" / key.name

    def writer(self, key: ArtifactKey, config: Any, inputs: list[Artifact] | None = None, *,
               seed: int | None = None, force: bool = False,
               validate: Callable[[Path], None] | None = None, replace_because: str | None = None) -> StageWriter:
        """The writer of `key` (see `StageWriter`). `replace_because`: why a stage replaces an
        up-to-date finished artifact (imitate extending a run), which a frozen run still refuses."""
        return StageWriter(self, key, config, list(inputs or []), seed, force, validate, replace_because)

    # ------------------------------------------------------------------ locking, freezing
    def _lock(self, key: ArtifactKey) -> int:
        """Take the exclusive flock of `key`'s writer; `ArtifactError` naming the holder if busy."""
        return lock_artifact(self.root, key, self.lock_wait_s)

    @contextmanager
    def run_lock(self, run: str) -> Iterator[None]:
        """Hold the run-level lock of `run` for the block (`pipeline`, `artifacts import`): a second
        holder refuses with one line naming the first (pid, host, since), or waits up to `lock_wait_s`.
        Independent of the artifact locks, which the stages inside the block take as usual."""
        with run_lock(self.root, run, self.lock_wait_s):
            yield

    def is_frozen(self, run: str) -> bool:
        return maintenance.is_frozen(self.root, run)

    def freeze(self, run: str, frozen: bool = True) -> None:
        maintenance.freeze(self.root, run, frozen)

    # ------------------------------------------------------------------ reading
    def _read(self, aid: str, path: Path) -> Artifact:
        """The artifact `aid` in folder `path` (an import's staging copy too), its manifest checked."""
        return read_manifest(aid, path)

    def find(self, key: ArtifactKey) -> Artifact | None:
        return query.find(self.root, key)

    def problems(self, art: Artifact) -> list[str]:
        """What is wrong with an artifact's payload ('<file>: <why>'), using the per-process hash cache."""
        return problems(art)

    def check(self, art: Artifact) -> Artifact:
        """`art` if every payload file matches its manifest (sha256, bytes); else `ArtifactError`."""
        return query.check(art)

    def get(self, key_or_id: ArtifactKey | str, stage: str | None = None, *, check: bool = True) -> Artifact:
        """A finished artifact by key or id, its files verified against the manifest (`check`);
        `ArtifactError` if missing (naming the registered command that makes it), corrupt or of another stage."""
        return query.get(self.root, key_or_id, stage, verify=check)

    def stale_reason(self, art: Artifact, config: Any, inputs: list[Artifact]) -> str | None:
        """Why `art` is not what `config` + `inputs` would make (None: it is up to date)."""
        return query.stale_reason(art, config, inputs)

    def up_to_date(self, key: ArtifactKey, config: Any, inputs: list[Artifact]) -> Artifact | None:
        """The finished artifact for `key` if it was made from this config and these inputs and its
        files are intact (a truncated payload is not up to date)."""
        return query.up_to_date(self.root, key, config, inputs)

    def iter_artifacts(self) -> Iterator[tuple[str, str, Path]]:
        """(id, status, path) for every artifact folder: status 'complete', 'partial' or 'corrupt'
        (a run, iteration or artifact folder that cannot be read is one 'corrupt' entry, not an error)."""
        return query.iter_artifacts(self.root)

    def entries(self) -> list[Entry]:
        """Every artifact folder; one unreadable manifest is a 'corrupt' entry, not an error."""
        return query.entries(self.root)

    def list(self) -> List[Entry]:
        """Entries that unpack as (id, status, artifact-or-None)."""
        return self.entries()

    # ------------------------------------------------------------------ maintenance
    def verify(self, aid: str | None = None) -> List[tuple[str, List[str]]]:
        """Re-hash payloads. Returns (id, problems) per complete or corrupt artifact (empty = intact)."""
        return maintenance.verify(self.root, aid)

    def replaced(self) -> List[Path]:
        """Folders of replaced artifacts kept aside (and leftovers of older dishctl versions)."""
        return maintenance.replaced(self.root)

    def kept_copies(self, aid: str) -> List[Path]:
        """The replaced copies of artifact `aid` kept under `.replaced/`, oldest first."""
        return maintenance.kept_copies(self.root, aid)

    def restore(self, aid: str, copy: str | None = None) -> tuple[Path, Path | None]:
        """Put a replaced copy of `aid` back in place (the newest, or the one whose folder name is
        `copy`); the artifact now in place, if any, is moved to `.replaced/` in turn (nothing is
        deleted). Returns (restored folder, where the displaced one went). Takes the artifact's lock."""
        return maintenance.restore(self.root, aid, copy, self.lock_wait_s)

    def gc(self, dry_run: bool = False) -> List[tuple[Path, int]]:
        """Delete the replaced artifacts kept aside; returns (folder, bytes) of each."""
        return maintenance.gc(self.root, dry_run)
