"""Base class for every config model: unknown keys are errors, assignments are validated, and
numbers are finite.

NaN is never a meaningful config value, and neither is +-inf, except in a field whose default is
infinite (there inf means "no limit", e.g. DeepMimic's unclipped state normaliser); such a field
still refuses NaN. A `--set imitate.ppo.reward_max=.nan` therefore fails at load time, naming the
field, instead of training a policy whose weights turn NaN.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator, model_validator


def _first_nonfinite(value: Any) -> float | None:
    """The first NaN/inf float inside `value` (floats, lists, tuples, dict values), else None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else value
    if isinstance(value, (list, tuple)):
        items = value
    elif isinstance(value, dict):
        items = list(value.values())
    else:
        return None
    for v in items:
        bad = _first_nonfinite(v)
        if bad is not None:
            return bad
    return None


def _field_default_model(field: Any) -> BaseModel | None:
    """The config-model instance a field defaults to (its default or default_factory), else None."""
    default = getattr(field, "default", None)
    if isinstance(default, BaseModel):
        return default
    factory = getattr(field, "default_factory", None)
    if factory is None or _takes_arguments(factory):  # a factory of the validated data: nothing to lay under
        return None
    made = factory()
    return made if isinstance(made, BaseModel) else None


def _takes_arguments(fn: Any) -> bool:
    try:
        return bool(inspect.signature(fn).parameters)
    except (TypeError, ValueError):  # a builtin without a signature (list, dict): no arguments needed
        return False


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="before")
    @classmethod
    def _merge_nested_defaults(cls, data: Any) -> Any:
        """A nested section given as a mapping is laid over the field's own default, not over the
        nested model's class defaults: `navigate: {planner: {n_particles: 512}}` keeps the
        temperature and command bound that NavigateConfig gives its planner. Only the values the
        field's default sets explicitly are carried (the rest are the class defaults anyway)."""
        if not isinstance(data, dict):
            return data
        merged = None
        for name, field in cls.model_fields.items():
            value = data.get(name)
            if not isinstance(value, dict):
                continue
            base = _field_default_model(field)
            if base is None:
                continue
            carried = base.model_dump(exclude_unset=True)
            if not carried:
                continue
            if merged is None:
                merged = dict(data)
            merged[name] = _deep_merge(carried, value)
        return data if merged is None else merged

    @field_validator("*", mode="after")
    @classmethod
    def _finite_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        bad = _first_nonfinite(value)
        if bad is None:
            return value
        field = cls.model_fields.get(info.field_name) if info.field_name else None
        default = getattr(field, "default", None)
        if not math.isnan(bad) and isinstance(default, float) and math.isinf(default):
            return value  # inf is this field's own "no limit"
        raise ValueError(f"{bad} is not allowed here: the value must be a finite number")


def _deep_merge(base: dict, over: dict) -> dict:
    """`over` laid on `base`, recursing where both hold a mapping; a mapping that names another `kind`
    (another registered variant, with fields of its own) replaces the one under it."""
    if "kind" in over and over["kind"] != base.get("kind", over["kind"]):
        return dict(over)
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


#: `json_schema_extra` of a field that says how, or how long, a stage computes rather than what it
#: makes (threads, workers, wall-time guards, a sample target that an artifact is extended to): it is
#: left out of the artifact's identity, so changing it never makes a finished artifact stale.
EXECUTION: dict[str, Any] = {"identity": False}


def _identity_exclude(model: BaseModel) -> dict[str, Any]:
    """The `model_dump(exclude=...)` mapping of the EXECUTION fields of `model`, nested models included."""
    out: dict[str, Any] = {}
    for name, field in type(model).model_fields.items():
        extra = field.json_schema_extra
        if isinstance(extra, dict) and extra.get("identity") is False:
            out[name] = True
            continue
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            sub = _identity_exclude(value)
            if sub:
                out[name] = sub
    return out


def identity_dump(model: BaseModel) -> dict[str, Any]:
    """A config section as it enters an artifact's config hash: the whole resolved section, defaults
    included, without the fields marked EXECUTION."""
    return model.model_dump(mode="json", exclude=_identity_exclude(model) or None)
