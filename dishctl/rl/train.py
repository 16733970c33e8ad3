"""The imitate training loop: sample -> PPO update -> log -> checkpoint, resumable bit-for-bit.

`train(config, out_dir, init=None, resume=False, progress=None, env_config=None) -> TrainResult`

out_dir receives
  latest.pt                 the newest checkpoint (see dishctl.rl.checkpoint), every
                            `checkpoint_every` iterations and at the end
  ckpt_<iteration>.pt       the last `keep_checkpoints` numbered checkpoints
  train_log.csv             one row per iteration (columns: LOG_COLUMNS)
A kill loses at most one checkpoint interval; `resume=True` loads latest.pt, truncates the log to
its iteration and continues; with the same config the curve is identical to an uninterrupted run
(workers are reseeded from the run seed at every checkpoint boundary, see dishctl.rl.sampler).
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, cast

import numpy as np
import torch

from dishctl._base import identity_dump
from dishctl.errors import ConfigError
from dishctl.registry import is_deepmimic
from dishctl.rl import checkpoint as ckpt
from dishctl.rl.config import ImitateConfig
from dishctl.rl.envs import EnvFacts, EnvSpec, env_facts
from dishctl.rl.ppo import PPOLearner, build_batch
from dishctl.rl.sampler import Segment, make_sampler

LOG_NAME = "train_log.csv"

# columns that depend on the machine's speed, not on the learning (left out of curve comparisons)
TIMING_COLUMNS = ("wall_s", "samples_per_s", "iter_s", "sample_s", "update_s", "env_step_s", "plan_s", "restarts")


def log_columns(n_tasks: int) -> list[str]:
    per_task = []
    for t in range(n_tasks):
        per_task += [f"return_t{t}", f"ep_len_s_t{t}", f"episodes_t{t}", f"fall_frac_t{t}", f"reward_per_step_t{t}",
                     f"samples_t{t}", f"eval_yaw_dps_t{t}", f"eval_speed_t{t}", f"eval_seconds_t{t}"]
    return ["iteration", "samples", *TIMING_COLUMNS, *per_task, "reward_per_step", "episodes",
            "actor_loss", "critic_loss", "approx_kl", "clip_frac", "bound_loss", "adv_std", "value_mean",
            "target_mean", "exp_noise", "exp_rate", "exp_frac", "actor_trained", "actor_lr", "h_abs_mean", "h_over1_frac"]


@dataclass
class TrainResult:
    out_dir: Path
    iteration: int
    samples: int
    wall_s: float
    checkpoint: Path
    log: Path
    last_row: dict[str, Any] = field(default_factory=dict)
    restarts: int = 0


def env_spec_of(config: ImitateConfig, env_config: Any = None) -> EnvSpec:
    """The env the workers build: the run's env, with the training-only root-rotation failure."""
    if config.env_kind == "toy":
        return EnvSpec("toy", config.toy.model_dump())
    if env_config is None:
        from dishctl.sim.config import EnvConfig

        env_config = EnvConfig()
    cfg = env_config.model_dump() if hasattr(env_config, "model_dump") else dict(env_config)
    if config.root_rot_fail_deg is not None:
        cfg["root_rot_fail_deg"] = config.root_rot_fail_deg
    return EnvSpec("humanoid", cfg)


def _config_json(config: ImitateConfig) -> str:
    return json.dumps(config.model_dump(), sort_keys=True)  # python json keeps inf (Infinity)


