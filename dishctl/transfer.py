"""Moving a run between machines: one tar archive of its finished artifacts with their manifests.

Archive layout (format `dishctl-export`, version 1), members in this order::

    dishctl-export.json                    the index: run, frozen, and per artifact its id and the
                                           sha256 of its manifest.json as exported
    <run>/iter-<l>/<name>/manifest.json    each artifact's manifest, before its payload
    <run>/iter-<l>/<name>/<file>           the payload files its manifest lists (nothing else)

`export_run` verifies every artifact against its manifest before writing, and writes the archive
next to its destination and renames it into place. `import_archive` reads the archive once, checks
every member as it comes (a regular file at a path the index and manifests expect: no absolute or
`..` paths, links, devices or extra files; each manifest's sha256 as the index says, each payload's
sha256 and size as its manifest says), into a hidden staging folder under the artifact root, and
moves the artifacts into place only when all of it checked out. A tampered, truncated or foreign
archive is one `ArtifactError` and leaves the store as it was. The digests detect corruption and
edits of a payload or a manifest; they do not authenticate who made the archive.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import shutil
import tarfile
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any

from dishctl import __version__
from dishctl.errors import ArtifactError, DishError
from dishctl.store import MANIFEST, Artifact, ArtifactKey, ArtifactStore

INDEX = "dishctl-export.json"
FORMAT = "dishctl-export"
FORMAT_VERSION = 1
_CHUNK = 1 << 20


@dataclass
class TransferSummary:
    """What an export or import did: the run, the artifacts moved, those already present (import),
    the bytes of payload, and inputs of the run's artifacts that belong to other runs (not carried)."""

    run: str
    archive: Path
    artifacts: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    bytes: int = 0
    outside_inputs: list[str] = field(default_factory=list)


def _outside_inputs(run: str, manifests: list[dict[str, Any]]) -> list[str]:
    return sorted({i["id"] for m in manifests for i in m.get("inputs", []) if not str(i["id"]).startswith(run + "/")})


def _tar_mode(path: Path, write: bool) -> str:
    gz = path.name.endswith((".tar.gz", ".tgz"))
    return ("w:gz" if gz else "w") if write else "r:*"


def export_run(store: ArtifactStore, run: str, dest: str | Path) -> TransferSummary:
    """Write the finished artifacts of `run` (verified against their manifests first) to the tar
    archive `dest` (gzip-compressed if it ends in .tar.gz / .tgz). Unfinished and replaced copies
    stay behind."""
    dest = Path(dest)
    if not (store.root / run).is_dir():
        raise ArtifactError(f"run {run!r} not found under {store.root}")
    arts: list[Artifact] = []
    for e in store.entries():
        if not e.id.startswith(run + "/"):
            continue
        if e.status == "corrupt" or e.artifact is None:
            if e.status == "partial":
                continue  # unfinished work is this machine's, not the run's
            raise ArtifactError(f"artifact {e.id}: {e.problem or 'unreadable'}; not exported (`dishctl artifacts verify`)")
        arts.append(store.check(e.artifact))
    if not arts:
        raise ArtifactError(f"run {run!r} under {store.root} has no finished artifact to export")
    index = {
        "format": FORMAT, "version": FORMAT_VERSION, "run": run, "dishctl_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "frozen": store.is_frozen(run),
        "artifacts": [{"id": a.id, "manifest_sha256": hashlib.sha256((a.path / MANIFEST).read_bytes()).hexdigest()}
                      for a in arts],
    }
    summary = TransferSummary(run, dest, [a.id for a in arts], outside_inputs=_outside_inputs(run, [a.manifest for a in arts]))
    if not dest.parent.is_dir():
        raise ArtifactError(f"-o {dest}: no such folder {dest.parent}")
    fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with tarfile.open(tmp, _tar_mode(dest, write=True), format=tarfile.PAX_FORMAT) as tar:
            _add_bytes(tar, INDEX, json.dumps(index, indent=2, sort_keys=True).encode())
            for a in arts:
                tar.add(a.path / MANIFEST, arcname=f"{a.id}/{MANIFEST}", recursive=False, filter=_plain)
                for name, meta in a.manifest["files"].items():
                    tar.add(a.path / name, arcname=f"{a.id}/{name}", recursive=False, filter=_plain)
                    summary.bytes += int(meta["bytes"])
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would keep the archive from whoever it is meant for
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return summary


def _plain(info: tarfile.TarInfo) -> tarfile.TarInfo:
    """A member as any machine can read it: no owner names, mode rw-r--r--."""
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.mode = 0o644
    return info


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = _plain(tarfile.TarInfo(name))
    info.size = len(data)
    info.mtime = int(_dt.datetime.now(_dt.timezone.utc).timestamp())
    tar.addfile(info, io.BytesIO(data))


def _member_path(name: str, archive: Path) -> PurePosixPath:
    """The member's path if it stays inside the artifact root; `ArtifactError` otherwise."""
    p = PurePosixPath(name)
    if not name or p.is_absolute() or "\\" in name or any(part in ("..", "", ".") for part in name.split("/")):
        raise ArtifactError(f"archive {archive}: member {name!r} would leave the artifact root; nothing was imported")
    return p


