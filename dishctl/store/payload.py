"""Reading payload files without running code: torch tensors only (`load_torch`), HDF5 files with
their schema version checked (`check_h5_schema`); and the check that refuses a degenerate payload
(NaN tensors) before an artifact is finished (`check_payload`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from dishctl.errors import ArtifactError, DataError, SchemaError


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
    # torch's weights-only unpickler raises UnpicklingError for any global it does not allow (its wording
    # varies: "Unsupported global", "unsupported GLOBAL ... is blocked"); a damaged archive fails otherwise
    if is_zip and isinstance(exc, pickle.UnpicklingError):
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