def apply_init(learner: PPOLearner, init: str | Path, n_h: int) -> dict[str, Any]:
    """Warm start: 'deepmimic:<name>' (DeepMimic policy, first layer extended by zero h-columns,
    its critic copied to every task, normalisers carried over) or an imitate checkpoint / folder.
    Returns a description for the log / manifest."""
    text = str(init)
    if is_deepmimic(text):
        from dishctl.rl import deepmimic

        t = deepmimic.warm_start_tensors(text, n_h=n_h)
        actor = learner.actor
        lin = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)]
        n_s = actor.n_s
        if t["actor.0.weight"].shape != (actor.l0.weight.shape[0], n_s + n_h) or len(lin) != 2:
            raise ConfigError(f"init {text}: DeepMimic actor 197-1024-512-36 does not fit network.actor_hidden "
                              f"{learner.net_cfg.actor_hidden} / state size {n_s}")
        with torch.no_grad():
            actor.l0.weight.copy_(t["actor.0.weight"][:, :n_s])
            actor.w_h.copy_(t["actor.0.weight"][:, n_s:])  # zeros: h starts without effect
            actor.l0.bias.copy_(t["actor.0.bias"])
            for i, m in enumerate(lin, start=1):
                m.weight.copy_(t[f"actor.{i}.weight"])
                m.bias.copy_(t[f"actor.{i}.bias"])
            for net in learner.critics.nets:
                cl = [m for m in cast(torch.nn.Sequential, net) if isinstance(m, torch.nn.Linear)]
                for i, m in enumerate(cl):
                    w = t[f"critic.{i}.weight"]
                    m.weight.copy_(w[:, :n_s] if i == 0 else w)
                    m.bias.copy_(t[f"critic.{i}.bias"])
        learner.s_norm.set_mean_std(t["s_mean"].double().numpy(), t["s_std"].double().numpy())
        # the carried-over normaliser counts as full, so it stays what the walk policy was trained with
        learner.s_norm.count.fill_(max(float(t["s_count"].reshape(-1)[0]), float(learner.cfg.normalizer_samples)))
        env_a_mean, env_a_std = learner.a_norm.mean.numpy().copy(), learner.a_norm.std.numpy().copy()
        learner.a_norm.set_mean_std(t["a_mean"].double().numpy(), t["a_std"].double().numpy())
        learner.val_norm.set_mean_std(t["val_mean"].double().numpy(), t["val_std"].double().numpy())
        learner._build_optimizers()
        return {"init": text, "a_norm_max_diff_vs_env": float(max(np.abs(env_a_mean - learner.a_norm.mean.numpy()).max(),
                                                                    np.abs(env_a_std - learner.a_norm.std.numpy()).max()))}
    d = ckpt.load_checkpoint(init)
    if int(d["n_tasks"]) != learner.n_tasks or int(d["n_h"]) != n_h:
        raise ConfigError(f"init {text}: checkpoint has {d['n_tasks']} tasks / n_h={d['n_h']}, "
                          f"this run {learner.n_tasks} / {n_h}")
    learner.load_state_dict(d["learner"], optimizers=False)
    learner._build_optimizers()
    return {"init": text, "init_samples": int(d["samples"])}


def _episode_stats(segments: list[Segment], n_tasks: int, dt: float, batch_task: np.ndarray,
                   batch_r: np.ndarray) -> dict[str, float]:
    row: dict[str, float] = {}
    eps = [e for seg in segments for e in seg.episodes]
    for t in range(n_tasks):
        et = [e for e in eps if e["task"] == t]
        m = batch_task == t
        row[f"return_t{t}"] = float(np.mean([e["return"] for e in et])) if et else math.nan
        row[f"ep_len_s_t{t}"] = float(np.mean([e["length"] for e in et]) * dt) if et else math.nan
        row[f"episodes_t{t}"] = float(len(et))
        row[f"fall_frac_t{t}"] = float(np.mean([e["fell"] for e in et])) if et else math.nan
        row[f"reward_per_step_t{t}"] = float(batch_r[m].mean()) if m.any() else math.nan
        row[f"samples_t{t}"] = float(m.sum())
    row["episodes"] = float(len(eps))
    row["reward_per_step"] = float(batch_r.mean())
    return row