def _copy_member(src: IO[bytes], dst: Path, size: int) -> str:
    """Copy `size` bytes from `src` to a new file `dst`; the sha256 of what was copied."""
    h = hashlib.sha256()
    left = size
    with open(dst, "xb") as f:
        while left > 0:
            b = src.read(min(_CHUNK, left))
            if not b:
                raise EOFError("unexpected end of data")
            h.update(b)
            f.write(b)
            left -= len(b)
    return h.hexdigest()


def import_archive(store: ArtifactStore, archive: str | Path) -> TransferSummary:
    """Put the run in `archive` (made by `export_run`) into `store`, every byte verified first.
    An artifact already in the store with the same digest is left as it is; one with other content
    refuses the whole import. Holds the run's lock while it moves artifacts into place."""
    archive = Path(archive)
    if not archive.is_file():
        raise ArtifactError(f"archive {archive}: no such file")
    root_existed = store.root.is_dir()
    store.root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=store.root, prefix=".import-"))  # hidden: never listed as an artifact
    try:
        index, manifests, total = _unpack_checked(archive, staging)
        run = index["run"]
        summary = TransferSummary(run, archive, bytes=total, outside_inputs=_outside_inputs(run, list(manifests.values())))
        with store.run_lock(run):
            moves = []
            for aid, manifest in manifests.items():
                final = store.root / aid
                if final.exists():
                    try:
                        have = store.get(aid)
                    except ArtifactError as exc:
                        raise ArtifactError(f"archive {archive}: artifact {aid} is already under {store.root} "
                                            f"and unreadable ({exc}); nothing was imported") from None
                    if have.digest != Artifact(aid, staging / aid, manifest).digest:
                        raise ArtifactError(f"archive {archive}: artifact {aid} is already under {store.root} with other "
                                            "content; import into another --artifacts root, or move that one away; "
                                            "nothing was imported")
                    summary.present.append(aid)
                    continue
                if final.parent.joinpath(".partial-" + final.name).exists():
                    raise ArtifactError(f"archive {archive}: artifact {aid} is being made under {store.root} (an unfinished "
                                        ".partial folder); nothing was imported")
                moves.append(aid)
            for aid in moves:
                final = store.root / aid
                final.parent.mkdir(parents=True, exist_ok=True)
                key = ArtifactKey(*_key_parts(aid))
                fd = store._lock(key)
                try:
                    os.replace(staging / aid, final)
                finally:
                    os.close(fd)
                summary.artifacts.append(aid)
            if index.get("frozen") and not store.is_frozen(run):
                store.freeze(run)
        return summary
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if not root_existed and store.root.is_dir() and not any(store.root.iterdir()):
            store.root.rmdir()


def _key_parts(aid: str) -> tuple[str, int, str, str | None]:
    run, it, name = aid.split("/")
    return run, int(it[5:]), name, None  # the key's name is the folder name: stage alone is enough


