"""Finding artifacts: by key or id (`get` verifies the files, `find` does not), why one is not what
a config and inputs would make (`stale_reason`, `up_to_date`), what a missing one's remedy is, and
every artifact folder under a root (`iter_artifacts`, `entries`)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator

from dishctl.configio import canonical_json, config_hash
from dishctl.errors import ArtifactError, SchemaError
from dishctl.store.manifest import (
    _PARTIAL,
    _REPLACED,
    MANIFEST,
    Artifact,
    ArtifactKey,
    Entry,
    _to_jsonable,
    has_manifest,
    problems,
    read_manifest,
)
from dishctl.store.remedy import make_command_for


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



def stale_reason(art: Artifact, config: Any, inputs: list[Artifact]) -> str | None:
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
    bad = problems(art)
    if bad:
        return "its files no longer match its manifest: " + "; ".join(bad[:3])
    return None


def check(art: Artifact) -> Artifact:
    """`art` if every payload file matches its manifest (sha256, bytes); else `ArtifactError`."""
    bad = problems(art)
    if bad:
        more = f" (+{len(bad) - 1} more)" if len(bad) > 1 else ""
        raise ArtifactError(f"artifact {art.id}: {art.path / bad[0].split(':')[0]}: {bad[0].split(': ', 1)[1]}{more}; "
                            "`dishctl artifacts verify` lists every problem")
    return art


def find(root: Path, key: ArtifactKey) -> Artifact | None:
    """The finished artifact of `key` under `root` (files not verified), or None."""
    p = root / key.run / f"iter-{key.iteration}" / key.name
    return read_manifest(key.id, p) if has_manifest(key.id, p) else None


def get(root: Path, key_or_id: ArtifactKey | str, stage: str | None = None, *, verify: bool = True) -> Artifact:
    """A finished artifact by key or id, its files verified against the manifest (`verify`);
    `ArtifactError` if missing, corrupt or of another stage."""
    aid = key_or_id.id if isinstance(key_or_id, ArtifactKey) else str(key_or_id).strip("/")
    path = root / aid
    if ".." in Path(aid).parts or not has_manifest(aid, path):
        raise ArtifactError(missing_message(root, aid, path, key_or_id if isinstance(key_or_id, ArtifactKey) else None))
    art = read_manifest(aid, path)
    if stage is not None and art.stage != stage:
        raise ArtifactError(f"artifact {aid} is a {art.stage!r} artifact, expected {stage!r}")
    return check(art) if verify else art


def up_to_date(root: Path, key: ArtifactKey, config: Any, inputs: list[Artifact]) -> Artifact | None:
    """The finished artifact for `key` if it was made from this config and these inputs and its
    files are intact (a truncated payload is not up to date)."""
    try:
        art = find(root, key)
    except ArtifactError:
        return None
    if art is None:
        return None
    return art if stale_reason(art, config, inputs) is None else None


def missing_message(root: Path, aid: str, path: Path, key: ArtifactKey | None) -> str:
    """The message for an artifact that is not there: why, and how to make it or where it is."""
    msg = f"artifact {aid!r} not found under {root}"
    if (path.parent / (_PARTIAL + path.name)).exists():
        return msg + " (it exists but is unfinished: rerun the stage that makes it to resume)"
    parts = Path(aid).parts
    if ".." in parts or len(parts) != 3 or not parts[1].startswith("iter-"):
        return msg + " (artifact ids look like <run>/iter-<l>/<stage>[-<variant>])"
    run, it, name = parts
    hints = _missing_hints(root, run, it, name, key)
    if not (root / run).is_dir():
        msg += f"; there is no run {run!r}"
    return msg + ("; " + " ".join(hints) if hints else "")


def _missing_hints(root: Path, run: str, it: str, name: str, key: ArtifactKey | None) -> list[str]:
    """Hints for a missing `run/it/name`: the registered command that makes it, then other runs that have it."""
    elsewhere = _runs_having(root, run, it, name)
    hints = []
    cmd = make_command_for(run, it, name, *((key.stage, key.variant) if key else ()))
    if cmd:
        hints.append(f"make it with `{cmd}`")
    if elsewhere:
        hints.append("or use " + ", ".join(f"--run {r}" for r in elsewhere) + " (has it)")
    return hints


def _runs_having(root: Path, run: str, it: str, name: str) -> list[str]:
    """Runs other than `run` with a finished `it/name` artifact, by name."""
    try:
        return [r.name for r in sorted(root.iterdir()) if r.is_dir() and r.name != run
                and (r / it / name / MANIFEST).is_file()] if root.is_dir() else []
    except OSError:  # another run's folder is unreadable: no hint from there
        return []


def iter_artifacts(root: Path) -> Iterator[tuple[str, str, Path]]:
    """(id, status, path) for every artifact folder: status 'complete', 'partial' or 'corrupt'
    (a run, iteration or artifact folder that cannot be read is one 'corrupt' entry, not an error)."""
    if not root.is_dir():
        return
    for run in (p for p in _dirs(root) if not p.name.startswith(".")):
        try:
            iters = [p for p in _dirs(run) if p.name.startswith("iter-")]
        except OSError:
            yield run.name, "corrupt", run
            continue
        for it in iters:
            yield from _iteration_artifacts(run, it)


def _dirs(p: Path) -> list[Path]:
    return sorted(c for c in p.iterdir() if c.is_dir())


def _iteration_artifacts(run: Path, it: Path) -> Iterator[tuple[str, str, Path]]:
    """`iter_artifacts`'s entries of one iteration folder `run/it`."""
    try:
        children = sorted(it.iterdir())
    except OSError:
        yield f"{run.name}/{it.name}", "corrupt", it
        return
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


def _unreadable(path: Path) -> str:
    try:
        os.listdir(path)
    except OSError as exc:
        return f"unreadable folder ({exc.strerror or type(exc).__name__})"
    return "unreadable folder"


def entries(root: Path) -> list[Entry]:
    """Every artifact folder; one unreadable manifest is a 'corrupt' entry, not an error."""
    out = []
    for aid, status, path in iter_artifacts(root):
        if status != "complete":
            out.append(Entry(aid, status, path, problem=_unreadable(path) if status == "corrupt" else None))
            continue
        try:
            out.append(Entry(aid, status, path, read_manifest(aid, path)))
        except (ArtifactError, SchemaError) as exc:
            out.append(Entry(aid, "corrupt", path, problem=str(exc)))
    return out