class _Evaluator:
    """In-loop evaluation: one mean-action episode per task at h = w_t from phase 0, in the
    learner's process, in the run's env without the training-only root-rotation failure (the
    behaviour a user gets): yaw rate [deg/s], speed (path length / time) [m/s], seconds survived."""

    def __init__(self, spec: EnvSpec, config: ImitateConfig):
        from dishctl.rl.envs import make_env

        cfg = dict(spec.config)
        if spec.kind == "humanoid":
            cfg["root_rot_fail_deg"] = None
        self.env = make_env(EnvSpec(spec.kind, cfg))
        self.w = list(config.command_weights)
        self.tasks = config.task_ids()
        self.seconds = config.eval_seconds

    def __call__(self, learner: PPOLearner) -> dict[str, float]:
        layers = learner.actor.numpy_layers()
        s_mean, s_std = learner.s_norm.numpy_mean_std()
        a_mean, a_std = learner.a_norm.mean.numpy(), learner.a_norm.std.numpy()
        from dishctl.rl.sampler import numpy_mlp_forward

        out: dict[str, float] = {}
        for t in self.tasks:
            h = np.array([self.w[t]])
            s, info = self.env.reset(seed=0, options={"task": t, "h": h, "phase": 0.0})
            p0 = np.asarray(info["planar_pose"], dtype=np.float64)
            prev, yaw, path, k = p0, 0.0, 0.0, 0
            n = int(round(self.seconds / self.env.dt))
            for k in range(1, n + 1):  # noqa: B007  (k counts the steps survived, read after the loop)
                xs = (np.asarray(s, np.float64) - s_mean) / s_std
                if math.isfinite(learner.s_norm.clip):
                    xs = np.clip(xs, -learner.s_norm.clip, learner.s_norm.clip)
                x = np.concatenate([xs, h])[None].astype(np.float32)
                a = numpy_mlp_forward(layers, x)[0].astype(np.float64) * a_std + a_mean
                s, _, term, trunc, info = self.env.step(a)
                p = np.asarray(info["planar_pose"], dtype=np.float64)
                yaw += math.remainder(p[2] - prev[2], 2 * math.pi)
                path += float(np.hypot(*(p[:2] - prev[:2])))
                prev = p
                if term or trunc:
                    break
            el = k * self.env.dt
            out[f"eval_yaw_dps_t{t}"] = math.degrees(yaw / el)
            out[f"eval_speed_t{t}"] = path / el
            out[f"eval_seconds_t{t}"] = el
        return out

    def close(self) -> None:
        self.env.close()


def _read_log(path: Path, upto_iteration: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if int(r["iteration"]) <= upto_iteration]


def read_log(path: str | Path) -> list[dict[str, float]]:
    """The training log as a list of rows of floats."""
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("", None) else math.nan for k, v in r.items()} for r in csv.DictReader(f)]


@dataclass
class _Run:
    """Where a training run stands (what a checkpoint saves besides the learner)."""

    iteration: int = 0
    samples: int = 0
    wall_s: float = 0.0
    restarts: int = 0
    init_info: dict[str, Any] = field(default_factory=dict)


def _check_resumable(config: ImitateConfig, latest: Path, state: dict[str, Any]) -> None:
    """Compare as configs (fields added to ImitateConfig since the checkpoint take their defaults):
    only how long to train and where the (already applied) warm start came from may differ."""
    # what may change on resuming: the EXECUTION fields (the sample target, the time box, the sampler's
    # backend) and the warm start's name
    try:
        old = identity_dump(ImitateConfig.model_validate(json.loads(state["config"])))
    except ValueError as exc:
        raise ConfigError(f"resume {latest}: the checkpoint's config no longer validates ({exc})") from None
    new = identity_dump(config)
    old.pop("init", None)
    new.pop("init", None)
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if diff:
        raise ConfigError(f"resume {latest}: config differs from the checkpoint's in {diff} "
                          "(only total_samples may change when resuming)")


def _start(learner: PPOLearner, state: dict[str, Any] | None, init: str | Path | None, n_h: int,
           log_path: Path) -> tuple[_Run, list[dict[str, str]]]:
    """The run's starting point and its log rows so far: the checkpoint's, or a (warm) start."""
    if state is None:
        return _Run(init_info=apply_init(learner, init, n_h) if init is not None else {}), []
    learner.load_state_dict(state["learner"])
    run = _Run(int(state["iteration"]), int(state["samples"]), float(state["wall_s"]), int(state.get("restarts", 0)),
               json.loads(state.get("init", "{}")))  # keep saying where the run was warm-started from
    return run, _read_log(log_path, run.iteration)


def _rewrite_log(log_path: Path, cols: list[str], rows: list[dict[str, str]]) -> None:
    """The log as far as the checkpoint: drops rows past it."""
    with open(log_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})


def _sampler_of(config: ImitateConfig, spec: EnvSpec, command_planner: Any) -> Any:
    sc = config.sampler
    n_workers = sc.resolved_workers() if sc.backend != "inline" else (sc.n_workers or 1)
    return make_sampler(sc.backend, spec, n_workers, sc.envs_per_worker, config.seed, config.command_weights,
                        config.task_ids(), ray_address=sc.ray_address, timeout_s=sc.worker_timeout_s,
                        max_restarts=sc.max_restarts, switch_every_s=config.commands.switch_every_s,
                        commander=command_planner, task_weights=config.task_weights)


