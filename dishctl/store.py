"""The versioned artifact store: every stage run reads and writes artifacts here.

Layout (one folder per finished stage run)::

    <root>/<run>/iter-<l>/<stage>[-<variant>]/
        manifest.json      schema version, stage, resolved config + hash, inputs (id + digest),
                           files (sha256, bytes), package version, git commit, seed, times, metrics
        ...payload         HDF5 datasets, torch checkpoints (tensors only), CSV logs, plots
    <root>/<run>/iter-<l>/.partial-<stage>[-<variant>]/
        work in progress: resumable scratch of an unfinished run; never listed as complete

Artifact ids are the relative path `<run>/iter-<l>/<stage>[-<variant>]`.

How a stage uses it (`stages/*.py`)::

    key = ArtifactKey(run=cfg.run, iteration=l, stage="fit-latent", variant="dish")
    inputs = [store.get(ArtifactKey(cfg.run, l, "collect-rollouts"))]      # ArtifactError if absent
    done = store.up_to_date(key, stage_cfg, inputs)                        # -> Artifact | None
    if done and not force: return done                                     # "up to date"
    with store.writer(key, stage_cfg, inputs, seed=cfg.seed, force=force) as w:
        ... write payload files into w.dir (may already hold a previous partial attempt) ...
        w.metrics.update(elbo=..., recon_rms=...)
    return w.artifact                                                      # complete after the block

The writer renames `.partial-*` to the final folder only when the block exits without an exception,
so a killed or interrupted stage never leaves something that looks complete; its partial folder is
kept (not deleted) so long work can resume from checkpoints inside it.
Loading never runs code: `load_torch` uses `torch.load(weights_only=True)`; YAML uses safe_load.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import hashlib
import json
import math
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, List

from pydantic import BaseModel

from dishctl import __version__
from dishctl.configio import canonical_json, config_hash
from dishctl.errors import ArtifactError, DataError, DishError, SchemaError, UpToDateError

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
_PARTIAL = ".partial-"
_RESOURCES = ".resources.json"  # an unfinished artifact's wall / CPU seconds so far (resumed calls add up)
_REPLACED = ".replaced"   # <run>/iter-<l>/.replaced/<name>-<UTC stamp>/: replaced artifacts, kept until gc
_LOCKS = ".locks"         # <root>/.locks/<run>+iter-<l>+<name>.lock: flock held by the one writer of an artifact
FROZEN = "FROZEN"         # <run>/FROZEN: the run's finished artifacts are never replaced without --force
_REQUIRED = ("schema_version", "id", "stage", "config", "config_hash", "inputs", "files")

# How each stage's artifact is made, for the remedy of a missing-artifact error and the report's
# lineage: filled by the stage declarations (`stages._common.Stage`), {variant} standing for the
# first word of the artifact's variant (its default where the id has none).
MAKE_COMMANDS: dict[str, tuple[str, str]] = {}


def register_make_command(stage: str, template: str, default_variant: str = "") -> None:
    """Record the command that makes `stage`'s artifacts ({run}, {it}, {variant} filled in)."""
    MAKE_COMMANDS[stage] = (template, default_variant)


def _load_stage_declarations() -> None:
    """Import the stage declarations (which register their commands) if nobody has yet: the store
    is usable without the CLI, and its remedies should not depend on what was imported first."""
    if MAKE_COMMANDS:
        return
    try:
        from stages._common import all_stages
    except ImportError:  # the library without the stages package: no remedies
        return
    all_stages()


def make_command(stage: str, run: str, iteration: Any, variant: str | None) -> str | None:
    """The command that makes the artifact (stage, run, iteration, variant), or None if unknown."""
    _load_stage_declarations()
    if stage not in MAKE_COMMANDS:
        return None
    template, default = MAKE_COMMANDS[stage]
    return template.format(run=run, it=iteration, variant=(variant or default).split("-")[0])


