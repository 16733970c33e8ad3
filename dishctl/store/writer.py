"""Writing one artifact atomically as its only writer (`StageWriter`), the flocks that make it the
only one (an artifact's lock, a run's lock), and what a manifest records of how it was made (the
command line, the git commit, wall and CPU seconds)."""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

from dishctl import __version__
from dishctl.configio import config_hash
from dishctl.errors import ArtifactError, DataError, DishError, UpToDateError
from dishctl.store.manifest import (
    _LOCKS,
    _PARTIAL,
    _REPLACED,
    _RESOURCES,
    MANIFEST,
    MANIFEST_SCHEMA,
    Artifact,
    ArtifactKey,
    _to_jsonable,
    sha256_file,
)
from dishctl.store.payload import check_payload

if TYPE_CHECKING:  # the writer is handed its store; the store module imports this one
    from dishctl.store.core import ArtifactStore


def _stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")


def _aside(final: Path) -> Path:
    """Where the artifact folder `final` is kept when it is replaced: `.replaced/<name>-<UTC stamp>`."""
    return final.parent / _REPLACED / f"{final.name}-{_stamp()}"


def invocation() -> str:
    """The command line that is making an artifact, as a user would retype it."""
    argv = list(sys.argv)
    if argv and Path(argv[0]).name in ("dishctl", "__main__.py", "cli.py"):
        return shlex.join(["dishctl", *argv[1:]])
    return shlex.join([Path(argv[0]).name if argv else "python", *argv[1:]])


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have ended."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def flock(root: Path, filename: str, what: str, busy: str, wait_s: float) -> int:
    """Open `<root>/.locks/<filename>` and take its exclusive flock, waiting up to `wait_s` for a
    holder (then `ArtifactError` with `busy` and the holder's pid, host and start time, which each
    holder writes into the file for the next comer's message)."""
    # one folder of lock files at the root, so a run's own folder (a shipped, frozen one) stays untouched
    d = root / _LOCKS
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / filename, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise ArtifactError(f"{what}: cannot create its folder or lock "
                            f"({exc.strerror or type(exc).__name__}: {exc.filename})") from None
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                holder = _holder(fd)
                os.close(fd)
                waited = f" (waited {wait_s:.0f} s)" if wait_s > 0 else ""
                raise ArtifactError(f"{busy} ({holder}){waited}; wait for it to finish, then rerun") from None
            time.sleep(0.2)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}, since {_now()}".encode(), 0)
    return fd


def _holder(fd: int) -> str:
    """Who holds the lock file `fd` ('pid .. on .., since ..'), or 'unknown'."""
    holder = ""
    for _ in range(40):  # the holder writes its pid just after taking the lock: give it 2 s
        try:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
        except OSError:
            break
        if holder:
            break
        time.sleep(0.05)
    return holder or "unknown"


def lock_artifact(root: Path, key: ArtifactKey, wait_s: float) -> int:
    """Take the exclusive flock of `key`'s writer; `ArtifactError` naming the holder if busy."""
    return flock(root, f"{key.run}+iter-{key.iteration}+{key.name}.lock", f"artifact {key.id}",
                 f"artifact {key.id} is being written by another dishctl process", wait_s)


@contextmanager
def run_lock(root: Path, run: str, wait_s: float) -> Iterator[None]:
    """Hold the run-level lock of `run` for the block (see `ArtifactStore.run_lock`)."""
    fd = flock(root, f"{run}.run.lock", f"run {run}", f"run {run!r} is in use by another dishctl process", wait_s)
    try:
        yield
    finally:
        os.close(fd)