def _save(out: Path, config: ImitateConfig, spec: EnvSpec, facts: EnvFacts, n_h: int, run: _Run,
          learner: PPOLearner, sampler_restarts: int) -> Path:
    """latest.pt and ckpt_<iteration>.pt (keeping the newest `keep_checkpoints`)."""
    payload = {
        "iteration": run.iteration, "samples": run.samples, "wall_s": run.wall_s,
        "restarts": run.restarts + sampler_restarts,
        "config": _config_json(config), "env": {"kind": spec.kind, "config": json.dumps(spec.config, default=str)},
        "facts": ckpt.facts_to_dict(facts), "n_h": n_h, "n_tasks": len(config.command_weights),
        "command_weights": list(config.command_weights), "init": json.dumps(run.init_info),
        "learner": learner.state_dict(),
    }
    latest = out / ckpt.LATEST
    ckpt.save_checkpoint(latest, payload)
    ckpt.save_checkpoint(out / f"ckpt_{run.iteration:06d}.pt", payload)
    for old in sorted(out.glob("ckpt_*.pt"))[: -config.keep_checkpoints]:
        old.unlink(missing_ok=True)
    return latest


def _iteration(learner: PPOLearner, sampler: Any, steps: int, config: ImitateConfig, run: _Run,
               facts: EnvFacts) -> dict[str, Any]:
    """One PPO iteration: sample with the current exploration, update, advance `run`; its log row."""
    n_tasks = len(config.command_weights)
    t0 = time.perf_counter()
    noise, rate = learner.exploration(run.samples)
    segs = sampler.sample(learner.policy_params(noise, rate), steps)
    t1 = time.perf_counter()
    batch = build_batch(segs)
    stats = learner.update(batch, noise=noise, train_actor=run.iteration >= config.ppo.critic_warmup_iters)
    t2 = time.perf_counter()
    run.samples += batch.n
    run.iteration += 1
    dt_iter = t2 - t0
    run.wall_s += dt_iter
    return {"iteration": run.iteration, "samples": run.samples, "wall_s": run.wall_s,
            "samples_per_s": batch.n / dt_iter, "iter_s": dt_iter, "sample_s": t1 - t0, "update_s": t2 - t1,
            "env_step_s": float(np.mean([s.env_time_s for s in segs])),
            "plan_s": float(np.mean([s.plan_time_s for s in segs])), "restarts": run.restarts + sampler.restarts,
            **_episode_stats(segs, n_tasks, facts.dt, batch.task, batch.r),
            **{k: stats[k] for k in ("actor_loss", "critic_loss", "approx_kl", "clip_frac", "bound_loss", "adv_std",
                                     "value_mean", "target_mean")},
            "exp_noise": noise, "exp_rate": rate, "exp_frac": float(batch.exp.mean()),
            "actor_trained": stats["actor_trained"], "actor_lr": stats["actor_lr"], **_command_stats(segs)}


def _command_stats(segs: list) -> dict[str, float]:
    """What the policy was commanded over the iteration's samples: mean |h| and the share with
    |h| > 1 (beyond the iteration-1 tasks' range; at iteration >= 2 the planner's h)."""
    h = np.abs(np.concatenate([np.asarray(s.h, dtype=np.float64).reshape(-1) for s in segs]))
    return {"h_abs_mean": float(h.mean()), "h_over1_frac": float(np.mean(h > 1.0 + 1e-6))}