@dataclass(frozen=True)
class ArtifactKey:
    run: str
    iteration: int
    stage: str
    variant: str | None = None

    @property
    def name(self) -> str:
        return f"{self.stage}-{self.variant}" if self.variant else self.stage

    @property
    def id(self) -> str:
        return f"{self.run}/iter-{self.iteration}/{self.name}"


@dataclass
class Artifact:
    """A finished artifact: its folder and its manifest."""

    id: str
    path: Path
    manifest: dict[str, Any]

    @property
    def stage(self) -> str:
        return self.manifest["stage"]

    @property
    def metrics(self) -> dict[str, Any]:
        return self.manifest.get("metrics", {})

    @property
    def digest(self) -> str:
        """Identity of the content: hash of the payload file hashes and the config hash."""
        return hashlib.sha256(
            canonical_json({"files": self.manifest["files"], "config": self.manifest["config_hash"]}).encode()
        ).hexdigest()

    def file(self, name: str) -> Path:
        p = self.path / name
        if name not in self.manifest.get("files", {}) or not p.is_file():
            raise ArtifactError(f"artifact {self.id}: has no payload file {name!r}")
        return p


def _split_id(aid: str) -> tuple[str, str, str]:
    """(run, 'iter-<l>', name) of an artifact id '<run>/iter-<l>/<name>'."""
    parts = aid.strip("/").split("/")
    if len(parts) != 3 or not parts[1].startswith("iter-") or not parts[1][5:].isdigit():
        raise ArtifactError(f"artifact id {aid!r}: expected <run>/iter-<l>/<stage>[-variant]")
    return parts[0], parts[1], parts[2]


def _stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")


def _aside(final: Path) -> Path:
    """Where the artifact folder `final` is kept when it is replaced: `.replaced/<name>-<UTC stamp>`."""
    return final.parent / _REPLACED / f"{final.name}-{_stamp()}"


# (resolved path, mtime_ns, size) -> sha256: each payload is hashed once per process while unchanged
_HASHED: dict[tuple[str, int, int], str] = {}


def file_problem(path: Path, meta: Any) -> str | None:
    """Why `path` does not match its manifest entry {sha256, bytes}, or None when it does."""
    if not isinstance(meta, dict) or not isinstance(meta.get("sha256"), str) or not isinstance(meta.get("bytes"), int):
        return "manifest entry has no sha256/bytes"
    try:
        st = path.stat()
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror or type(exc).__name__})"
    if not path.is_file():
        return "not a file"
    if st.st_size != meta["bytes"]:
        return f"size {st.st_size} != {meta['bytes']} bytes in the manifest (truncated or replaced)"
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    digest = _HASHED.get(key)
    if digest is None:
        try:
            digest = sha256_file(path)
        except OSError as exc:
            return f"unreadable ({exc.strerror or type(exc).__name__})"
        _HASHED[key] = digest
    return None if digest == meta["sha256"] else "sha256 mismatch (corrupt)"


def _config_diff(old: Any, new: Any, prefix: str = "", limit: int = 6) -> list[str]:
    """Dotted keys whose values differ between two JSON-able configs: ['a.b: 1 -> 2', ...]."""
    out: list[str] = []
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new), key=str):
            if len(out) >= limit:
                break
            key = f"{prefix}.{k}" if prefix else str(k)
            if k not in old:
                out.append(f"{key}: (absent) -> {json.dumps(new[k], default=str)[:60]}")
            elif k not in new:
                out.append(f"{key}: {json.dumps(old[k], default=str)[:60]} -> (absent)")
            else:
                out.extend(_config_diff(old[k], new[k], key, limit - len(out)))
        if not prefix and len(out) >= limit:
            out.append("...")
        return out
    if canonical_json(old) != canonical_json(new):
        out.append(f"{prefix or '(config)'}: {json.dumps(old, default=str)[:60]} -> {json.dumps(new, default=str)[:60]}")
    return out


