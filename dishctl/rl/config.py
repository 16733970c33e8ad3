"""Config models of the RL subpackage: networks, PPO, exploration, sampling and the imitate stage.

Defaults are DeepMimic's (pybullet_data `data/agents/ct_agent_humanoid_ppo.txt`) and the paper's
(Sec. 3.3, App. low-level); DESIGN.md section 2 lists them. Every value the training loop uses
lives here so a run is fully described by its resolved config.
"""

from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import Field, model_validator

from dishctl._base import EXECUTION, StrictModel


class NetworkConfig(StrictModel):
    """Sizes of the actor pi(a|s,h) and of the per-task critics V_t(s) (paper: [197, 1024, 512, 1])."""

    actor_hidden: list[int] = Field([1024, 512], description="hidden ReLU layer widths of the actor")
    critic_hidden: list[int] = Field([1024, 512], description="hidden ReLU layer widths of each critic")
    actor_init_output_scale: float = Field(
        0.01, gt=0, description="uniform init range of the actor's output layer (DeepMimic ActorInitOutputScale)"
    )
    state_norm_eps: float = Field(0.02, gt=0, description="lower bound on the state normaliser's std (DeepMimic)")
    state_norm_clip: float = Field(
        float("inf"), gt=0, description="clip of normalised state entries (DeepMimic: none)"
    )


class ExplorationConfig(StrictModel):
    """DeepMimic exploration: Gaussian noise of std `noise` in normalised action units, applied to a
    step with probability `rate` (the rest take the mean action and do not drive the actor), both
    interpolated linearly from *_beg to *_end over `anneal_samples` samples."""

    noise_beg: float = Field(0.05, gt=0, description="exploration std at sample 0 (normalised action units)")
    noise_end: float = Field(0.05, gt=0, description="exploration std after anneal_samples")
    rate_beg: float = Field(1.0, ge=0, le=1, description="probability that a step explores, at sample 0")
    rate_end: float = Field(0.2, ge=0, le=1, description="probability that a step explores, after anneal_samples")
    anneal_samples: int = Field(64_000_000, gt=0, description="samples over which noise and rate are annealed")


class OptimizerConfig(StrictModel):
    """One optimiser (DeepMimic uses SGD with momentum for both actor and critic)."""

    kind: Literal["sgd", "adam"] = Field("sgd", description="'sgd' (with momentum, DeepMimic) or 'adam'")
    lr: float = Field(2.5e-6, gt=0, description="step size")
    momentum: float = Field(0.9, ge=0, lt=1, description="SGD momentum (ignored by adam)")
    weight_decay: float = Field(
        5e-4, ge=0, description="L2 penalty coefficient on weights, added to the loss as wd * sum(w^2)/2 (DeepMimic)"
    )


def _actor_opt() -> OptimizerConfig:
    return OptimizerConfig(kind="sgd", lr=2.5e-6, momentum=0.9, weight_decay=5e-4)


def _critic_opt() -> OptimizerConfig:
    return OptimizerConfig(kind="sgd", lr=0.01, momentum=0.9, weight_decay=0.0)