class StageWriter:
    """Context manager writing one artifact atomically, as its only writer. See the module docstring.

    On entry it takes the artifact's lock (a second writer of the same artifact refuses with one
    line, or waits up to the store's `lock_wait_s`), verifies every input's files against their
    manifests, and refuses to replace a finished artifact of a frozen run without `force`. On a clean
    exit it checks the payload (`check_payload`, then `validate(dir)` if given), writes the
    manifest, moves a replaced artifact to `<run>/iter-<l>/.replaced/<name>-<stamp>/` (kept until
    `ArtifactStore.gc`) and renames the partial folder into place.
    """

    def __init__(self, store: "ArtifactStore", key: ArtifactKey, config: Any, inputs: list[Artifact],
                 seed: int | None, force: bool, validate: Callable[[Path], None] | None = None,
                 replace_because: str | None = None):
        self.store, self.key, self.seed, self.force = store, key, seed, force
        self.replace_because = replace_because
        self.config = _to_jsonable(config)
        self.inputs = inputs
        self.validate = validate
        self.final = store.path_of(key)
        self.dir = self.final.parent / (_PARTIAL + key.name)
        self.metrics: dict[str, Any] = {}
        self.extra: dict[str, Any] = {}
        self.started = _now()
        self._t0 = (time.perf_counter(), _cpu_seconds())
        self.artifact: Artifact | None = None
        self._lock_fd: int | None = None
        self._replacing: str | None = None  # why the finished artifact is replaced

    def __enter__(self) -> "StageWriter":
        self._lock_fd = self.store._lock(self.key)
        try:
            self._prepare()
        except BaseException:
            self._unlock()
            raise
        return self

    def _prepare(self) -> None:
        for a in self.inputs:
            self.store.check(a)
        if self.final.exists():
            why: str | None
            try:
                old = self.store.find(self.key)
            except ArtifactError as exc:
                old, why = None, f"its manifest is unreadable ({exc})"
            else:
                why = self.store.stale_reason(old, self.config, self.inputs) if old is not None else "it is unfinished"
            why = why or self.replace_because
            if why is None and not self.force:
                # A finished artifact made from this very config and these inputs is never redone
                # without --force (or a stage's stated reason, such as extending it); a stale one
                # (config or inputs changed) is rebuilt, as `dvc repro` does, and the old one is kept aside.
                raise UpToDateError(f"artifact {self.key.id} already exists and is up to date; pass --force to redo it")
            why = why or "--force"
            if self.store.is_frozen(self.key.run) and not self.force:
                raise ArtifactError(
                    f"artifact {self.key.id} belongs to the frozen run {self.key.run!r} and would be replaced because "
                    f"{why}; check the command (or pass --force to replace it; the old one is kept under "
                    f"{_REPLACED}/ until `dishctl artifacts gc`)"
                )
            self._replacing = why
            if old is not None:
                self.extra["replaced_config_hash"] = old.manifest.get("config_hash")
        self.dir.mkdir(parents=True, exist_ok=True)
        marker = self.dir / ".config_hash"
        h = config_hash({"config": self.config, "inputs": [a.digest for a in self.inputs]})
        # A partial folder left by a run with a different config or inputs is stale: start clean.
        if marker.is_file() and marker.read_text().strip() != h:
            shutil.rmtree(self.dir)
            self.dir.mkdir(parents=True)
        marker.write_text(h)

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    def __exit__(self, exc_type, exc, tb) -> None:
        # on an exception the partial folder stays for resumption; nothing looks complete
        try:
            if exc_type is None:
                self._commit()
            elif self.dir.is_dir():
                (self.dir / _RESOURCES).write_text(json.dumps(self._resources()))
        finally:
            self._unlock()

    def _resources(self) -> dict[str, float]:
        """Wall and CPU seconds (this process and its finished children) of this call, plus those of
        the interrupted calls the partial folder was resumed from."""
        wall, cpu = time.perf_counter() - self._t0[0], _cpu_seconds() - self._t0[1]
        try:
            before = json.loads((self.dir / _RESOURCES).read_text())
            wall, cpu = wall + float(before["wall_s"]), cpu + float(before["cpu_s"])
            calls = int(before.get("calls", 1)) + 1
        except (OSError, ValueError, KeyError, TypeError):
            calls = 1
        return {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "calls": calls}

    def _commit(self) -> None:
        try:
            check_payload(self.dir)
            if self.validate is not None:
                self.validate(self.dir)
        except DishError as exc:
            kept = "the previous artifact is kept" if self.final.exists() else "nothing was written"
            raise DataError(f"refused to finish artifact {self.key.id}: {exc}; {kept}") from None
        files = {}
        for p in sorted(self.dir.rglob("*")):
            if p.is_file() and p.name not in (MANIFEST, ".config_hash", MANIFEST + ".tmp", _RESOURCES):
                rel = p.relative_to(self.dir).as_posix()
                files[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        aside = None
        if self.final.exists():
            aside = _aside(self.final)
            self.extra["replaced"] = {"kept_at": aside.relative_to(self.store.root).as_posix(),
                                      "why": self._replacing or "--force"}
        manifest = {
            "schema_version": MANIFEST_SCHEMA,
            "id": self.key.id,
            "run": self.key.run,
            "iteration": self.key.iteration,
            "stage": self.key.stage,
            "variant": self.key.variant,
            "config": self.config,
            "config_hash": config_hash(self.config),
            "inputs": [{"id": a.id, "stage": a.stage, "digest": a.digest} for a in self.inputs],
            "files": files,
            "dishctl_version": __version__,
            "git_commit": git_commit(),
            "seed": self.seed,
            "command": invocation(),
            "started": self.started,
            "finished": _now(),
            "resources": self._resources(),
            "metrics": _to_jsonable(self.metrics),
            **({"extra": _to_jsonable(self.extra)} if self.extra else {}),
        }
        (self.dir / ".config_hash").unlink(missing_ok=True)
        (self.dir / _RESOURCES).unlink(missing_ok=True)
        tmp = self.dir / (MANIFEST + ".tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps(manifest, indent=2, sort_keys=True))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.dir / MANIFEST)
        if aside is not None:
            aside.parent.mkdir(exist_ok=True)
            os.replace(self.final, aside)  # kept, never deleted here: `artifacts gc` removes it
        os.replace(self.dir, self.final)
        self.artifact = Artifact(self.key.id, self.final, manifest)