def _nan_tensors(obj: Any) -> tuple[int, int]:
    """(tensors holding NaN, floating tensors) inside a loaded torch payload."""
    import torch

    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() or obj.is_complex():
            return int(bool(torch.isnan(obj).any())), 1
        return 0, 0
    items = obj.values() if isinstance(obj, dict) else obj if isinstance(obj, (list, tuple)) else ()
    bad = total = 0
    for v in items:
        b, t = _nan_tensors(v)
        bad, total = bad + b, total + t
    if isinstance(obj, float) and math.isnan(obj):
        bad, total = bad + 1, total + 1
    return bad, total


def check_payload(directory: Path) -> None:
    """Refuse degenerate outputs before an artifact is finished: a torch payload with NaN tensors."""
    for p in sorted(directory.glob("*.pt")):
        if not p.is_file() or p.name.startswith("ckpt_"):  # history checkpoints: latest.pt stands for them
            continue
        try:
            payload = load_torch(p, "payload")
        except ArtifactError:
            continue  # not a torch file this check can judge; its stage's reader owns its format
        bad, total = _nan_tensors(payload)
        if bad:
            raise DataError(f"{p.name}: {bad} of {total} tensors contain NaN (training diverged)")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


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


def _extends(old: Any, new: Any) -> bool:
    """Whether config `new` is `old` with fields added and nothing else changed, under the same
    `config_schema`: a field added to a config model (at a default that keeps the behaviour of the
    code before it) leaves the artifacts made before it up to date; a change meant to make them
    stale bumps `CONFIG_SCHEMA_VERSION`, which differs here."""
    if not isinstance(old, dict) or not isinstance(new, dict) or "config_schema" not in old:
        return False

    def covers(o: Any, n: Any) -> bool:
        if isinstance(o, dict) and isinstance(n, dict):
            return all(k in n and covers(v, n[k]) for k, v in o.items())
        return bool(o == n)

    return covers(old, new)


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have ended."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _to_jsonable(cfg: Any) -> Any:
    if isinstance(cfg, BaseModel):
        return cfg.model_dump(mode="json")
    return json.loads(canonical_json(cfg))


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