class PPOConfig(StrictModel):
    """PPO as DeepMimic runs it (one epoch over the batch, TD(lambda) targets, clipped ratio,
    normalised and clipped advantages, action-bound penalty), one critic per task."""

    discount: float = Field(0.95, gt=0, lt=1, description="discount gamma")
    td_lambda: float = Field(0.95, ge=0, le=1, description="TD(lambda) / GAE lambda")
    ratio_clip: float = Field(0.2, gt=0, description="PPO ratio clip epsilon")
    batch_size: int = Field(4096, gt=0, description="samples per iteration (all workers together)")
    minibatch_size: int = Field(256, gt=0, description="samples per SGD step")
    epochs: int = Field(1, gt=0, description="passes over the batch per iteration")
    norm_adv_clip: float = Field(4.0, gt=0, description="clip of the normalised advantage (DeepMimic NormAdvClip)")
    action_bound_weight: float = Field(
        1.0, ge=0, description="weight of the penalty on the normalised mean action leaving the action bounds"
    )
    actor_opt: OptimizerConfig = Field(default_factory=_actor_opt, description="actor optimiser")
    critic_opt: OptimizerConfig = Field(default_factory=_critic_opt, description="critic optimiser")
    h_lr_scale: float = Field(
        1.0,
        gt=0,
        description="step-size multiplier for the actor's first-layer weights on h (new weights when warm-started)",
    )
    desired_kl: Optional[float] = Field(
        None,
        gt=0,
        description="KL-adaptive actor step (rsl_rl): after each minibatch the actor step is /1.5 when KL(pi_old||pi) > 2x this, x1.5 below 0.5x; None: fixed step",
    )
    actor_lr_bounds: list[float] = Field(
        [1e-7, 1e-3], min_length=2, max_length=2, description="[min, max] of the adaptive actor step"
    )
    critic_warmup_iters: int = Field(
        0, ge=0, description="iterations at the start that update only the critics (use ~8 when warm-starting)"
    )
    normalizer_samples: int = Field(
        1_000_000, ge=0, description="the state normaliser is updated from samples until this many were seen"
    )
    value_norm: Literal["reward_bounds", "running"] = Field(
        "reward_bounds",
        description="value normaliser: DeepMimic's fixed one from the reward range [r_min, r_max]/(1-gamma), or running",
    )
    reward_min: float = Field(0.0, description="smallest per-step reward (DeepMimic imitation reward: 0)")
    reward_max: float = Field(1.0, description="largest per-step reward (DeepMimic imitation reward: 1)")
    fail_value: float = Field(0.0, description="value of a state where the episode failed (fell): r_fail/(1-gamma)")
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig, description="exploration schedule")
    device: str = Field("cpu", description="torch device of the learner's update ('cpu', 'cuda')")
    learner_threads: int = Field(1, gt=0, description="torch threads of the learner process")

    @model_validator(mode="after")
    def _check(self) -> "PPOConfig":
        if self.minibatch_size > self.batch_size:
            raise ValueError(f"ppo.minibatch_size ({self.minibatch_size}) > ppo.batch_size ({self.batch_size})")
        if self.reward_max <= self.reward_min:
            raise ValueError("ppo.reward_max must be > ppo.reward_min")
        return self


class SamplerConfig(StrictModel):
    """How samples are gathered: in the learner's process, in local worker processes, or in Ray actors."""

    # the backend and how it heals are EXECUTION fields: the three give the same segments for the same
    # seeds (tests/test_rl_sampler.py), so a run started locally may go on on a Ray cluster
    backend: Literal["inline", "local", "ray"] = Field(
        "local", json_schema_extra=EXECUTION,
        description="'inline' (learner's process), 'local' (worker processes) or 'ray' (Ray actors)",
    )
    n_workers: Optional[int] = Field(None, gt=0, description="worker count; default one per core")
    envs_per_worker: int = Field(1, gt=0, description="environments stepped in lockstep by one worker")
    ray_address: Optional[str] = Field(None, json_schema_extra=EXECUTION,
                                       description="Ray cluster address; None starts a local Ray")
    worker_timeout_s: float = Field(
        600.0, gt=0, json_schema_extra=EXECUTION,
        description="a worker silent this long while sampling is treated as dead and replaced",
    )
    max_restarts: int = Field(20, ge=0, json_schema_extra=EXECUTION,
                              description="worker replacements allowed in one run before giving up")

    def resolved_workers(self) -> int:
        import os

        return self.n_workers or max(1, os.cpu_count() or 1)


class ToyEnvConfig(StrictModel):
    """The cheap command-tracking environment used by tests and the smoke profile."""

    n_s: int = Field(8, ge=3, description="state size (2 phase features + n_s-2 internal states)")
    n_a: int = Field(4, gt=0, description="action size")
    episode_steps: int = Field(100, gt=0, description="time limit in steps (truncation)")
    fall_bound: float = Field(3.0, gt=0, description="|x_j| above this ends the episode as a fall")
    dt: float = Field(1.0 / 30.0, gt=0, description="control step [s]")
    step_delay_s: float = Field(0.0, ge=0, description="sleep per step, to mimic a slow simulator (sampler tests)")


