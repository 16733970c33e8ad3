"""Which environment the sampler builds, as picklable data, and the facts PPO needs from it.

Workers (processes or Ray actors) receive an `EnvSpec` and build their own environments; nothing
holding a physics client ever crosses a process boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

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


class ImitationEnv(Protocol):
    """What the learner reads of every environment it trains on (HumanoidImitationEnv, CommandToyEnv):
    sizes, the control step and DeepMimic's action normaliser a_norm = (a + action_offset) * action_scale
    with the raw action bounds (action_bounds = (low, high), each (n_a,))."""

    @property
    def observation_size(self) -> int: ...
    @property
    def action_size(self) -> int: ...
    @property
    def action_offset(self) -> np.ndarray: ...
    @property
    def action_scale(self) -> np.ndarray: ...
    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...
    @property
    def dt(self) -> float: ...


_PROTOCOL = ("observation_size", "action_size", "action_offset", "action_scale", "action_bounds", "dt")


def facts_of(env: ImitationEnv) -> EnvFacts:
    """The learner's facts of an environment that follows `ImitationEnv`."""
    missing = [n for n in _PROTOCOL if not hasattr(env, n)]
    if missing:
        raise ConfigError(f"environment {type(env).__name__}: lacks {', '.join(missing)} (dishctl.rl.envs.ImitationEnv)")
    n_a = int(env.action_size)
    offset, scale = (np.asarray(v, dtype=np.float64).reshape(n_a) for v in (env.action_offset, env.action_scale))
    lo, hi = (np.asarray(b, dtype=np.float64).reshape(n_a) for b in env.action_bounds)
    return EnvFacts(n_s=int(env.observation_size), n_a=n_a, a_mean=-offset, a_std=1.0 / scale, a_min=lo, a_max=hi,
                    dt=float(env.dt))


def env_facts(spec: EnvSpec) -> EnvFacts:
    """The facts of the environment `spec` builds (built and closed here)."""
    env = make_env(spec)
    try:
        return facts_of(env)
    finally:
        env.close()
