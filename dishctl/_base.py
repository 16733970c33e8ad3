"""Base class for every config model: unknown keys are errors, assignments are validated, and
numbers are finite.

NaN is never a meaningful config value, and neither is +-inf, except in a field whose default is
infinite (there inf means "no limit", e.g. DeepMimic's unclipped state normaliser); such a field
still refuses NaN. A `--set imitate.ppo.reward_max=.nan` therefore fails at load time, naming the
field, instead of training a policy whose weights turn NaN.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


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


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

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
