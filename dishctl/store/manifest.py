"""An artifact's manifest: the on-disk layout's names, the key and id of an artifact, its digest,
and reading a manifest back with its schema checked (`read_manifest`); the payload hashes it
records (`sha256_file`, `file_problem`)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from dishctl.configio import canonical_json
from dishctl.errors import ArtifactError, SchemaError

MANIFEST = "manifest.json"
MANIFEST_SCHEMA = 1
_PARTIAL = ".partial-"
_RESOURCES = ".resources.json"  # an unfinished artifact's wall / CPU seconds so far (resumed calls add up)
_REPLACED = ".replaced"   # <run>/iter-<l>/.replaced/<name>-<UTC stamp>/: replaced artifacts, kept until gc
_LOCKS = ".locks"         # <root>/.locks/<run>+iter-<l>+<name>.lock: flock held by the one writer of an artifact
FROZEN = "FROZEN"         # <run>/FROZEN: the run's finished artifacts are never replaced without --force
_REQUIRED = ("schema_version", "id", "stage", "config", "config_hash", "inputs", "files")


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


def _to_jsonable(cfg: Any) -> Any:
    """A config (pydantic model or JSON-able value) as the plain JSON a manifest records."""
    if isinstance(cfg, BaseModel):
        return cfg.model_dump(mode="json")
    return json.loads(canonical_json(cfg))


def _split_id(aid: str) -> tuple[str, str, str]:
    """(run, 'iter-<l>', name) of an artifact id '<run>/iter-<l>/<name>'."""
    parts = aid.strip("/").split("/")
    if len(parts) != 3 or not parts[1].startswith("iter-") or not parts[1][5:].isdigit():
        raise ArtifactError(f"artifact id {aid!r}: expected <run>/iter-<l>/<stage>[-variant]")
    return parts[0], parts[1], parts[2]


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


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


def problems(art: Artifact) -> list[str]:
    """What is wrong with an artifact's payload ('<file>: <why>'), using the per-process hash cache."""
    out = []
    for name, meta in art.manifest["files"].items():
        why = file_problem(art.path / name, meta)
        if why:
            out.append(f"{name}: {why}")
    return out


def read_manifest(aid: str, path: Path) -> Artifact:
    """The artifact `aid` in folder `path`, its manifest's schema and shape checked."""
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


def has_manifest(aid: str, path: Path) -> bool:
    """Whether `path` holds a manifest; `ArtifactError` naming the folder if it cannot be read."""
    try:
        return (path / MANIFEST).is_file()
    except OSError as exc:  # e.g. a folder of another user's, mode 700
        raise ArtifactError(f"artifact {aid}: cannot read its folder {path} "
                            f"({exc.strerror or type(exc).__name__})") from None