@dataclass
class Entry:
    """One artifact folder as `ArtifactStore.list` sees it."""

    id: str
    status: str  # 'complete' | 'partial' | 'corrupt'
    path: Path
    artifact: Artifact | None = None
    problem: str | None = None  # why a 'corrupt' entry cannot be read

    def __iter__(self):  # unpacks as (id, status, artifact), the shape `list` always had
        return iter((self.id, self.status, self.artifact))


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
        return self._flock(f"{key.run}+iter-{key.iteration}+{key.name}.lock", f"artifact {key.id}",
                           f"artifact {key.id} is being written by another dishctl process")

    @contextmanager
    def run_lock(self, run: str) -> Iterator[None]:
        """Hold the run-level lock of `run` for the block (`pipeline`, `artifacts import`): a second
        holder refuses with one line naming the first (pid, host, since), or waits up to `lock_wait_s`.
        Independent of the artifact locks, which the stages inside the block take as usual."""
        fd = self._flock(f"{run}.run.lock", f"run {run}", f"run {run!r} is in use by another dishctl process")
        try:
            yield
        finally:
            os.close(fd)

    def _flock(self, filename: str, what: str, busy: str) -> int:
        """Open `<root>/.locks/<filename>` and take its exclusive flock; the holder's pid, host and
        start time are written into it for the next comer's message."""
        # one folder of lock files at the root, so a run's own folder (a shipped, frozen one) stays untouched
        d = self.root / _LOCKS
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd = os.open(d / filename, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ArtifactError(f"{what}: cannot create its folder or lock "
                                f"({exc.strerror or type(exc).__name__}: {exc.filename})") from None
        deadline = time.monotonic() + self.lock_wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = ""
                    for _ in range(40):  # the holder writes its pid just after taking the lock: give it 2 s
                        try:
                            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                        except OSError:
                            break
                        if holder:
                            break
                        time.sleep(0.05)
                    holder = holder or "unknown"
                    os.close(fd)
                    waited = f" (waited {self.lock_wait_s:.0f} s)" if self.lock_wait_s > 0 else ""
                    raise ArtifactError(f"{busy} ({holder}){waited}; wait for it to finish, then rerun") from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}, since {_now()}".encode(), 0)
        return fd

    def is_frozen(self, run: str) -> bool:
        return (self.root / run / FROZEN).is_file()

    def freeze(self, run: str, frozen: bool = True) -> None:
        p = self.root / run / FROZEN
        if not (self.root / run).is_dir():
            raise ArtifactError(f"run {run!r} not found under {self.root}")
        if frozen:
            p.write_text("Finished artifacts of this run are not replaced without --force "
                         f"(`dishctl artifacts freeze {run} --undo` removes this file).\n")
        else:
            p.unlink(missing_ok=True)

    # ------------------------------------------------------------------ reading
    def _read(self, aid: str, path: Path) -> Artifact:
        try:
            manifest = json.loads((path / MANIFEST).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"artifact {aid}: unreadable manifest ({exc})") from None
        if not isinstance(manifest, dict):
            raise ArtifactError(f"artifact {aid}: corrupt manifest (not a JSON object)")
        ver = manifest.get("schema_version")
        if ver != MANIFEST_SCHEMA:
            raise SchemaError(
                f"artifact {aid}: manifest schema_version {ver!r}, this dishctl reads {MANIFEST_SCHEMA}"
            )
        missing = [k for k in _REQUIRED if k not in manifest]
        if missing:
            raise ArtifactError(f"artifact {aid}: corrupt manifest: missing {', '.join(map(repr, missing))}")
        files, inputs = manifest["files"], manifest["inputs"]
        if not isinstance(files, dict) or not all(
                isinstance(m, dict) and isinstance(m.get("sha256"), str) and isinstance(m.get("bytes"), int)
                for m in files.values()):
            raise ArtifactError(f"artifact {aid}: corrupt manifest: 'files' must map names to {{sha256, bytes}}")
        if not isinstance(inputs, list) or not all(isinstance(i, dict) and "id" in i and "digest" in i for i in inputs):
            raise ArtifactError(f"artifact {aid}: corrupt manifest: 'inputs' must be a list of {{id, digest}}")
        return Artifact(aid, path, manifest)

    @staticmethod
    def _has_manifest(aid: str, path: Path) -> bool:
        """Whether `path` holds a manifest; `ArtifactError` naming the folder if it cannot be read."""
        try:
            return (path / MANIFEST).is_file()
        except OSError as exc:  # e.g. a folder of another user's, mode 700
            raise ArtifactError(f"artifact {aid}: cannot read its folder {path} "
                                f"({exc.strerror or type(exc).__name__})") from None

    def find(self, key: ArtifactKey) -> Artifact | None:
        p = self.path_of(key)
        return self._read(key.id, p) if self._has_manifest(key.id, p) else None

    def problems(self, art: Artifact) -> list[str]:
        """What is wrong with an artifact's payload ('<file>: <why>'), using the per-process hash cache."""
        out = []
        for name, meta in art.manifest["files"].items():
            why = file_problem(art.path / name, meta)
            if why:
                out.append(f"{name}: {why}")
        return out

    def check(self, art: Artifact) -> Artifact:
        """`art` if every payload file matches its manifest (sha256, bytes); else `ArtifactError`."""
        bad = self.problems(art)
        if bad:
            more = f" (+{len(bad) - 1} more)" if len(bad) > 1 else ""
            raise ArtifactError(f"artifact {art.id}: {art.path / bad[0].split(':')[0]}: {bad[0].split(': ', 1)[1]}{more}; "
                                "`dishctl artifacts verify` lists every problem")
        return art

    def get(self, key_or_id: ArtifactKey | str, stage: str | None = None, *, check: bool = True) -> Artifact:
        """A finished artifact by key or id, its files verified against the manifest (`check`);
        `ArtifactError` if missing, corrupt or of another stage."""
        aid = key_or_id.id if isinstance(key_or_id, ArtifactKey) else str(key_or_id).strip("/")
        path = self.root / aid
        if ".." in Path(aid).parts or not self._has_manifest(aid, path):
            raise ArtifactError(self._missing(aid, path, key_or_id if isinstance(key_or_id, ArtifactKey) else None))
        art = self._read(aid, path)
        if stage is not None and art.stage != stage:
            raise ArtifactError(f"artifact {aid} is a {art.stage!r} artifact, expected {stage!r}")
        return self.check(art) if check else art

    def _missing(self, aid: str, path: Path, key: ArtifactKey | None) -> str:
        """The message for an artifact that is not there: why, and how to make it or where it is."""
        msg = f"artifact {aid!r} not found under {self.root}"
        if (path.parent / (_PARTIAL + path.name)).exists():
            return msg + " (it exists but is unfinished: rerun the stage that makes it to resume)"
        parts = Path(aid).parts
        if ".." in parts or len(parts) != 3 or not parts[1].startswith("iter-"):
            return msg + " (artifact ids look like <run>/iter-<l>/<stage>[-<variant>])"
        run, it, name = parts
        hints = self._missing_hints(run, it, name, key)
        if not (self.root / run).is_dir():
            msg += f"; there is no run {run!r}"
        return msg + ("; " + " ".join(hints) if hints else "")

    def _missing_hints(self, run: str, it: str, name: str, key: ArtifactKey | None) -> list[str]:
        """Hints for a missing `run/it/name`: the command that makes it, then other runs that have it."""
        elsewhere = self._runs_having(run, it, name)
        hints = []
        cmd = self._make_command_for(run, it, name, key)
        if cmd:
            hints.append(f"make it with `{cmd}`")
        if elsewhere:
            hints.append("or use " + ", ".join(f"--run {r}" for r in elsewhere) + " (has it)")
        return hints

    def _runs_having(self, run: str, it: str, name: str) -> list[str]:
        """Runs other than `run` with a finished `it/name` artifact, by name."""
        try:
            return [r.name for r in sorted(self.root.iterdir()) if r.is_dir() and r.name != run
                    and (r / it / name / MANIFEST).is_file()] if self.root.is_dir() else []
        except OSError:  # another run's folder is unreadable: no hint from there
            return []

    @staticmethod
    def _make_command_for(run: str, it: str, name: str, key: ArtifactKey | None) -> str | None:
        """The command that makes `run/it/name`, its stage from `key` or the longest known stage prefix of `name`."""
        _load_stage_declarations()
        stage = key.stage if key else next((s for s in sorted(MAKE_COMMANDS, key=len, reverse=True)
                                            if name == s or name.startswith(s + "-")), None)
        if stage is None:
            return None
        variant = key.variant if key else name[len(stage) + 1:] or ""
        return make_command(stage, run, it[5:], variant)

    def stale_reason(self, art: Artifact, config: Any, inputs: list[Artifact]) -> str | None:
        """Why `art` is not what `config` + `inputs` would make (None: it is up to date)."""
        config = _to_jsonable(config)
        if art.manifest["config_hash"] != config_hash(config) and not _extends(art.manifest.get("config"), config):
            diff = _config_diff(art.manifest.get("config"), config)
            return "its config differs: " + ("; ".join(diff) if diff else "(hash only)")
        want = [(a.id, a.digest) for a in inputs]
        have = [(i["id"], i["digest"]) for i in art.manifest["inputs"]]
        if want != have:
            changed = sorted({i for i, _ in want} ^ {i for i, _ in have}
                             | {i for (i, d) in want if (i, d) not in have})
            return "its inputs changed: " + ", ".join(changed)
        bad = self.problems(art)
        if bad:
            return "its files no longer match its manifest: " + "; ".join(bad[:3])
        return None

    def up_to_date(self, key: ArtifactKey, config: Any, inputs: list[Artifact]) -> Artifact | None:
        """The finished artifact for `key` if it was made from this config and these inputs and its
        files are intact (a truncated payload is not up to date)."""
        try:
            art = self.find(key)
        except ArtifactError:
            return None
        if art is None:
            return None
        return art if self.stale_reason(art, config, inputs) is None else None

    def iter_artifacts(self) -> Iterator[tuple[str, str, Path]]:
        """(id, status, path) for every artifact folder: status 'complete', 'partial' or 'corrupt'
        (a run, iteration or artifact folder that cannot be read is one 'corrupt' entry, not an error)."""
        if not self.root.is_dir():
            return

        def dirs(p: Path) -> list[Path]:
            return sorted(c for c in p.iterdir() if c.is_dir())

        for run in (p for p in dirs(self.root) if not p.name.startswith(".")):
            try:
                iters = [p for p in dirs(run) if p.name.startswith("iter-")]
            except OSError:
                yield run.name, "corrupt", run
                continue
            for it in iters:
                try:
                    children = sorted(it.iterdir())
                except OSError:
                    yield f"{run.name}/{it.name}", "corrupt", it
                    continue
                for st in children:
                    if not st.is_dir() or st.name.startswith((".trash-", _REPLACED)):
                        continue
                    aid = f"{run.name}/{it.name}/{st.name}"
                    if st.name.startswith(_PARTIAL):
                        yield f"{run.name}/{it.name}/{st.name[len(_PARTIAL):]}", "partial", st
                        continue
                    try:
                        complete = (st / MANIFEST).is_file()
                    except OSError:
                        yield aid, "corrupt", st
                        continue
                    if complete:
                        yield aid, "complete", st

    @staticmethod
    def _unreadable(path: Path) -> str:
        try:
            os.listdir(path)
        except OSError as exc:
            return f"unreadable folder ({exc.strerror or type(exc).__name__})"
        return "unreadable folder"

    def entries(self) -> list[Entry]:
        """Every artifact folder; one unreadable manifest is a 'corrupt' entry, not an error."""
        out = []
        for aid, status, path in self.iter_artifacts():
            if status != "complete":
                out.append(Entry(aid, status, path, problem=self._unreadable(path) if status == "corrupt" else None))
                continue
            try:
                out.append(Entry(aid, status, path, self._read(aid, path)))
            except (ArtifactError, SchemaError) as exc:
                out.append(Entry(aid, "corrupt", path, problem=str(exc)))
        return out

    def list(self) -> List[Entry]:
        """Entries that unpack as (id, status, artifact-or-None)."""
        return self.entries()

    def verify(self, aid: str | None = None) -> List[tuple[str, List[str]]]:
        """Re-hash payloads. Returns (id, problems) per complete or corrupt artifact (empty = intact)."""
        _HASHED.clear()  # verify re-reads every byte, whatever this process saw before
        if aid:
            try:
                arts: List[Any] = [self.get(aid, check=False)]
            except (ArtifactError, SchemaError) as exc:
                try:
                    present = (self.root / aid.strip("/") / MANIFEST).is_file()
                except OSError:
                    present = False  # an unreadable folder: get's message says so
                if not present:
                    raise
                return [(aid.strip("/"), [f"manifest: {exc}"])]
        else:
            arts = [e.artifact if e.artifact is not None else e for e in self.entries() if e.status != "partial"]
        results = []
        for a in arts:
            if isinstance(a, Entry):
                results.append((a.id, [f"manifest: {a.problem}"]))
            else:
                results.append((a.id, self.problems(a)))
        return results

    # ------------------------------------------------------------------ garbage collection
    def replaced(self) -> List[Path]:
        """Folders of replaced artifacts kept aside (and leftovers of older dishctl versions)."""
        out: List[Path] = []
        if not self.root.is_dir():
            return out
        for run in (p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for it in (p for p in run.iterdir() if p.is_dir() and p.name.startswith("iter-")):
                out += sorted(p for p in (it / _REPLACED).glob("*") if p.is_dir()) if (it / _REPLACED).is_dir() else []
                out += sorted(p for p in it.glob(".trash-*") if p.is_dir())
        return out

    def kept_copies(self, aid: str) -> List[Path]:
        """The replaced copies of artifact `aid` kept under `.replaced/`, oldest first."""
        run, it, name = _split_id(aid)
        d = self.root / run / it / _REPLACED
        return sorted((p for p in d.glob(f"{name}-*") if p.is_dir() and p.name[len(name) + 1:][:1].isdigit()),
                      key=lambda p: p.name) if d.is_dir() else []

    def restore(self, aid: str, copy: str | None = None) -> tuple[Path, Path | None]:
        """Put a replaced copy of `aid` back in place (the newest, or the one whose folder name is
        `copy`); the artifact now in place, if any, is moved to `.replaced/` in turn (nothing is
        deleted). Returns (restored folder, where the displaced one went). Takes the artifact's lock."""
        run, it, name = _split_id(aid)
        kept = self.kept_copies(aid)
        if copy is not None:
            kept = [p for p in kept if p.name == copy]
        if not kept:
            raise ArtifactError(f"artifact {aid}: no replaced copy kept under {self.root / run / it / _REPLACED}"
                                + (f" named {copy!r}" if copy else ""))
        src = kept[-1]
        if not (src / MANIFEST).is_file():
            raise ArtifactError(f"{src}: not a finished artifact (no {MANIFEST})")
        fd = self._lock(ArtifactKey(run, int(it[5:]), name))
        try:
            final = self.root / run / it / name
            aside = None
            if final.exists():
                aside = _aside(final)
                os.replace(final, aside)
            os.replace(src, final)
        finally:
            os.close(fd)
        return final, aside

    def gc(self, dry_run: bool = False) -> List[tuple[Path, int]]:
        """Delete the replaced artifacts kept aside; returns (folder, bytes) of each."""
        out = []
        for p in self.replaced():
            size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
            if not dry_run:
                shutil.rmtree(p)
            out.append((p, size))
        return out


def load_torch(path: str | Path, what: str = "checkpoint") -> Any:
    """Load a torch payload without running code (`weights_only=True`); refuse anything else with
    `ArtifactError` in our words (`torch_load_problem`)."""
    import torch

    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ArtifactError(f"{path}: {what} not found") from None
    except Exception as exc:  # noqa: BLE001  (a corrupt file raises KeyError, IndexError, struct.error, ...)
        raise ArtifactError(f"{path}: {torch_load_problem(path, what, exc)}") from None


def torch_load_problem(path: str | Path, what: str, exc: BaseException) -> str:
    """Why `torch.load(path, weights_only=True)` failed with `exc`, for a user: a damaged file, or one
    holding Python objects besides tensors (torch's own message advises loading it unsafely: not quoted)."""
    import pickle
    import zipfile

    path = Path(path)
    try:
        size = f"{path.stat().st_size} bytes"
        is_zip = zipfile.is_zipfile(path)
    except OSError as os_exc:
        return f"{what} unreadable ({os_exc.strerror or type(os_exc).__name__})"
    if is_zip and isinstance(exc, pickle.UnpicklingError) and "Unsupported global" in str(exc):
        return (f"refused to load {what}: it holds Python objects besides tensors, and loading those could run "
                "code (dishctl writes and reads tensor-only files); it was not made by dishctl or has been altered")
    return (f"{what} is corrupt or truncated (not a readable torch file, {size}); "
            "`dishctl artifacts verify` compares it with its manifest; rerun the stage that made it")


def check_h5_schema(h5file: Any, kind: str, supported: int, source: str) -> int:
    """Check the `schema_version` (and `kind`) attributes of an open h5py file."""
    ver = h5file.attrs.get("schema_version")
    if ver is None:
        raise SchemaError(f"{source}: no schema_version attribute; not a dishctl {kind} file")
    k = h5file.attrs.get("kind")
    if k is not None and (k.decode() if isinstance(k, bytes) else str(k)) != kind:
        raise SchemaError(f"{source}: is a {k!r} file, expected {kind!r}")
    if int(ver) > supported:
        raise SchemaError(
            f"{source}: {kind} schema_version {int(ver)} is newer than this dishctl supports ({supported}); upgrade dishctl"
        )
    if int(ver) < 1:
        raise SchemaError(f"{source}: invalid schema_version {int(ver)}")
    return int(ver)