def _unpack_checked(archive: Path, staging: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]], int]:
    """Read every member of `archive` into `staging`, checking each; (index, {id: manifest}, payload bytes)."""
    bad = f"archive {archive}"
    index: dict[str, Any] | None = None
    expected: dict[str, str] = {}              # artifact id -> manifest sha256 (from the index)
    manifests: dict[str, dict[str, Any]] = {}  # artifact id -> manifest (read, verified)
    seen: set[str] = set()
    total = 0
    try:
        with tarfile.open(archive, _tar_mode(archive, write=False)) as tar:
            for member in tar:
                name = member.name
                if name in seen:
                    raise ArtifactError(f"{bad}: member {name!r} appears twice; nothing was imported")
                seen.add(name)
                if not member.isreg():
                    kind = "a link" if member.issym() or member.islnk() else "a folder" if member.isdir() else "not a file"
                    raise ArtifactError(f"{bad}: member {name!r} is {kind}; a dishctl export holds plain files only; "
                                        "nothing was imported")
                path = _member_path(name, archive)
                src = tar.extractfile(member)
                if src is None:
                    raise ArtifactError(f"{bad}: member {name!r} cannot be read; nothing was imported")
                if index is None:
                    index = _read_index(name, src, member.size, bad)
                    run = index["run"]
                    for entry in index["artifacts"]:
                        expected[entry["id"]] = entry["manifest_sha256"]
                    continue
                parts = path.parts
                aid = "/".join(parts[:3])
                if len(parts) < 4 or parts[0] != run or aid not in expected:
                    raise ArtifactError(f"{bad}: member {name!r} is not part of the run's artifacts its index lists; "
                                        "nothing was imported")
                rel = "/".join(parts[3:])
                dst = staging.joinpath(*parts)
                dst.parent.mkdir(parents=True, exist_ok=True)
                if rel == MANIFEST:
                    if aid in manifests:
                        raise ArtifactError(f"{bad}: two manifests for {aid}; nothing was imported")
                    if member.size > 64 << 20:
                        raise ArtifactError(f"{bad}: manifest of {aid} is {member.size} bytes; nothing was imported")
                    digest = _copy_member(src, dst, member.size)
                    if digest != expected[aid]:
                        raise ArtifactError(f"{bad}: manifest of {aid}: sha256 differs from the archive's index "
                                            "(tampered or corrupt); nothing was imported")
                    manifests[aid] = _read_manifest(aid, staging, bad)
                    continue
                manifest = manifests.get(aid)
                if manifest is None:
                    raise ArtifactError(f"{bad}: member {name!r} comes before the manifest of {aid}; nothing was imported")
                meta = manifest["files"].get(rel)
                if meta is None:
                    raise ArtifactError(f"{bad}: member {name!r} is not a file its manifest lists; nothing was imported")
                if member.size != meta["bytes"]:
                    raise ArtifactError(f"{bad}: {name}: {member.size} bytes, its manifest says {meta['bytes']} "
                                        "(tampered or corrupt); nothing was imported")
                if _copy_member(src, dst, member.size) != meta["sha256"]:
                    raise ArtifactError(f"{bad}: {name}: sha256 differs from its manifest (tampered or corrupt); "
                                        "nothing was imported")
                total += member.size
    except (tarfile.TarError, EOFError, zlib.error, OSError) as exc:
        if isinstance(exc, OSError) and not isinstance(exc, (tarfile.TarError, EOFError)) and exc.errno is not None:
            raise  # the disk, not the archive: the CLI names the file
        why = str(exc).strip() or type(exc).__name__
        raise ArtifactError(f"{bad}: truncated or not a tar archive ({why}); nothing was imported") from None
    if index is None:
        raise ArtifactError(f"{bad}: empty archive; nothing was imported")
    for aid in expected:
        m = manifests.get(aid)
        if m is None:
            raise ArtifactError(f"{bad}: artifact {aid} has no manifest in the archive (truncated?); nothing was imported")
        missing = [f for f in m["files"] if not (staging / aid / f).is_file()]
        if missing:
            raise ArtifactError(f"{bad}: artifact {aid}: {missing[0]} is missing from the archive"
                                f"{f' (+{len(missing) - 1} more)' if len(missing) > 1 else ''} (truncated?); "
                                "nothing was imported")
    return index, manifests, total


def _read_index(name: str, src: IO[bytes], size: int, bad: str) -> dict[str, Any]:
    if name != INDEX:
        raise ArtifactError(f"{bad}: not a dishctl export (its first member is {name!r}, not {INDEX}); nothing was imported")
    if size > 16 << 20:
        raise ArtifactError(f"{bad}: {INDEX} is {size} bytes; nothing was imported")
    try:
        index = json.loads(src.read(size))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{bad}: {INDEX} is not JSON ({exc}); nothing was imported") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise ArtifactError(f"{bad}: not a dishctl export ({INDEX} has no format {FORMAT!r}); nothing was imported")
    if index.get("version") != FORMAT_VERSION:
        raise ArtifactError(f"{bad}: export format version {index.get('version')!r}, this dishctl reads "
                            f"{FORMAT_VERSION}; nothing was imported")
    run, arts = index.get("run"), index.get("artifacts")
    if not isinstance(run, str) or not run or run.startswith(".") or "/" in run or "\\" in run or run == "..":
        raise ArtifactError(f"{bad}: {INDEX}: run {run!r} is not a run name; nothing was imported")
    if not isinstance(arts, list) or not arts or not all(
            isinstance(a, dict) and isinstance(a.get("id"), str) and isinstance(a.get("manifest_sha256"), str)
            for a in arts):
        raise ArtifactError(f"{bad}: {INDEX}: 'artifacts' must list {{id, manifest_sha256}}; nothing was imported")
    for a in arts:
        parts = a["id"].split("/")
        if (len(parts) != 3 or parts[0] != run or not parts[1].startswith("iter-") or not parts[1][5:].isdigit()
                or parts[2] in ("", ".", "..") or parts[2].startswith(".")):
            raise ArtifactError(f"{bad}: {INDEX}: artifact id {a['id']!r} is not one of run {run!r}; nothing was imported")
    return index


def _read_manifest(aid: str, staging: Path, bad: str) -> dict[str, Any]:
    """The staged manifest of `aid`, validated as the store reads it, with safe file names."""
    store = ArtifactStore(staging)
    try:
        art = store._read(aid, staging / aid)
    except DishError as exc:
        raise ArtifactError(f"{bad}: {exc}; nothing was imported") from None
    if art.manifest.get("id") != aid:
        raise ArtifactError(f"{bad}: manifest at {aid} says it is {art.manifest.get('id')!r}; nothing was imported")
    for name in art.manifest["files"]:
        if name == MANIFEST or name.startswith("/") or "\\" in name or any(p in ("..", "", ".") for p in name.split("/")):
            raise ArtifactError(f"{bad}: manifest of {aid} lists the file {name!r}, outside its folder; nothing was imported")
    return art.manifest