def train(config: ImitateConfig, out_dir: str | Path, init: str | Path | None = None, resume: bool = False,
          progress: Callable[..., None] | None = None, env_config: Any = None,
          stop_after_iterations: int | None = None, command_planner: Any = None,
          scalars: Callable[[dict[str, Any]], None] | None = None) -> TrainResult:
    """Multi-task PPO of pi(a|s,h) (paper Alg. 2 line 'train the policy', iteration l = config.iteration).

    init: 'deepmimic:humanoid3d_walk' or an imitate checkpoint path (ignored when resuming from an
    existing latest.pt). progress(done_samples, total_samples, description, **info) is called after
    every iteration. stop_after_iterations: return (after checkpointing) once that many iterations
    ran in this call, as an interruption would (tests).
    command_planner: a `dishctl.planning.commander.CommandPlannerSpec` (required at iteration >= 2):
    every sampling worker plans h with it on the iteration l-1 internal model.
    scalars: called with every row written to the log (e.g. a `dishctl.tblog.ScalarLog`)."""
    command_planner = _command_planner_for(config, command_planner)
    torch.set_num_threads(config.ppo.learner_threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log_path, latest = out / LOG_NAME, out / ckpt.LATEST
    spec = env_spec_of(config, env_config)
    n_tasks, n_h = len(config.command_weights), 1
    cols = log_columns(n_tasks)

    state = _resume_state(config, latest, resume)
    facts: EnvFacts = ckpt.facts_from_dict(state["facts"]) if state is not None else env_facts(spec)
    learner = PPOLearner(facts, n_h, n_tasks, config.network, config.ppo, config.seed)
    run, rows = _start(learner, state, init, n_h, log_path)
    _rewrite_log(log_path, cols, rows)

    sampler = _sampler_of(config, spec, command_planner)
    steps = int(math.ceil(config.ppo.batch_size / sampler.n_envs_total))
    evaluator = _evaluator_of(spec, config)
    call_t0 = time.monotonic()
    ran = 0
    last_row: dict[str, Any] = {}
    try:
        sampler.reseed(run.iteration)  # checkpoint boundary (or start): episodes and worker RNGs restart
        with open(log_path, "a", newline="") as logf:
            writer = csv.DictWriter(logf, fieldnames=cols)
            while run.samples < config.total_samples:
                row = _iteration(learner, sampler, steps, config, run, facts)
                ran += 1
                _evaluate_if_due(evaluator, learner, config, run, row)
                writer.writerow(row)
                logf.flush()
                if scalars is not None:
                    scalars(row)
                last_row = row
                boundary = run.iteration % config.checkpoint_every == 0
                finished = run.samples >= config.total_samples
                stop = _interrupted(config, ran, stop_after_iterations, call_t0)
                if boundary or finished or stop:
                    _save(out, config, spec, facts, n_h, run, learner, sampler.restarts)
                _report_progress(progress, config, run, row, n_tasks)
                if finished or stop:
                    break
                if boundary:
                    sampler.reseed(run.iteration)
    finally:
        _close(sampler, evaluator)
    return TrainResult(out, run.iteration, run.samples, run.wall_s, latest, log_path, last_row,
                       run.restarts + sampler.restarts)


def _command_planner_for(config: ImitateConfig, command_planner: Any) -> Any:
    """The planner of h for this iteration: None at iteration 1, required from iteration 2 on."""
    if config.iteration >= 2 and command_planner is None:
        raise ConfigError(f"imitate --iter {config.iteration}: the commands h come from the planner of iteration "
                          f"{config.iteration - 1}'s internal model, and none was given (command_planner)")
    if config.iteration == 1:
        command_planner = None  # iteration 1: h = w^T onehot(t)
    return command_planner


def _resume_state(config: ImitateConfig, latest: Path, resume: bool) -> dict[str, Any] | None:
    """The checkpoint to resume from (checked against `config`), or None for a fresh start."""
    state = ckpt.load_checkpoint(latest) if resume and latest.is_file() else None
    if state is not None:
        _check_resumable(config, latest, state)
    return state


def _evaluator_of(spec: EnvSpec, config: ImitateConfig) -> _Evaluator | None:
    """The periodic policy evaluator, for humanoid runs with eval_every set; else None."""
    return _Evaluator(spec, config) if config.eval_every and spec.kind == "humanoid" else None


def _evaluate_if_due(evaluator: _Evaluator | None, learner: PPOLearner, config: ImitateConfig, run: _Run,
                     row: dict[str, Any]) -> None:
    """Add the evaluation's columns to `row` every eval_every iterations."""
    if evaluator is not None and run.iteration % config.eval_every == 0:
        row.update(evaluator(learner))


def _interrupted(config: ImitateConfig, ran: int, stop_after_iterations: int | None, call_t0: float) -> bool:
    """Whether this call stops early: after stop_after_iterations iterations, or past max_wall_s since `call_t0`."""
    stop = stop_after_iterations is not None and ran >= stop_after_iterations
    return stop or (config.max_wall_s is not None and time.monotonic() - call_t0 >= config.max_wall_s)


def _report_progress(progress: Callable[..., None] | None, config: ImitateConfig, run: _Run, row: dict[str, Any],
                     n_tasks: int) -> None:
    """Pass the iteration's samples, throughput, reward and per-task returns to the progress callback, if any."""
    if progress is not None:
        progress(run.samples, config.total_samples, "imitate", iteration=run.iteration,
                 samples_per_s=row["samples_per_s"], reward_per_step=row["reward_per_step"],
                 **{f"return_t{t}": row[f"return_t{t}"] for t in range(n_tasks)})


def _close(sampler: Any, evaluator: _Evaluator | None) -> None:
    """Close the sampler, then the evaluator."""
    sampler.close()
    if evaluator is not None:
        evaluator.close()
