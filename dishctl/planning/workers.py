"""What a worker of evaluate or navigate builds once, from files: the humanoid env, the low-level
policies pi(a|s,h) and the internal models, so that episodes can run in `dishctl.pool` workers.

A `HumanoidSetup` is small and picklable (an env config, policy references, model file paths): it
travels to each spawned worker, which builds its own `HumanoidWorld` from it; the stage's process
builds one the same way when it runs the episodes itself (workers = 1), so both see the same objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from dishctl.latent.base import InternalModel

Key = Any  # a models-dict key: a model name, or (name, iteration)
PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class HumanoidWorld:
    """The built env, models and policies (per key) that episodes run on."""

    env: Any
    models: dict[Key, InternalModel]
    policies: dict[Key, PolicyFn]

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class HumanoidSetup:
    """How to build a `HumanoidWorld`: `env` an EnvConfig (JSON), `models[key] = (model file, kind)`,
    `policies[key]` a reference `dishctl.rl.playback.load_policy` reads (an imitate checkpoint file,
    'deepmimic:<name>'), `device` the models' torch device."""

    env: dict[str, Any]
    models: dict[Key, tuple[str, str]]
    policies: dict[Key, str]
    device: str = "cpu"

    def build(self, num_threads: int = 1) -> HumanoidWorld:
        """The world, with torch at `num_threads` threads in this process."""
        import torch

        from dishctl.latent.io import load_model
        from dishctl.rl.playback import c_stdout_to_stderr, load_policy
        from dishctl.sim.config import EnvConfig
        from dishctl.sim.env import HumanoidImitationEnv

        torch.set_num_threads(num_threads)
        models = {k: load_model(path, expect_kind=kind).to(self.device).eval() for k, (path, kind) in self.models.items()}
        loaded = {ref: load_policy(ref) for ref in dict.fromkeys(self.policies.values())}  # once per reference
        policies = {k: loaded[ref] for k, ref in self.policies.items()}
        with c_stdout_to_stderr():
            env = HumanoidImitationEnv(EnvConfig(**self.env))
        return HumanoidWorld(env, models, policies)
