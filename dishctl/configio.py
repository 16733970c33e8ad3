"""Loading typed configs from YAML with command-line overrides, and hashing them.

Every error names the file and the field at fault (`ConfigError`), so the CLI prints one line.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from dishctl.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping with the safe loader (loading a config never runs code)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a folder, expected a YAML config file")
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror or type(exc).__name__})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a text YAML file (byte {exc.start} is not UTF-8)") from None
    if "\x00" in text:
        raise ConfigError(f"{p}: not a text YAML file (contains NUL bytes)")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{p}{where}: malformed YAML: {problem}") from None
    if data is None:
        # an empty file is almost always a mistake (a truncated copy); running the full paper
        # profile from it silently would be worse. `{}` says "all defaults" on purpose.
        raise ConfigError(f"{p}: config file is empty (write '{{}}' to use every default)")
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping of sections, got {type(data).__name__}")
    return data


def read_profile(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A profile's YAML with its `extends: <file>` (relative to it) laid underneath, recursively: a
    small profile states only what it changes (configs/paper.yaml extends configs/humanoid.yaml)."""
    from dishctl._base import _deep_merge

    p = Path(path).resolve()
    if p in _seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle ({' -> '.join(str(s) for s in (*_seen, p))})")
    data = read_yaml(path)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: 'extends' must name one YAML file, got {base!r}")
    return _deep_merge(read_profile(p.parent / base, (*_seen, p)), data)


def parse_override(item: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (['a','b','c'], value parsed as YAML scalar/list)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected dotted.key=value")
    key, raw = item.split("=", 1)
    parts = [k for k in key.strip().split(".") if k]
    if not parts:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`--set` items -> {'a.b.c': value}, the dotted-key updates `override` takes."""
    return {".".join(parts): value for parts, value in map(parse_override, items)}


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `--set dotted.key=value` overrides to a nested dict (copy)."""
    out = json.loads(json.dumps(data, default=str))
    for item in overrides:
        parts, value = parse_override(item)
        node = out
        for k in parts[:-1]:
            nxt = node.get(k)
            if nxt is None:
                nxt = {}
                node[k] = nxt
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {k!r} is not a section")
            node = nxt
        node[parts[-1]] = value
    return out


def _format_validation(source: str, exc: ValidationError) -> str:
    errs = exc.errors()
    first = errs[0]
    loc = ".".join(str(x) for x in first.get("loc", ())) or "(top level)"
    kind = first.get("type", "")
    if kind == "extra_forbidden":
        msg = "unknown field"
    else:
        msg = first.get("msg", "invalid value").removeprefix("Value error, ")
        if "input" in first and kind not in ("missing",):
            inp = first["input"]
            if not isinstance(inp, (dict, list)):
                msg += f" (got {inp!r})"
    more = f" (+{len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{source}: field '{loc}': {msg}{more}"


def build_model(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate `data` against `model`; a failure becomes one `ConfigError` line."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation(source, exc)) from None


def load_config(model: type[M], path: str | Path | None, overrides: list[str] | None = None) -> M:
    """Load `model` from YAML file `path` (None: all defaults), then apply overrides."""
    data = read_profile(path) if path is not None else {}
    source = str(path) if path is not None else "defaults"
    if overrides:
        data = apply_overrides(data, overrides)
        source += " + --set " + " ".join(overrides)
    return build_model(model, data, source)


def override(model: M, updates: dict[str, Any], source: str = "") -> M:
    """`model` with `updates` applied and the whole model validated again, as a YAML value would be.

    updates: {dotted.field: value}, e.g. {"seed": 3, "sampler.backend": "ray"}; a value of None
    leaves that field as it is (an option the user did not give). `ConfigError` names the field."""
    data = model.model_dump()
    for dotted, value in updates.items():
        if value is None:
            continue
        *path, last = dotted.split(".")
        node = data
        for k in path:
            node = node[k]
        node[last] = value.model_dump() if isinstance(value, BaseModel) else value
    return build_model(type(model), data, source or type(model).__name__)


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def config_hash(obj: Any) -> str:
    """sha256 of the canonical JSON of a config (or any JSON-able value)."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump(mode="json")
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()
