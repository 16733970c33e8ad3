"""Which environment the sampler builds, as picklable data, and the facts PPO needs from it.

Workers (processes or Ray actors) receive an `EnvSpec` and build their own environments; nothing
holding a physics client ever crosses a process boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dishctl.errors import ConfigError


@dataclass(frozen=True)
class EnvSpec:
    """kind: 'humanoid' (dishctl.sim.env.HumanoidImitationEnv) or 'toy' (CommandToyEnv);
    config: the env config as a plain dict (EnvConfig / ToyEnvConfig fields)."""

    kind: str
    config: dict[str, Any] = field(default_factory=dict)


def make_env(spec: EnvSpec):
    """Build one environment from its spec."""
    if spec.kind == "toy":
        from dishctl.rl.config import ToyEnvConfig
        from dishctl.rl.toyenv import CommandToyEnv

        return CommandToyEnv(ToyEnvConfig(**spec.config))
    if spec.kind == "humanoid":
        from dishctl.sim.config import EnvConfig
        from dishctl.sim.env import HumanoidImitationEnv

        return HumanoidImitationEnv(EnvConfig(**spec.config))
    raise ConfigError(f"imitate.env_kind: unknown environment kind {spec.kind!r} (expected 'humanoid' or 'toy')")


@dataclass
class EnvFacts:
    """Sizes and DeepMimic action normaliser of an environment.

    a_mean, a_std: a = a_norm * a_std + a_mean (DeepMimic: a_mean = -offset, a_std = 1/scale);
    a_min, a_max: action bounds in raw units (for the bound penalty on the mean action); dt: control step."""

    n_s: int
    n_a: int
    a_mean: np.ndarray
    a_std: np.ndarray
    a_min: np.ndarray
    a_max: np.ndarray
    dt: float


def _first_attr(objs, names):
    for o in objs:
        for n in names:
            if o is not None and hasattr(o, n):
                v = getattr(o, n)
                return v() if callable(v) else v
    return None


def env_facts(spec: EnvSpec) -> EnvFacts:
    """Probe one environment (built and closed here) for sizes and action normalisation."""
    env = make_env(spec)
    try:
        obs, _ = env.reset(seed=0, options={"task": 0, "h": np.zeros(1), "phase": None})
        n_s = int(np.asarray(obs).shape[-1])
        layout = None
        if spec.kind == "humanoid":
            from dishctl.sim import layout as _layout

            layout = _layout
        offset = _first_attr([env, layout], ["action_offset", "ACTION_OFFSET"])
        scale = _first_attr([env, layout], ["action_scale", "ACTION_SCALE"])
        bounds = _first_attr([env], ["action_bounds"])
        if bounds is None and layout is not None and hasattr(layout, "ACTION_LOW"):
            bounds = (layout.ACTION_LOW, layout.ACTION_HIGH)
        n_a = _first_attr([env, layout], ["action_size", "ACTION_SIZE", "n_a"])
        if offset is None or scale is None:
            raise ConfigError(f"environment {spec.kind!r}: exposes no action_offset / action_scale (DeepMimic action normaliser)")
        offset = np.asarray(offset, dtype=np.float64).reshape(-1)
        scale = np.asarray(scale, dtype=np.float64).reshape(-1)
        n_a = int(n_a) if n_a is not None else offset.size
        if bounds is None:
            lo, hi = -np.inf * np.ones(n_a), np.inf * np.ones(n_a)
        else:
            lo, hi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)
        dt = _first_attr([env], ["dt", "control_dt"])
        if dt is None and "control_hz" in spec.config:
            dt = 1.0 / float(spec.config["control_hz"])
        dt = float(dt or 1.0 / 30.0)
        return EnvFacts(n_s=n_s, n_a=n_a, a_mean=-offset, a_std=1.0 / scale, a_min=lo, a_max=hi, dt=dt)
    finally:
        env.close()
