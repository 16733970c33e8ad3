"""Saving and loading internal models: a torch file holding only tensors and plain types.

Layout (loaded with `torch.load(weights_only=True)`, so loading never runs code)::

    {"format": "dishctl-internal-model", "version": 1, "kind": <a name of dishctl.registry.MODELS>,
     "config": "<JSON of the model's config>", "meta": "<JSON of ModelMeta>",
     "state": {parameter / buffer name: tensor}}

`load_model(path)` dispatches on `kind`, so the planner can load any model without knowing its class.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import torch

from dishctl.errors import ArtifactError, SchemaError
from dishctl.registry import MODELS
from dishctl.store import load_torch

if TYPE_CHECKING:
    from dishctl.latent.base import InternalModel

_Model = TypeVar("_Model", bound="InternalModel")

FORMAT = "dishctl-internal-model"
VERSION = 1


@dataclass
class ModelMeta:
    """What a model must know about its data: the feature set and how to read root motion from it.

    Attributes:
        feature_set: name of the feature set x (e.g. 'vel90'; recorded in the rollout file).
        n_x: feature dimension.
        root_motion_index: 3 indices into x giving (v_fwd, v_left, yaw_rate) once multiplied by
            `root_motion_sign` (units m/s, m/s, rad/s).
        root_motion_sign: the 3 signs.
        n_a: action dimension (36 for the humanoid; used by sas' and zaz').
        n_h: command dimension.
    """

    feature_set: str
    n_x: int
    root_motion_index: list[int] = field(default_factory=lambda: [0, 1, 2])
    root_motion_sign: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    n_a: int = 36
    n_h: int = 1

    @property
    def step_motion(self) -> bool:
        """Whether the root-motion columns are means over the step that ends at their frame
        (`dishctl.sim.features.STEP_MOTION_SETS`), to be integrated after the step."""
        from dishctl.sim.features import is_step_motion

        return is_step_motion(self.feature_set)

    def __post_init__(self) -> None:
        self.root_motion_index = [int(i) for i in self.root_motion_index]
        self.root_motion_sign = [float(s) for s in self.root_motion_sign]
        if len(self.root_motion_index) != 3 or len(self.root_motion_sign) != 3:
            raise SchemaError("root_motion_index and root_motion_sign must have 3 entries each")
        if not all(0 <= i < self.n_x for i in self.root_motion_index):
            raise SchemaError(f"root_motion_index {self.root_motion_index} out of range for n_x={self.n_x}")


def save_model(model: "InternalModel", path: str | Path) -> None:
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "kind": model.kind,
        "config": json.dumps(model.config_dict(), sort_keys=True),
        "meta": json.dumps(asdict(model.meta), sort_keys=True),
        "state": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_weights(model: _Model, state: dict[str, Any], source: str = "") -> _Model:
    """Load a payload's state dict; weights that do not fit the model's config are a `SchemaError`."""
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise SchemaError(f"{source}: model weights do not match its config ({str(exc).splitlines()[0]})") from None
    return model


def read_payload(path: str | Path, expect_kind: str | None = None) -> dict[str, Any]:
    """Read and check a model file; returns the payload with config and meta decoded."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: model file not found")
    payload = load_torch(path, "internal-model file")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise SchemaError(f"{path}: not a dishctl internal-model file (format {payload.get('format') if isinstance(payload, dict) else None!r})")
    if payload.get("version") != VERSION:
        raise SchemaError(f"{path}: internal-model file version {payload.get('version')!r}, this dishctl reads {VERSION}")
    if expect_kind is not None and payload.get("kind") != expect_kind:
        raise ArtifactError(f"{path}: holds a {payload.get('kind')!r} model, expected {expect_kind!r}")
    payload = dict(payload)
    payload["config"] = json.loads(payload["config"])
    payload["meta"] = ModelMeta(**json.loads(payload["meta"]))
    return payload


def load_model(path: str | Path, expect_kind: str | None = None) -> "InternalModel":
    """Load any internal model written by `save_model` (a kind of `dishctl.registry.MODELS`)."""
    payload = read_payload(path, expect_kind)
    kind = payload["kind"]
    if kind not in MODELS.names():
        raise SchemaError(f"{path}: unknown internal-model kind {kind!r}")
    return MODELS.load(kind).from_payload(payload, source=str(path))
