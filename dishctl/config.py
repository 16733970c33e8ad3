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
    follow:     {...}       # dishctl.planning.follow_config.FollowConfig (a user's path)
    pipeline:   {...}       # which models and maps `dishctl pipeline` runs
    later_iterations: {...} # settings laid over the sections above at iterations l >= 2

Override any field from the CLI with `--set imitate.ppo.batch_size=1024`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from dishctl._base import StrictModel, _deep_merge
from dishctl.configio import build_model, load_config
from dishctl.errors import ConfigError
from dishctl.latent.config import CollectConfig, FitLatentConfig
from dishctl.planning.config import CommandPlannerConfig, EvaluateConfig, NavigateConfig
from dishctl.planning.follow_config import FollowConfig
from dishctl.registry import DISH, MODELS, PARTICLE, PLANNERS
from dishctl.rl.config import ImitateConfig
from dishctl.sim.config import EnvConfig

MAX_ITERATIONS = 10  # the cap of L (`-L`) and of `--iter`
#: The config schema version, part of every artifact's identity: bump it when a change of the config's
#: shape or meaning is meant to make every artifact made before it stale.
CONFIG_SCHEMA_VERSION = 2


def check_iteration(iteration: int, flag: str = "--iter") -> int:
    """`iteration` if it is a DISH iteration l in 1..MAX_ITERATIONS, else `ConfigError`."""
    if not 1 <= iteration <= MAX_ITERATIONS:
        raise ConfigError(f"{flag} {iteration}: the DISH iteration l must be between 1 and {MAX_ITERATIONS} "
                          "(the same cap as -L)")
    return iteration


GoalKind = Literal["euclidean", "geodesic"]  # the registered goal distances (dishctl.planning.config.GOAL_DISTANCES)


class NavigateSpec(StrictModel):
    """The navigations `dishctl pipeline` runs on one map at every iteration."""

    map: str = Field(description="Map YAML path, or a bare name resolved against configs/maps/.")
    planners: list[Annotated[str, PLANNERS.validator()]] = Field(
        default_factory=lambda: [PARTICLE], description="Planners, each its own artifact ('greedy' = the no-planning baseline).")
    goals: list[GoalKind] = Field(
        default_factory=lambda: list[GoalKind](["euclidean"]), description="Goal distances of the reward (navigate --goal), each its own artifact.")


class PipelineConfig(StrictModel):
    """What `dishctl pipeline` runs around the imitate -> collect -> fit loop."""

    models: list[Annotated[str, MODELS.validator()]] = Field(
        default_factory=lambda: [DISH], description="Internal models fitted at iteration 1 (DISH, and the ablation's baselines).")
    later_models: list[Annotated[str, MODELS.validator()]] = Field(
        default_factory=lambda: [DISH], description="Internal models fitted at iterations l >= 2 (DISH+ alone unless the "
        "baselines are asked for too).")
    evaluate: bool = Field(True, description="Run `evaluate` once, at the last iteration, over every iteration's models.")
    paths: list[str] = Field(default_factory=list, description="Paths `follow` runs on the last iteration (files, or bare names in configs/paths/).")
    navigate: list[NavigateSpec] = Field(
        default_factory=lambda: [NavigateSpec(map="bugtrap"), NavigateSpec(map="cluttered")],
        description="Navigations run at every iteration, each with every model of `navigate_models` fitted at it.")
    navigate_models: list[Annotated[str, MODELS.validator()]] = Field(
        default_factory=lambda: [DISH], description="Internal models that navigate (those an iteration fits).")

    def fitted(self, iteration: int) -> list[str]:
        """The internal models fitted at `iteration`."""
        return self.models if iteration == 1 else self.later_models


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
    follow: FollowConfig = Field(default_factory=FollowConfig, description="Trajectory following of a user's path (`dishctl follow`).")
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig, description="What `pipeline` runs.")
    later_iterations: dict[str, Any] = Field(
        default_factory=dict, description="Settings laid over the rest of the config at every iteration l >= 2, in "
        "the same sections and fields (e.g. {imitate: {total_samples: 1000000}}): DISH+ refines iteration 1's policy "
        "and model from a warm start, so it trains shorter than iteration 1 trains from DeepMimic's walk.")

    @model_validator(mode="after")
    def _later_iterations_valid(self) -> "RunConfig":
        if self.later_iterations:
            self.at_iteration(2)  # a bad key or value there is one ConfigError now, not at iteration 2
        return self

    def at_iteration(self, iteration: int) -> "RunConfig":
        """The config a stage of `iteration` runs under: `later_iterations` laid over it from l = 2."""
        if iteration < 2 or not self.later_iterations:
            return self
        data = _deep_merge(self.model_dump(mode="json", exclude={"later_iterations"}), self.later_iterations)
        return build_model(RunConfig, data, f"later_iterations (iteration {iteration})")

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
