"""`collect-rollouts`: run a low-level policy pi(a | s, h) under random commands in the humanoid env,
across worker processes, streaming every episode into one rollout HDF5 file (`rollouts.py`).

The policy travels to the workers as a picklable `PolicySpec` and is built there:

* `PolicySpec("checkpoint", "<imitate checkpoint file or folder>")`: the learned actor of an
  imitate artifact, via `dishctl.rl.checkpoint.load_policy` (deterministic mean action);
* `PolicySpec("deepmimic", "deepmimic:humanoid3d_walk")`: a converted DeepMimic policy (ignores h);
* `PolicySpec("factory", "package.module:function", kwargs)`: any callable the function returns.

A policy is any callable `policy(s (197,), h (n_h,)) -> a (36,)`.

Episode i gets its own seed from (seed, i), so a collection is reproducible whatever the number of
workers; episodes are written in index order. Memory holds at most a few episodes per worker.

Workers (`dishctl.pool.SeededPool`): an exception inside an episode (a bad policy name, a corrupt
checkpoint) is raised in the parent once, never retried: a restart cannot fix it. A worker that dies
(killed, out of memory, a crash in C) or stays silent past the job timeout is replaced and its
episode retried once on the fresh worker, the same episode from the same seed; an episode that
loses its worker twice stops the collection with one line. Nothing waits without a bound.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dishctl.errors import ConfigError, DataError, DishError
from dishctl.latent.commands import nearest_task, sample_schedule
from dishctl.latent.config import CollectConfig
from dishctl.latent.rollouts import EpisodeData, RolloutWriter
from dishctl.pool import SeededPool
from dishctl.registry import DEEPMIMIC_PREFIX, POLICY_SOURCES, is_deepmimic

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PolicySpec:
    """How a worker builds the policy (see the module docstring)."""

    kind: str  # 'checkpoint' | 'deepmimic' | 'factory'
    ref: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_policy(spec: PolicySpec) -> PolicyFn:
    """The callable policy of a spec (called inside each worker)."""
    if spec.kind == "checkpoint":
        return POLICY_SOURCES.load("checkpoint")(spec.ref)
    if spec.kind == "deepmimic":
        ref = spec.ref if is_deepmimic(spec.ref) else DEEPMIMIC_PREFIX + spec.ref
        return POLICY_SOURCES.load("deepmimic")(ref)
    if spec.kind == "factory":
        mod, _, fn = spec.ref.partition(":")
        if not mod or not fn:
            raise ConfigError(f"policy factory {spec.ref!r}: expected 'package.module:function'")
        try:
            factory = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"policy factory {spec.ref!r}: {exc}") from None
        pol = factory(**spec.kwargs)
        if not callable(pol):
            raise ConfigError(f"policy factory {spec.ref!r} returned a non-callable {type(pol).__name__}")
        return pol
    raise ConfigError(f"policy spec kind {spec.kind!r}: expected 'checkpoint', 'deepmimic' or 'factory'")


def episode_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(i)]).generate_state(1)[0])


def run_episode(env: Any, policy: PolicyFn, h: np.ndarray, seed: int, task_h: list[list[float]] | None = None,
                schedule: int = 0) -> EpisodeData:
    """One rollout under the command sequence h (T, n_h): reset at the clip of the task nearest to
    h[0], then per control step set h[k], observe, act, step; stops at a fall or after T steps."""
    reset_task = int(nearest_task(h[0], task_h))
    obs, info = env.reset(seed=seed, options={"task": reset_task, "h": h[0]})
    T = h.shape[0]
    rows: dict[str, list] = {k: [] for k in ("s", "x", "a", "h", "pose")}
    fell = False
    for k in range(T):
        env.set_command(h[k])
        a = np.asarray(policy(obs, h[k]), dtype=np.float64).reshape(-1)
        rows["s"].append(np.asarray(obs, dtype=np.float32))
        rows["x"].append(np.asarray(info["features"], dtype=np.float32))
        rows["pose"].append(np.asarray(info["planar_pose"], dtype=np.float32))
        rows["a"].append(a.astype(np.float32))
        rows["h"].append(np.asarray(h[k], dtype=np.float32))
        obs, _, terminated, truncated, info = env.step(a)
        if terminated:
            fell = bool(info.get("fell", True))
            break
        if truncated:
            break
    arr = {k: np.stack(v) for k, v in rows.items()}
    return EpisodeData(s=arr["s"], x=arr["x"], a=arr["a"], h=arr["h"], task=nearest_task(arr["h"], task_h),
                       pose=arr["pose"], fell=fell, reset_task=reset_task, seed=seed, schedule=schedule)


# ------------------------------------------------------------------ worker side
class _CollectWorker:
    """What one worker (or the calling process, with one worker) builds once: the env and the policy."""

    def __init__(self, env_config: dict, policy: PolicySpec):
        import torch

        from dishctl.sim.env import HumanoidImitationEnv

        torch.set_num_threads(1)  # one core per worker: parallelism comes from the processes
        self.env: Any = None
        try:
            self.env = HumanoidImitationEnv(env_config)
            self.policy = build_policy(policy)
        except Exception as exc:  # noqa: BLE001  (raised by the first episode, in the parent, once)
            self.close()
            if isinstance(exc, DishError):
                raise
            raise DataError(f"collect worker: cannot build the env or the policy {policy.ref!r}: "
                            f"{type(exc).__name__}: {exc}") from exc
        self.task_h = env_config.get("task_h")

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


def _collect_job(w: _CollectWorker, job: tuple[int, int, np.ndarray, int]) -> EpisodeData:
    _, seed, h, schedule = job
    return run_episode(w.env, w.policy, h, seed, w.task_h, schedule)


def _jobs(cfg: CollectConfig, seed: int, control_dt: float, n_h: int):
    n_steps = int(round(cfg.episode_seconds / control_dt))
    for i in range(cfg.episodes):
        s = episode_seed(seed, i)
        h, kind = sample_schedule(n_steps, control_dt, cfg.commands, np.random.default_rng(s), n_h)
        yield i, s, h, (0 if kind == "piecewise" else 1)


def collect(path: str | Path, cfg: CollectConfig, policy: PolicySpec, env_config: Any = None,
            seed: int | None = None, progress: Callable[..., None] | None = None,
            job_timeout_s: float | None = None) -> dict[str, Any]:
    """Collect cfg.episodes rollouts into `path`; returns the file's summary (episodes, steps,
    windows, falls, steps/s, worker restarts). `env_config` is an EnvConfig (or dict); its episode
    length and feature set are taken from `cfg`. `job_timeout_s`: how long a worker may take to start,
    or to run one episode, before it counts as hung (default: 600 s, or 30 s per simulated second
    if longer)."""
    from dishctl.sim import features as feats
    from dishctl.sim.config import EnvConfig

    seed = cfg.seed if seed is None else int(seed)
    base = env_config.model_dump(mode="json") if hasattr(env_config, "model_dump") else dict(env_config or {})
    env_cfg = EnvConfig(**{**base, "episode_seconds": cfg.episode_seconds, "features": cfg.feature_set})
    env_dict = env_cfg.model_dump(mode="json")
    control_dt = 1.0 / env_cfg.control_hz
    n_x = feats.n_features(cfg.feature_set)
    feats.check_step_window(cfg.feature_set, env_cfg.root_motion_steps, cfg.model_dt, env_cfg.control_hz,
                            f"feature set {cfg.feature_set!r}")
    fall_margin = 0
    writer = RolloutWriter(
        path, feature_set=cfg.feature_set, n_s=197, n_x=n_x, n_a=36, n_h=env_cfg.n_h,
        root_motion_index=feats.root_motion_index(cfg.feature_set), root_motion_sign=feats.root_motion_sign(cfg.feature_set),
        control_dt=control_dt, model_dt=cfg.model_dt, K=cfg.K, window_hop=cfg.window_hop, fall_margin_steps=fall_margin,
        collection_config={**cfg.model_dump(mode="json"), "seed": seed}, policy=policy.to_dict(), env_config=env_dict,
        compression=cfg.compression, chunk_rows=cfg.chunk_rows,
    )
    t0 = time.perf_counter()
    steps = falls = 0
    jobs = _jobs(cfg, seed, control_dt, env_cfg.n_h)
    timeout_s = job_timeout_s if job_timeout_s is not None else max(600.0, 30.0 * cfg.episode_seconds)
    with writer, SeededPool(cfg.workers, _CollectWorker, (env_dict, policy), _collect_job, timeout_s=timeout_s,
                            label="collect-rollouts") as pool:
        for done, (i, ep) in enumerate(pool.run(jobs), start=1):  # in index order
            if not (np.isfinite(ep.x).all() and np.isfinite(ep.a).all()):
                raise DataError(f"episode {i}: the policy or simulation produced NaN/inf")
            writer.append(ep)
            steps += len(ep)
            falls += int(ep.fell)
            if progress is not None:
                restarts = {"restarts": pool.restarts} if pool.restarts else {}
                progress(done, cfg.episodes, "collect-rollouts", falls=falls,
                         steps_per_s=steps / max(time.perf_counter() - t0, 1e-9), **restarts)
    return {**writer.summary, "steps_per_s": steps / max(time.perf_counter() - t0, 1e-9),
            "wall_s": time.perf_counter() - t0, "worker_restarts": pool.restarts}