class CommandScheduleConfig(StrictModel):
    """When the task (and so h = w^T onehot(t)) changes inside a training episode. The planner
    changes h every 0.25-1 s at test time, so the policy must learn to survive switches."""

    switch_every_s: Optional[list[float]] = Field(
        None,
        description="[a, b]: switch to another task every U(a, b) seconds inside an episode; None: h is fixed per episode",
    )

    @model_validator(mode="after")
    def _check(self) -> "CommandScheduleConfig":
        r = self.switch_every_s
        if r is not None and (len(r) != 2 or not (0 < r[0] <= r[1] < float("inf"))):
            raise ValueError(f"commands.switch_every_s must be [a, b] with 0 < a <= b < inf, got {r}")
        return self


class ImitateConfig(StrictModel):
    """The `dishctl imitate` stage: multi-task PPO of pi(a|s,h) on the imitation tasks."""

    iteration: int = Field(1, ge=1, description="DISH iteration l; l >= 2 takes commands from the planner")
    command_weights: list[float] = Field(
        [-1.0, 0.0, 1.0], description="w in h = w^T onehot(t) at iteration 1 (task 0 left, 1 straight, 2 right)"
    )
    tasks: Optional[list[int]] = Field(None, description="task ids trained; None: all of command_weights")
    task_weights: Optional[list[float]] = Field(
        None,
        description="relative probability of drawing each trained task at an episode start (and at a switch, "
        "among the others); None: uniform. Not in DeepMimic (one clip per policy): a flagged option for a weak task",
    )
    total_samples: int = Field(2_000_000, gt=0, json_schema_extra=EXECUTION,
                               description="stop after this many samples (asking for more extends the same artifact)")
    checkpoint_every: int = Field(10, gt=0, description="iterations between checkpoints")
    max_wall_s: Optional[float] = Field(
        None, gt=0, json_schema_extra=EXECUTION, description="stop (checkpointed, resumable) once this call has trained this long [s]; time boxes"
    )
    keep_checkpoints: int = Field(3, ge=1, description="numbered checkpoints kept besides latest.pt")
    seed: int = Field(0, description="the run's one seed")
    init: Optional[str] = Field(
        None, description="warm start when --init is not given: 'deepmimic:<name>' or an imitate artifact id"
    )
    commands: CommandScheduleConfig = Field(
        default_factory=CommandScheduleConfig, description="when the task / command changes inside an episode"
    )
    root_rot_fail_deg: Optional[float] = Field(
        None,
        gt=0,
        le=180,
        description="training only: env.root_rot_fail_deg while sampling (DeepMimic --enable_root_rot_fail: 90); None: the env's own",
    )
    eval_every: int = Field(
        0, ge=0, description="iterations between in-loop evaluations (mean action, h = w_t, from phase 0); 0: none"
    )
    eval_seconds: float = Field(8.0, gt=0, description="length of each in-loop evaluation episode [s]")
    env_kind: Literal["humanoid", "toy"] = Field("humanoid", description="'humanoid' (dishctl.sim) or 'toy'")
    toy: ToyEnvConfig = Field(default_factory=ToyEnvConfig, description="toy env settings (env_kind='toy')")
    network: NetworkConfig = Field(default_factory=NetworkConfig, description="network sizes")
    ppo: PPOConfig = Field(default_factory=PPOConfig, description="PPO settings")
    sampler: SamplerConfig = Field(default_factory=SamplerConfig, description="sampling backend")

    @model_validator(mode="after")
    def _check(self) -> "ImitateConfig":
        if not self.command_weights:
            raise ValueError("imitate.command_weights must name at least one task")
        if self.tasks is not None:
            bad = [t for t in self.tasks if not 0 <= t < len(self.command_weights)]
            if bad or not self.tasks:
                raise ValueError(f"imitate.tasks {self.tasks}: ids must lie in [0, {len(self.command_weights)})")
        if self.task_weights is not None:
            n, tw = len(self.task_ids()), self.task_weights
            if len(tw) != n or not all(math.isfinite(x) and x >= 0 for x in tw) or sum(tw) <= 0:
                raise ValueError(f"imitate.task_weights {tw}: need {n} finite weights >= 0 (one per trained task), "
                                 "not all zero")
        return self

    def task_ids(self) -> list[int]:
        return list(self.tasks) if self.tasks is not None else list(range(len(self.command_weights)))
