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
import hashlib
import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from pydantic import BaseModel

from dishctl import __version__
from dishctl.configio import canonical_json, config_hash
from dishctl.errors import ArtifactError, SchemaError

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
_PARTIAL = ".partial-"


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


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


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


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _to_jsonable(cfg: Any) -> Any:
    if isinstance(cfg, BaseModel):
        return cfg.model_dump(mode="json")
    return json.loads(canonical_json(cfg))


class StageWriter:
    """Context manager writing one artifact atomically. See the module docstring."""

    def __init__(self, store: "ArtifactStore", key: ArtifactKey, config: Any, inputs: list[Artifact],
                 seed: int | None, force: bool):
        self.store, self.key, self.seed, self.force = store, key, seed, force
        self.config = _to_jsonable(config)
        self.inputs = inputs
        self.final = store.path_of(key)
        self.dir = self.final.parent / (_PARTIAL + key.name)
        self.metrics: dict[str, Any] = {}
        self.extra: dict[str, Any] = {}
        self.started = _now()
        self.artifact: Artifact | None = None

    def __enter__(self) -> "StageWriter":
        if (self.final / MANIFEST).is_file() and not self.force:
            # A finished artifact made from this very config and these inputs is never redone
            # without --force; a stale one (config or inputs changed) is rebuilt and replaced,
            # as `dvc repro` does, so a changed field makes the stage run again.
            if self.store.up_to_date(self.key, self.config, self.inputs) is not None:
                raise ArtifactError(f"artifact {self.key.id} already exists and is up to date; pass --force to redo it")
            self.extra["replaced_config_hash"] = self.store.find(self.key).manifest.get("config_hash")
        self.dir.mkdir(parents=True, exist_ok=True)
        marker = self.dir / ".config_hash"
        h = config_hash({"config": self.config, "inputs": [a.digest for a in self.inputs]})
        # A partial folder left by a run with a different config or inputs is stale: start clean.
        if marker.is_file() and marker.read_text().strip() != h:
            shutil.rmtree(self.dir)
            self.dir.mkdir(parents=True)
        marker.write_text(h)
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            return False  # keep the partial folder for resumption; nothing looks complete
        files = {}
        for p in sorted(self.dir.rglob("*")):
            if p.is_file() and p.name not in (MANIFEST, ".config_hash"):
                rel = p.relative_to(self.dir).as_posix()
                files[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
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
            "started": self.started,
            "finished": _now(),
            "metrics": _to_jsonable(self.metrics),
            **({"extra": _to_jsonable(self.extra)} if self.extra else {}),
        }
        (self.dir / ".config_hash").unlink(missing_ok=True)
        tmp = self.dir / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True))
        os.replace(tmp, self.dir / MANIFEST)
        if self.final.exists():
            trash = self.final.parent / (".trash-" + self.key.name)
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(self.final, trash)
            os.replace(self.dir, self.final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(self.dir, self.final)
        self.artifact = Artifact(self.key.id, self.final, manifest)
        return False


class ArtifactStore:
    """Artifacts under one root folder (default `artifacts/`)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path_of(self, key: ArtifactKey) -> Path:
        return self.root / key.run / f"iter-{key.iteration}" / key.name

    def partial_dir(self, key: ArtifactKey) -> Path:
        return self.root / key.run / f"iter-{key.iteration}" / (_PARTIAL + key.name)

    def writer(self, key: ArtifactKey, config: Any, inputs: list[Artifact] | None = None, *,
               seed: int | None = None, force: bool = False) -> StageWriter:
        return StageWriter(self, key, config, list(inputs or []), seed, force)

    def _read(self, aid: str, path: Path) -> Artifact:
        try:
            manifest = json.loads((path / MANIFEST).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"artifact {aid}: unreadable manifest ({exc})") from None
        ver = manifest.get("schema_version")
        if ver != MANIFEST_SCHEMA:
            raise SchemaError(
                f"artifact {aid}: manifest schema_version {ver!r}, this dishctl reads {MANIFEST_SCHEMA}"
            )
        return Artifact(aid, path, manifest)

    def find(self, key: ArtifactKey) -> Artifact | None:
        p = self.path_of(key)
        return self._read(key.id, p) if (p / MANIFEST).is_file() else None

    def get(self, key_or_id: ArtifactKey | str, stage: str | None = None) -> Artifact:
        """A finished artifact by key or id; `ArtifactError` if missing or of another stage."""
        aid = key_or_id.id if isinstance(key_or_id, ArtifactKey) else str(key_or_id).strip("/")
        path = self.root / aid
        if ".." in Path(aid).parts or not (path / MANIFEST).is_file():
            hint = " (it exists but is unfinished)" if (path.parent / (_PARTIAL + path.name)).exists() else ""
            raise ArtifactError(f"artifact {aid!r} not found under {self.root}{hint}")
        art = self._read(aid, path)
        if stage is not None and art.stage != stage:
            raise ArtifactError(f"artifact {aid} is a {art.stage!r} artifact, expected {stage!r}")
        return art

    def up_to_date(self, key: ArtifactKey, config: Any, inputs: list[Artifact]) -> Artifact | None:
        """The finished artifact for `key` if it was made from this config and these inputs."""
        art = self.find(key)
        if art is None:
            return None
        if art.manifest.get("config_hash") != config_hash(_to_jsonable(config)):
            return None
        want = [(a.id, a.digest) for a in inputs]
        have = [(i["id"], i["digest"]) for i in art.manifest.get("inputs", [])]
        return art if want == have else None

    def iter_artifacts(self) -> Iterator[tuple[str, str, Path]]:
        """(id, status, path) for every artifact folder: status 'complete' or 'partial'."""
        if not self.root.is_dir():
            return
        for run in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for it in sorted(p for p in run.iterdir() if p.is_dir() and p.name.startswith("iter-")):
                for st in sorted(p for p in it.iterdir() if p.is_dir()):
                    if st.name.startswith(_PARTIAL):
                        yield f"{run.name}/{it.name}/{st.name[len(_PARTIAL):]}", "partial", st
                    elif st.name.startswith(".trash-"):
                        continue
                    elif (st / MANIFEST).is_file():
                        yield f"{run.name}/{it.name}/{st.name}", "complete", st

    def list(self) -> list[tuple[str, str, Artifact | None]]:
        out = []
        for aid, status, path in self.iter_artifacts():
            art = self._read(aid, path) if status == "complete" else None
            out.append((aid, status, art))
        return out

    def verify(self, aid: str | None = None) -> list[tuple[str, list[str]]]:
        """Re-hash payloads. Returns (id, problems) per complete artifact (empty list = intact)."""
        results = []
        targets = [self.get(aid)] if aid else [a for _, s, a in self.list() if s == "complete"]
        for art in targets:
            problems = []
            for name, meta in art.manifest.get("files", {}).items():
                p = art.path / name
                if not p.is_file():
                    problems.append(f"{name}: missing")
                elif p.stat().st_size != meta["bytes"]:
                    problems.append(f"{name}: size {p.stat().st_size} != {meta['bytes']}")
                elif sha256_file(p) != meta["sha256"]:
                    problems.append(f"{name}: sha256 mismatch (corrupt)")
            results.append((art.id, problems))
        return results


def load_torch(path: str | Path, what: str = "checkpoint") -> Any:
    """Load a torch payload without running code (`weights_only=True`); refuse anything else."""
    import pickle

    import torch

    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ArtifactError(f"{path}: refused to load {what}: not a tensor-only torch file ({first[:160]})") from None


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

