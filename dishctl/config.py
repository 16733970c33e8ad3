"""The whole run's config: one pydantic model composed of each subpackage's section.

YAML layout (every section optional; defaults are the paper's values)::

    run: paper              # artifacts go to <artifact_root>/<run>/iter-<l>/<stage>
    artifact_root: artifacts
    seed: 0                 # the one seed; stages derive theirs from it
    iterations: 1           # L of Algorithm 2 (1 = DISH, 2 = DISH+)
    device: cpu             # torch device of every learning computation: cpu | cuda | auto
    env:        {...}       # dishctl.sim.config.EnvConfig
    imitate:    {...}       # dishctl.rl.config.ImitateConfig (ppo, sampler, network, ...)
    command_planner: {...}  # dishctl.planning.config.CommandPlannerConfig (h inside imitate at l >= 2)
    collect:    {...}       # dishctl.latent.config.CollectConfig
    fit_latent: {...}       # dishctl.latent.config.FitLatentConfig (apiae, baseline, ...)
    evaluate:   {...}       # dishctl.planning.config.EvaluateConfig (planner, controller)
    navigate:   {...}       # dishctl.planning.config.NavigateConfig (planner, controller)
    pipeline:   {...}       # which models and maps `dishctl pipeline` runs

Override any field from the CLI with `--set imitate.ppo.batch_size=1024`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from dishctl._base import StrictModel
from dishctl.configio import load_config
from dishctl.errors import ConfigError
from dishctl.latent.config import CollectConfig, FitLatentConfig
from dishctl.planning.config import CommandPlannerConfig, EvaluateConfig, NavigateConfig
from dishctl.registry import DISH, MODELS
from dishctl.rl.config import ImitateConfig
from dishctl.sim.config import EnvConfig

MAX_ITERATIONS = 10  # the cap of L (`-L`) and of `--iter`


def check_iteration(iteration: int, flag: str = "--iter") -> int:
    """`iteration` if it is a DISH iteration l in 1..MAX_ITERATIONS, else `ConfigError`."""
    if not 1 <= iteration <= MAX_ITERATIONS:
        raise ConfigError(f"{flag} {iteration}: the DISH iteration l must be between 1 and {MAX_ITERATIONS} "
                          "(the same cap as -L)")
    return iteration


class PipelineConfig(StrictModel):
    """What `dishctl pipeline` runs after the imitate -> collect -> fit loop."""

    models: list[Annotated[str, MODELS.validator()]] = Field(
        default_factory=lambda: [DISH], description="Internal models fitted at every iteration."
    )
    evaluate: bool = Field(True, description="Run `evaluate` on the last iteration.")
    maps: list[str] = Field(default_factory=lambda: ["bugtrap", "cluttered"],
                            description="Maps `navigate` runs on the last iteration.")


class RunConfig(StrictModel):
    """One DISH run: shared settings plus one section per stage."""

    run: str = Field("default", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="Run name (folder under artifact_root).")
    artifact_root: Path = Field(Path("artifacts"), description="Root folder of the artifact store.")
    seed: int = Field(0, ge=0, description="The run's one seed; every stage derives its seed from it.")
    iterations: int = Field(1, ge=1, le=MAX_ITERATIONS, description="L of Algorithm 2 (1 = DISH, 2 = DISH+).")
    device: Literal["cpu", "cuda", "auto"] = Field("cpu", description="Torch device for learning and planning.")
    env: EnvConfig = Field(default_factory=EnvConfig, description="The humanoid imitation environment.")
    imitate: ImitateConfig = Field(default_factory=ImitateConfig, description="Low-level policy training (PPO).")
    command_planner: CommandPlannerConfig = Field(default_factory=CommandPlannerConfig,
                                                  description="The l-1 planner commanding h inside imitate at l >= 2.")
    collect: CollectConfig = Field(default_factory=CollectConfig, description="Rollout collection under random h.")
    fit_latent: FitLatentConfig = Field(default_factory=FitLatentConfig, description="Internal-model fitting.")
    evaluate: EvaluateConfig = Field(default_factory=EvaluateConfig, description="Trajectory-following evaluation.")
    navigate: NavigateConfig = Field(default_factory=NavigateConfig, description="Navigation with the planner.")
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig, description="What `pipeline` runs.")

    def torch_device(self) -> str:
        """The resolved torch device ('auto' -> cuda when present)."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def stage_seed(self, stage: str, iteration: int) -> int:
        """A distinct, reproducible seed per (stage, iteration) derived from the run's seed."""
        import zlib

        return (self.seed * 1_000_003 + zlib.crc32(f"{stage}:{iteration}".encode())) % (2**31 - 1)


def load_run_config(path: str | Path | None, overrides: list[str] | None = None) -> RunConfig:
    """Load a `RunConfig` from YAML plus `--set` overrides (`ConfigError` names file and field)."""
    return load_config(RunConfig, path, overrides)
