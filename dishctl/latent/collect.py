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

Workers (`_EpisodePool`): an exception inside an episode (a bad policy name, a corrupt checkpoint)
is raised in the parent once, never retried: a restart cannot fix it. A worker that dies (killed,
out of memory, a crash in C) or stays silent past the job timeout is replaced and its episode
retried once on the fresh worker, the same episode from the same seed; an episode that loses its
worker twice stops the collection with one line. Nothing waits without a bound.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import signal
import time
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from dishctl.errors import ConfigError, DataError, DishError
from dishctl.latent.commands import nearest_task, sample_schedule
from dishctl.latent.config import CollectConfig
from dishctl.latent.rollouts import EpisodeData, RolloutWriter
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
_W: dict[str, Any] = {}


def _worker_init(env_config: dict, policy: PolicySpec) -> None:
    import torch

    from dishctl.sim.env import HumanoidImitationEnv

    torch.set_num_threads(1)  # one core per worker: parallelism comes from the processes
    try:
        _W["env"] = HumanoidImitationEnv(env_config)
        _W["policy"] = build_policy(policy)
    except Exception as exc:  # noqa: BLE001
        # A Pool restarts a worker whose initializer raises, forever; an error no restart can fix
        # (a bad policy name, a corrupt checkpoint) is kept and raised by the first job instead,
        # which hands it to the parent once.
        _W["init_error"] = exc if isinstance(exc, DishError) else DataError(
            f"collect worker: cannot build the env or the policy {policy.ref!r}: {type(exc).__name__}: {exc}")
    _W["task_h"] = env_config.get("task_h")


def _worker_job(job: tuple[int, int, np.ndarray, int]) -> tuple[int, EpisodeData]:
    if "init_error" in _W:
        raise _W["init_error"]
    i, seed, h, schedule = job
    return i, run_episode(_W["env"], _W["policy"], h, seed, _W["task_h"], schedule)


