"""`dishctl play`: run a policy on the physics humanoid and report what each episode achieved.

Reads: a DeepMimic checkpoint ('deepmimic:<name>', converted on the fly), an imitate artifact id
(its latest.pt), or a policy function handed in by a caller. Writes nothing but an optional mp4.

Per episode (random start phase from --seed): seconds survived, whether it fell, mean imitation
reward per control step, distance walked (net root displacement, m), mean yaw rate (rad/s, left +).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from dishctl.config import RunConfig
from dishctl.errors import ConfigError
from dishctl.registry import DEEPMIMIC_PREFIX, TASKS, is_deepmimic, parse_policy, task_index
from dishctl.rl import playback
from dishctl.sim.config import EnvConfig
from dishctl.store import ArtifactStore
from stages._common import ProgressFn, no_progress
from stages._inputs import CHECKPOINT_FILE


def _task_index(task: str | int, n_tasks: int) -> int:
    if isinstance(task, str) and task.lower() in TASKS:
        t = task_index(task.lower())
    else:
        try:
            t = int(task)
        except (TypeError, ValueError):
            raise ConfigError(f"--task {task!r}: expected {TASKS.choices()} or a task index") from None
    if not 0 <= t < n_tasks:
        raise ConfigError(f"--task {task!r}: the env config has {n_tasks} task clips (0..{n_tasks - 1})")
    return t


def _default_clip(policy_spec: Any) -> str | None:
    """A DeepMimic policy imitates the clip it is named after (deepmimic:humanoid3d_walk)."""
    if is_deepmimic(policy_spec):
        return policy_spec[len(DEEPMIMIC_PREFIX):] + ".txt"
    return None


def _resolve_policy(policy_spec: Any, store: ArtifactStore | None) -> playback.PolicyFn:
    """A callable, or a reference of any `POLICY_SOURCES` kind (an artifact id needs `store`)."""
    if callable(policy_spec):
        return policy_spec
    ref = parse_policy(str(policy_spec))
    if ref.source != "artifact":
        return playback.load_policy(ref.ref)
    if store is None:
        raise ConfigError(f"--policy {policy_spec!r}: not 'deepmimic:<name>' and no artifact store to look it up in")
    art = store.get(policy_spec, stage="imitate")
    return playback.load_policy(str(art.file(CHECKPOINT_FILE)))


def play_env_config(
    env_config: EnvConfig | None, clip: str | None, seconds: float, n_h: int | None = None
) -> tuple[EnvConfig, bool]:
    """The env config for playing: `clip` (if given) as the only task (h = 0), and episodes long
    enough for `seconds`. Returns (config, single_clip)."""
    cfg = env_config if env_config is not None else EnvConfig()
    update: dict[str, Any] = {"episode_seconds": max(float(cfg.episode_seconds), float(seconds))}
    if clip is not None:
        n_h = n_h or cfg.n_h
        update.update(clips=[clip if clip.endswith(".txt") else f"{clip}.txt"], task_h=[[0.0] * n_h])
    return EnvConfig.model_validate({**cfg.model_dump(), **update}), clip is not None


def run_play(
    policy_spec: str | Callable,
    clip: str | None = None,
    task: str | int | None = None,
    command: float | list[float] | None = None,
    episodes: int = 10,
    seconds: float = 20.0,
    seed: int = 0,
    video_path: str | Path | None = None,
    env_config: EnvConfig | None = None,
    store: ArtifactStore | None = None,
    progress: ProgressFn = no_progress,
) -> list[dict[str, Any]]:
    """Run `episodes` episodes of at most `seconds` and return one dict per episode.

    policy_spec: 'deepmimic:<name>', an imitate artifact id (needs `store`), a checkpoint path, or a
    callable (s (197,), h (n_h,)) -> a (36,). clip: imitate this clip alone (default for DeepMimic
    policies: the clip they are named after); otherwise task picks one of env_config's clips (left /
    straight / right), default straight. command: h (default: the task's w^T t). video_path: mp4 of
    the first episode."""
    if episodes < 1 or seconds <= 0:
        raise ConfigError(f"play: episodes ({episodes}) must be >= 1 and seconds ({seconds}) > 0")
    if clip is None and task is None:
        clip = _default_clip(policy_spec)
    cfg, single = play_env_config(env_config, clip, seconds)
    t = 0 if single else _task_index(task if task is not None else "straight", cfg.n_tasks)
    if single and task is not None:
        raise ConfigError("play: give either --clip or --task, not both")
    h = None if command is None else np.asarray(command, dtype=np.float64).reshape(-1)
    if h is not None and h.shape != (cfg.n_h,):
        raise ConfigError(f"--command: h must have {cfg.n_h} value(s), got {h.size}")
    policy = _resolve_policy(policy_spec, store)

    from dishctl.sim.env import HumanoidImitationEnv

    with playback.c_stdout_to_stderr():  # keeps `--json` output clean of pybullet's URDF warnings
        env = HumanoidImitationEnv(cfg, render_mode="rgb_array" if video_path is not None else None)
    frames: list[np.ndarray] = []
    rows = []
    try:
        for i, phase in enumerate(playback.episode_phases(seed, episodes)):
            on_step = (lambda e: frames.append(e.render())) if (video_path is not None and i == 0) else None
            row = playback.run_episode(env, policy, seconds, seed=seed * 100_003 + i, task=t, h=h, phase=float(phase),
                                       on_step=on_step)
            rows.append({"episode": i, **row})
            progress(i + 1, episodes, "play", seconds=row["seconds"], reward=row["mean_reward"])
    finally:
        env.close()
    if video_path is not None:
        playback.write_video(frames, video_path, fps=cfg.control_hz)
    return rows


def run(cfg: RunConfig, store: ArtifactStore | None = None, *, policy: str = "deepmimic:humanoid3d_walk",
        clip: str | None = None, task: str | None = None, command: float | None = None, episodes: int = 10,
        seconds: float = 20.0, seed: int = 0, video: str | Path | None = None,
        progress: ProgressFn = no_progress) -> list[dict[str, Any]]:
    """The CLI entry: `run_play` with the run config's env section and artifact store."""
    if store is None and not is_deepmimic(policy):
        store = ArtifactStore(cfg.artifact_root)
    return run_play(policy, clip=clip, task=task, command=command, episodes=episodes, seconds=seconds, seed=seed,
                    video_path=video, env_config=cfg.env, store=store, progress=progress)