def _worker_main(conn: Any, env_config: dict, policy: PolicySpec) -> None:
    """Loop of one pool worker: say ('ready',) once built, then receive a job (None: stop) and send
    ('ok', (i, episode)) or ('error', i, exception, traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it ends its workers
    _worker_init(env_config, policy)
    conn.send(("ready",))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break
        if job is None:
            break
        try:
            msg: tuple = ("ok", _worker_job(job))
        except Exception as exc:  # noqa: BLE001  (raised by the parent, once)
            msg = ("error", job[0], exc, traceback.format_exc())
        try:
            conn.send(msg)
        except Exception as exc:  # noqa: BLE001  (an exception that does not pickle: send its text)
            conn.send(("error", job[0], DataError(f"collect worker: {type(exc).__name__}: {exc}"), ""))
    if _W.get("env") is not None:
        _W["env"].close()


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class _EpisodePool:
    """`n` spawned worker processes running `_worker_job`; `run(jobs)` yields (i, episode) in index
    order. See the module docstring for what happens when a worker raises, dies or hangs."""

    START_TIMEOUT_S = 300.0  # importing torch and building the env on a loaded machine: at least this

    def __init__(self, n: int, env_config: dict, policy: PolicySpec, timeout_s: float):
        self.ctx = mp.get_context("spawn")
        self.env_config, self.policy, self.timeout_s = env_config, policy, timeout_s
        self.restarts = 0
        self.workers: list[dict[str, Any]] = [self._start() for _ in range(n)]

    def _start(self) -> dict[str, Any]:
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(target=_worker_main, args=(child, self.env_config, self.policy), daemon=True,
                             name="dishctl-collect")
        p.start()
        child.close()
        return {"proc": p, "conn": parent, "job": None, "since": 0.0, "ready": False}

    def _kill(self, w: dict[str, Any]) -> None:
        if w["proc"].is_alive():
            w["proc"].kill()
        w["proc"].join(5)
        w["conn"].close()

    def run(self, jobs: Iterable[tuple[int, int, np.ndarray, int]]) -> Iterator[tuple[int, EpisodeData]]:
        """(i, episode) for every job, in index order, as the workers finish them."""
        todo = iter(jobs)
        retry: deque[tuple[int, int, np.ndarray, int]] = deque()
        lost: dict[int, str] = {}  # episode -> how its first worker died
        ready: dict[int, EpisodeData] = {}
        next_i, exhausted = 0, False
        window = 2 * len(self.workers)  # episodes held out of order at most
        while True:
            exhausted = self._assign_idle(todo, retry, exhausted, next_i + window)
            busy = [w for w in self.workers if w["job"] is not None]
            if not busy:
                return
            wait([x for w in busy for x in (w["conn"], w["proc"].sentinel)], timeout=1.0)
            for w in busy:
                self._receive(w, ready, lost, retry)
            while next_i in ready:
                yield next_i, ready.pop(next_i)
                next_i += 1

    def _assign_idle(self, todo: Iterator[tuple[int, int, np.ndarray, int]], retry: deque, exhausted: bool,
                     limit: int) -> bool:
        """Give every idle worker a job (see `_assign`); whether `todo` is now exhausted."""
        for w in self.workers:
            if w["job"] is None:
                exhausted = self._assign(w, todo, retry, exhausted, limit)
        return exhausted

    def _assign(self, w: dict[str, Any], todo: Iterator[tuple[int, int, np.ndarray, int]], retry: deque,
                exhausted: bool, limit: int) -> bool:
        """Send an idle worker the next job below episode `limit` (a retry first); whether `todo` is now exhausted."""
        if not w["proc"].is_alive():  # died between episodes: nothing lost, a fresh one takes its place
            self._kill(w)
            self.restarts += 1
            w.update(self._start())
        job = retry.popleft() if retry else None
        if job is None and not exhausted:
            job = next(todo, None)
            exhausted = job is None
        if job is None or job[0] >= limit:
            if job is not None:
                retry.appendleft(job)
            return exhausted
        w["job"], w["since"] = job, time.monotonic()
        try:
            w["conn"].send(job)
        except OSError:
            pass  # it died just now: found below, and the episode retried
        return exhausted

    def _receive(self, w: dict[str, Any], ready: dict[int, EpisodeData], lost: dict[int, str], retry: deque) -> None:
        """Act on a busy worker's message: started, an episode done (into `ready`), or its exception (raised);
        without one, replace the worker if it died or timed out."""
        msg = self._poll(w)
        if msg is not None and msg[0] == "ready":
            w["since"], w["ready"] = time.monotonic(), True  # its episode's time starts now
        elif msg is not None and msg[0] == "ok":
            i, ep = msg[1]
            ready[i] = ep
            w["job"] = None
        elif msg is not None:  # deterministic: the same would happen on any worker
            raise self._worker_error(w, msg)
        else:
            self._replace_if_lost(w, lost, retry)

    @staticmethod
    def _poll(w: dict[str, Any]) -> tuple | None:
        """The worker's next message, or None if it has none (or its pipe is closed)."""
        try:
            return w["conn"].recv() if w["conn"].poll() else None
        except (EOFError, OSError):
            return None

    @staticmethod
    def _worker_error(w: dict[str, Any], msg: tuple) -> BaseException:
        """The exception a worker sent, noted with the worker's pid and traceback."""
        exc = msg[2]
        if msg[3] and hasattr(exc, "add_note"):
            exc.add_note(f"in collect worker pid {w['proc'].pid}:\n{msg[3]}")
        return exc

    def _replace_if_lost(self, w: dict[str, Any], lost: dict[int, str], retry: deque) -> None:
        """Replace a silent busy worker that died or ran past its time limit (longer before it is ready)."""
        limit = self.timeout_s if w["ready"] else max(self.timeout_s, self.START_TIMEOUT_S)
        if not w["proc"].is_alive():
            self._replace(w, _exit_reason(w["proc"].exitcode), lost, retry)
        elif time.monotonic() - w["since"] > limit:
            self._replace(w, f"no answer within {limit:.0f} s" if w["ready"] else
                          f"not started within {limit:.0f} s", lost, retry)

    def _replace(self, w: dict[str, Any], why: str, lost: dict[int, str], retry: deque) -> None:
        job = w["job"]
        i = job[0]
        self._kill(w)
        if i in lost:
            raise DataError(f"collect-rollouts: episode {i} (seed {job[1]}) lost its worker twice ({lost[i]}, then "
                            f"{why}); stopped, nothing was written (--verbose shows the workers' own output)")
        lost[i] = why
        self.restarts += 1
        retry.appendleft(job)
        w.update(self._start(), job=None)

    def close(self) -> None:
        for w in self.workers:
            try:
                if w["proc"].is_alive() and w["job"] is None:
                    w["conn"].send(None)
            except (OSError, ValueError):
                pass
        for w in self.workers:
            if w["job"] is None:
                w["proc"].join(5)
            self._kill(w)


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
    with writer:
        if cfg.workers == 1:
            _worker_init(env_dict, policy)
            results: Iterator[tuple[int, EpisodeData]] = (_worker_job(j) for j in jobs)
            pool = None
        else:
            pool = _EpisodePool(cfg.workers, env_dict, policy, timeout_s)
            results = pool.run(jobs)  # in index order
        try:
            for done, (i, ep) in enumerate(results, start=1):
                if not (np.isfinite(ep.x).all() and np.isfinite(ep.a).all()):
                    raise DataError(f"episode {i}: the policy or simulation produced NaN/inf")
                writer.append(ep)
                steps += len(ep)
                falls += int(ep.fell)
                if progress is not None:
                    restarts = {"restarts": pool.restarts} if pool is not None and pool.restarts else {}
                    progress(done, cfg.episodes, "collect-rollouts", falls=falls,
                             steps_per_s=steps / max(time.perf_counter() - t0, 1e-9), **restarts)
        finally:
            if pool is not None:
                pool.close()
            else:
                if _W.get("env") is not None:
                    _W["env"].close()
                _W.clear()
    return {**writer.summary, "steps_per_s": steps / max(time.perf_counter() - t0, 1e-9),
            "wall_s": time.perf_counter() - t0, "worker_restarts": pool.restarts if pool is not None else 0}
