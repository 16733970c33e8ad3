"""Sampling backends behind one interface: inline, local worker processes, Ray actors.

Every backend drives the same `RolloutWorker`: it holds `n_envs` environments, a numpy copy of
the actor and state normaliser (broadcast before each `sample`), and returns a whole trajectory
segment of `n_steps` steps per environment. Policy inference runs in the worker, batched over its
environments, with numpy single-threaded (no torch in the hot loop).

Commands inside an episode: with `switch_every_s = (a, b)` the worker switches each environment
to another task (uniformly among the others) every U(a, b) seconds (`env.switch_task`: same
phase, reference re-placed on the character) and h follows, h = w^T onehot(t); the draws come
from the worker's generator, so they are reproducible like everything else.

Commands from a planner (DISH iteration l >= 2): with a `commander` (a
`dishctl.planning.commander.CommandPlannerSpec`) each worker builds one receding-horizon planner
on the iteration l-1 internal model; h of each env is planned at every reset and task switch and
replanned at the configured rate to follow the task's reference root path (the reward stays the
imitation reward). The planner's randomness is reseeded with the worker's, so resumed runs still
reproduce the curve; `Segment.plan_time_s` says how much of the segment's time went to planning.

Exploration is DeepMimic's: per step, with probability `rate`, a_norm = mu + noise * eps with
eps ~ N(0, I); otherwise a_norm = mu (and the step is excluded from the actor's gradient).

Reproducibility: a worker's randomness (task draws, env reset seeds, exploration) comes from a
generator seeded by (run seed, reseed key, worker index, restart count). The learner calls
`reseed(key)` at every checkpoint boundary, which also restarts all episodes, so the sampler's
state at a checkpoint is a function of the seed alone and `--resume` reproduces the curve exactly.

A worker that dies (or stays silent past `worker_timeout_s`) is replaced by a fresh one (restart
count + 1, its episodes restarted) which re-samples the whole segment: nothing of the dead worker's
partial batch is used.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from typing import Any, Sequence, cast

import numpy as np

from dishctl.errors import DishError
from dishctl.rl.envs import EnvSpec, make_env

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


class WorkerFailure(DishError):
    """A sampling worker raised (raised once, never retried: a restart cannot fix a config or
    artifact error) or workers kept dying; the message says which and why in one line, `detail`
    holds the worker's traceback."""

    def __init__(self, message: str, detail: str | None = None):
        super().__init__(message)
        self.detail = detail


def _one_line(exc: BaseException) -> str:
    """A worker's exception as one line: a DishError's own message, else 'Type: first line'."""
    text = (str(exc).strip().splitlines() or [""])[0][:300]
    return text if isinstance(exc, DishError) else f"{type(exc).__name__}: {text}"


@dataclass
class Steps:
    """n_steps steps of E environments (arrays shaped (E, T, ...)).

    s (E,T,n_s) raw states; h (E,T,n_h) commands; task (E,T); a_norm (E,T,n_a) normalised actions;
    logp (E,T) log-density of a_norm under the sampling policy (exploratory steps only);
    exp (E,T) exploratory flags; r (E,T) rewards; terminated (E,T) fell; truncated (E,T) time limit;
    trunc_idx (M,2) (e,t) of truncated steps and trunc_s (M,n_s) their final states (bootstrap);
    s_last (E,n_s) the states after the segment's last step (bootstrap when it is not an end)."""

    s: np.ndarray
    h: np.ndarray
    task: np.ndarray
    a_norm: np.ndarray
    logp: np.ndarray
    exp: np.ndarray
    r: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    trunc_idx: np.ndarray
    trunc_s: np.ndarray
    s_last: np.ndarray


@dataclass
class Segment(Steps):
    """The `Steps` of one worker's E environments, plus the episodes they finished
    ({'task','h','return','length','fell'}) and the worker's index."""

    episodes: list[dict]
    worker: int
    restart: int
    env_time_s: float
    policy_time_s: float
    wall_s: float = 0.0
    plan_time_s: float = 0.0
    n_plans: int = 0


def numpy_mlp_forward(params: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray,
                      out: list[np.ndarray] | None = None) -> np.ndarray:
    """ReLU MLP from numpy (W (out, in), b) pairs: x (B, in) -> (B, out), float32 (the worker's actor).

    out: one float32 buffer (B, out_i) per layer to compute into (the worker's per-step calls then
    allocate nothing); the result is the last buffer, bit-for-bit what the allocating path gives."""
    y = x
    for i, (W, b) in enumerate(params):
        if out is None:
            y = y @ W.T + b
        else:
            y = np.matmul(y, W.T, out=out[i])
            y += b
        if i < len(params) - 1:
            np.maximum(y, 0.0, out=y)
    return y


def gaussian_logp(eps_scaled: Any, std: float) -> Any:
    """log N(x; mu, std^2 I) for x - mu = eps_scaled (a numpy array or a torch tensor), summed over
    the last axis (DeepMimic): what the sampler records and what the PPO ratio recomputes."""
    k = eps_scaled.shape[-1]
    return -0.5 / std**2 * (eps_scaled**2).sum(-1) - 0.5 * k * math.log(2 * math.pi) - k * math.log(std)


class RolloutWorker:
    """Environments plus a numpy policy copy; `sample(params, n_steps) -> Segment`."""

    def __init__(self, env_spec: EnvSpec, n_envs: int, worker_index: int, seed: int,
                 command_weights: list[float], tasks: list[int], restart: int = 0,
                 switch_every_s: tuple[float, float] | None = None, commander: Any = None,
                 task_weights: list[float] | None = None):
        self.env_spec = env_spec
        self.switch_every_s = None if switch_every_s is None else (float(switch_every_s[0]), float(switch_every_s[1]))
        self.n_envs = n_envs
        self.worker_index = worker_index
        self.seed = seed
        self.w = np.asarray(command_weights, dtype=np.float64)
        self.tasks = list(tasks)
        self.task_weights = None if task_weights is None else np.asarray(task_weights, dtype=np.float64)
        self.restart = restart
        self.envs = [make_env(env_spec) for _ in range(n_envs)]
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0, worker_index, restart]))
        self.obs = np.zeros((n_envs, 0))  # (E, n_s) float64 current states; sized at the first reset
        self.info: list[dict] = [{} for _ in range(n_envs)]  # the last info of each env (the planner reads it)
        self.commander = None
        if commander is not None:
            from dishctl.planning.commander import TaskPathCommander

            self.commander = TaskPathCommander(commander, n_envs, float(self.envs[0].dt))
        self.task = np.zeros(n_envs, dtype=np.int64)
        self.h = np.zeros((n_envs, 1))
        self.ep_return = np.zeros(n_envs)
        self.ep_len = np.zeros(n_envs, dtype=np.int64)
        self.next_switch = np.full(n_envs, np.iinfo(np.int64).max, dtype=np.int64)  # ep_len of the next switch
        self.switches = 0
        self.reseed_key: int | None = None
        self._used = False  # envs stepped or reset since they were built

    def ping(self) -> int:
        return os.getpid()

    def reseed(self, key: int) -> None:
        """New generator from (seed, key, worker, restart) and fresh episodes in freshly built envs.

        The envs are rebuilt, not just reset: a physics engine keeps state across resets (Bullet's
        contact cache warm-starts its solver), so only a new env makes the episodes after a
        checkpoint a function of the seed alone."""
        self.reseed_key = key
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, key + 1, self.worker_index, self.restart]))
        if self.commander is not None:
            self.commander.reseed(int(self.rng.integers(2**62)))
        if self._used:
            for env in self.envs:
                env.close()
            self.envs = [make_env(self.env_spec) for _ in range(self.n_envs)]
        self._used = True
        for e in range(self.n_envs):
            self._reset_env(e)

    def _reset_env(self, e: int) -> None:
        t = self._draw_task(self.tasks, self.task_weights)
        h = np.array([self.w[t]])  # iteration 1: h = w^T onehot(t)
        obs, info = self.envs[e].reset(seed=int(self.rng.integers(2**31 - 1)), options={"task": t, "h": h, "phase": None})
        obs = np.asarray(obs, dtype=np.float64)
        if self.obs.shape[1] != obs.shape[0]:
            self.obs = np.zeros((self.n_envs, obs.shape[0]))
        self.obs[e], self.info[e] = obs, info
        if self.commander is not None:  # iteration >= 2: h planned from the first frame
            h = self.commander.start(e, self.envs[e], info)
            self.envs[e].set_command(h)
        self.task[e], self.h[e] = t, h
        self.ep_return[e], self.ep_len[e] = 0.0, 0
        self._draw_switch(e)

    def _draw_task(self, tasks: list[int], weights: np.ndarray | None) -> int:
        if weights is None:  # uniform: the stream of draws of runs made before task weights existed
            return int(tasks[int(self.rng.integers(len(tasks)))])
        return int(tasks[int(self.rng.choice(len(tasks), p=weights / weights.sum()))])

    def _draw_switch(self, e: int) -> None:
        if self.switch_every_s is None or len(self.tasks) < 2:
            return
        a, b = self.switch_every_s
        steps = max(1, int(round(self.rng.uniform(a, b) / self.envs[e].dt)))
        self.next_switch[e] = self.ep_len[e] + steps

    def _switch(self, e: int) -> None:
        """Another task for env e inside its episode (h = w^T onehot(t'))."""
        keep = [i for i, t in enumerate(self.tasks) if t != int(self.task[e])]
        w = None if self.task_weights is None else self.task_weights[keep]
        if w is not None and w.sum() <= 0:  # the other tasks all weigh 0: any of them
            w = None
        t = self._draw_task([self.tasks[i] for i in keep], w)
        h = np.array([self.w[t]])
        self.envs[e].switch_task(t, h)
        if self.commander is not None:  # plan for the new task's reference at once
            h = self.commander.task_switched(e, self.envs[e], self.info[e], self.h[e])
            self.envs[e].set_command(h)
        self.task[e], self.h[e] = t, h
        self.switches += 1
        self._draw_switch(e)

    def sample(self, params: dict[str, Any], n_steps: int) -> Segment:
        """n_steps steps of every env with the policy `params` (see `PPOLearner.policy_params`).

        The per-step policy work is one batched forward over the E envs into buffers allocated
        once here; the log-densities are computed once for the whole segment at the end. Every
        array and every draw of the generator is what the step-by-step formulas give, in the same
        order (the samples do not depend on these shortcuts)."""
        t_start = time.perf_counter()
        if self.reseed_key is None:
            self.reseed(0)
        E, T = self.n_envs, n_steps
        layers = params["layers"]
        # float32 -> float64 is exact: the same values numpy's own upcast in (S - mean) / std uses
        s_mean = np.asarray(params["s_mean"]).astype(np.float64)
        s_std = np.asarray(params["s_std"]).astype(np.float64)
        a_mean, a_std = params["a_mean"], params["a_std"]
        noise, rate, s_clip = float(params["noise"]), float(params["rate"]), float(params.get("s_clip", np.inf))
        n_s = self.obs.shape[1]
        n_a = a_mean.shape[0]
        n_h = self.h.shape[1]
        s = np.zeros((E, T, n_s), np.float32)
        h = np.zeros((E, T, n_h), np.float32)
        task = np.zeros((E, T), np.int64)
        a_norm = np.zeros((E, T, n_a), np.float32)
        eps_all = np.zeros((E, T, n_a))  # the scaled exploration noise, for the log-densities
        exp = np.zeros((E, T), bool)
        r = np.zeros((E, T), np.float32)
        term = np.zeros((E, T), bool)
        trunc = np.zeros((E, T), bool)
        trunc_idx: list[tuple[int, int]] = []
        trunc_s: list[np.ndarray] = []
        episodes: list[dict] = []
        x_in = np.zeros((E, n_s + n_h), np.float32)  # [norm(s), h], the actor's input
        fwd_out = [np.zeros((E, W.shape[0]), np.float32) for W, _ in layers]
        clip = math.isfinite(s_clip)
        t_env = t_pol = 0.0
        cmd = self.commander
        if cmd is not None:
            cmd.reset_timer()
        for k in range(T):
            tp = time.perf_counter()
            for e_due in np.flatnonzero(self.ep_len >= self.next_switch):
                self._switch(int(e_due))
            S = self.obs  # (E, n_s), rewritten in place by the steps below only after it is stored
            x = (S - s_mean) / s_std
            if clip:
                x = np.clip(x, -s_clip, s_clip)
            x_in[:, :n_s] = x
            x_in[:, n_s:] = self.h
            mu = numpy_mlp_forward(layers, x_in, fwd_out)  # (E, n_a)
            is_exp = self.rng.random(E) < rate
            eps = self.rng.standard_normal((E, n_a)) * noise * is_exp[:, None]
            an = mu + eps  # float64
            s[:, k], h[:, k], task[:, k] = S, self.h, self.task
            a_norm[:, k], exp[:, k], eps_all[:, k] = an, is_exp, eps
            act = an * a_std + a_mean  # raw DeepMimic action (PD targets)
            t_pol += time.perf_counter() - tp
            for e in range(E):
                te = time.perf_counter()
                obs, rew, terminated, truncated, info = self.envs[e].step(act[e])
                t_env += time.perf_counter() - te
                self.ep_return[e] += rew
                self.ep_len[e] += 1
                r[e, k], term[e, k] = rew, terminated
                trunc[e, k] = truncated and not terminated
                if terminated or truncated:
                    if trunc[e, k]:
                        trunc_idx.append((e, k))
                        trunc_s.append(np.asarray(obs, dtype=np.float32))
                    episodes.append({"task": int(self.task[e]), "h": float(self.h[e, 0]),
                                     "return": float(self.ep_return[e]), "length": int(self.ep_len[e]),
                                     "fell": bool(terminated)})
                    self._reset_env(e)
                else:
                    self.obs[e], self.info[e] = obs, info
                    if cmd is not None:
                        h_new = cmd.after_step(e, self.envs[e], info, self.h[e])
                        if h_new is not None:
                            self.envs[e].set_command(h_new)
                            self.h[e] = h_new
        tp = time.perf_counter()
        logp = np.where(exp, gaussian_logp(eps_all, noise), 0.0).astype(np.float32)
        t_pol += time.perf_counter() - tp
        plan_s, n_plans = (cmd.plan_s, cmd.n_plans) if cmd is not None else (0.0, 0)
        return Segment(
            s=s, h=h, task=task, a_norm=a_norm, logp=logp, exp=exp, r=r, terminated=term, truncated=trunc,
            trunc_idx=np.asarray(trunc_idx, dtype=np.int64).reshape(-1, 2),
            trunc_s=np.asarray(trunc_s, dtype=np.float32).reshape(-1, n_s),
            s_last=self.obs.astype(np.float32), episodes=episodes,
            worker=self.worker_index, restart=self.restart, env_time_s=t_env, policy_time_s=t_pol,
            wall_s=time.perf_counter() - t_start, plan_time_s=plan_s, n_plans=n_plans,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass
class WorkerArgs:
    env_spec: EnvSpec
    n_envs: int
    worker_index: int
    seed: int
    command_weights: list[float]
    tasks: list[int]
    restart: int = 0
    switch_every_s: tuple[float, float] | None = None
    commander: Any = None  # dishctl.planning.commander.CommandPlannerSpec: h from the l-1 planner
    task_weights: list[float] | None = None


class Sampler:
    """The interface: `reseed(key)`, `sample(params, n_steps) -> list[Segment]` (ordered by worker),
    `close()`; `n_envs_total`, `restarts` (workers replaced so far)."""

    n_envs_total: int = 0
    restarts: int = 0

    def reseed(self, key: int) -> None:
        raise NotImplementedError

    def sample(self, params: dict[str, Any], n_steps: int) -> list[Segment]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> "Sampler":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class InlineSampler(Sampler):
    """Workers stepped one after another in the learner's own process (tests, debugging)."""

    def __init__(self, args: list[WorkerArgs]):
        self.workers = [RolloutWorker(**vars(a)) for a in args]
        self.n_envs_total = sum(a.n_envs for a in args)

    def reseed(self, key: int) -> None:
        for w in self.workers:
            w.reseed(key)

    def sample(self, params: dict[str, Any], n_steps: int) -> list[Segment]:
        return [w.sample(params, n_steps) for w in self.workers]

    def close(self) -> None:
        for w in self.workers:
            w.close()


def _worker_main(conn, args: WorkerArgs) -> None:
    """Command loop of a local worker process: ('reseed', key) | ('sample', params, n) | ('close',)."""
    import sys
    import traceback

    if "torch" in sys.modules:  # only if some env code imported it: keep it to one thread
        sys.modules["torch"].set_num_threads(1)
    try:
        worker = RolloutWorker(**vars(args))
    except Exception as exc:  # noqa: BLE001  (deterministic: the parent raises it once, no restart)
        conn.send(("fatal", _one_line(exc), traceback.format_exc()))
        conn.close()
        return
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, KeyboardInterrupt):
            break
        cmd = msg[0]
        if cmd == "close":
            break
        try:
            if cmd == "reseed":
                worker.reseed(msg[1])
                conn.send(("ok", None))
            elif cmd == "sample":
                conn.send(("segment", worker.sample(msg[1], msg[2])))
            else:
                conn.send(("error", f"unknown command {cmd!r}", ""))
        except Exception as exc:  # noqa: BLE001  (reported to the learner, which raises it once)
            conn.send(("error", _one_line(exc), traceback.format_exc()))
    worker.close()
    conn.close()


class _Dead(Exception):
    pass


class LocalSampler(Sampler):
    """One OS process per worker (spawned, single-threaded numpy/torch), talking over pipes."""

    def __init__(self, args: list[WorkerArgs], timeout_s: float = 600.0, max_restarts: int = 20,
                 start_timeout_s: float = 300.0):
        self.args = list(args)
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.max_restarts = max_restarts
        self.ctx = mp.get_context("spawn")
        self.procs: list[Any] = [None] * len(args)
        self.conns: list[Any] = [None] * len(args)
        self.pids: list[int] = [0] * len(args)
        self.n_envs_total = sum(a.n_envs for a in args)
        self.reseed_key = 0
        self.failures: list[str] = []
        for i in range(len(args)):
            self._start(i)
        for i in range(len(args)):
            self._await_ready(i)

    def _start(self, i: int) -> None:
        parent, child = self.ctx.Pipe()
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update({k: "1" for k in _THREAD_VARS})  # inherited by the spawned child only
        try:
            p = self.ctx.Process(target=_worker_main, args=(child, self.args[i]), daemon=True,
                                 name=f"dishctl-rollout-{i}")
            p.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        self.procs[i], self.conns[i] = p, parent

    def _await_ready(self, i: int) -> None:
        try:
            msg = self._recv(i, self.start_timeout_s)
        except _Dead as exc:
            raise WorkerFailure(f"sampler worker {i}: died while starting ({exc})") from None
        if msg[0] == "fatal":  # building the envs raised: the same would happen after any restart
            raise WorkerFailure(f"sampler worker {i}: could not start: {msg[1]}", detail=msg[2])
        if msg[0] != "ready":
            raise WorkerFailure(f"sampler worker {i}: did not start ({msg[0]}: {msg[1]})")
        self.pids[i] = msg[1]

    def worker_pids(self) -> list[int]:
        return list(self.pids)

    def _recv(self, i: int, timeout: float):
        conn, proc = self.conns[i], self.procs[i]
        deadline = time.monotonic() + timeout
        while True:
            try:
                if conn.poll(0.2):
                    return conn.recv()
            except (EOFError, OSError, ConnectionError) as exc:
                raise _Dead(f"pipe closed ({type(exc).__name__})") from exc
            if not proc.is_alive():
                # drain a message sent just before exiting
                try:
                    if conn.poll(0):
                        return conn.recv()
                except (EOFError, OSError, ConnectionError):
                    pass
                raise _Dead(f"process exited with code {proc.exitcode}")
            if time.monotonic() > deadline:
                raise _Dead(f"no answer within {timeout:.0f} s")

    def _replace(self, i: int, why: str) -> None:
        """Kill what is left of worker i and start a fresh one whose episodes restart."""
        self.failures.append(f"worker {i}: {why}")
        self.restarts += 1
        if self.restarts > self.max_restarts:
            raise WorkerFailure(f"sampler: {self.restarts} worker failures (> sampler.max_restarts); last: {why}")
        p = self.procs[i]
        if p is not None and p.is_alive():
            p.kill()
        if p is not None:
            p.join(5)
        try:
            self.conns[i].close()
        except OSError:
            pass
        self.args[i] = WorkerArgs(**{**vars(self.args[i]), "restart": self.args[i].restart + 1})
        self._start(i)
        self._await_ready(i)
        self.conns[i].send(("reseed", self.reseed_key))
        kind, payload, *detail = self._recv(i, self.timeout_s)
        if kind != "ok":
            raise WorkerFailure(f"sampler worker {i}: reseed after restart failed: {payload}",
                                detail=detail[0] if detail else None)

    def _check(self, i: int, msg: tuple) -> Any:
        """The payload of a worker's answer; a worker's exception is raised here, once."""
        if msg[0] == "error":
            raise WorkerFailure(f"sampler worker {i} raised: {msg[1]}", detail=msg[2] if len(msg) > 2 else None)
        return msg[1]

    def reseed(self, key: int) -> None:
        self.reseed_key = key
        for i in range(len(self.args)):
            try:
                self.conns[i].send(("reseed", key))
            except (OSError, BrokenPipeError):
                pass
        for i in range(len(self.args)):
            try:
                self._check(i, self._recv(i, self.timeout_s))
            except _Dead as exc:
                self._replace(i, str(exc))  # the replacement is reseeded with `key`

    def sample(self, params: dict[str, Any], n_steps: int) -> list[Segment]:
        n = len(self.args)
        out: list[Segment | None] = [None] * n
        resend = [False] * n
        for i in range(n):
            try:
                self.conns[i].send(("sample", params, n_steps))
            except (OSError, BrokenPipeError):
                resend[i] = True
        for i in range(n):
            while out[i] is None:
                try:
                    if resend[i]:
                        self.conns[i].send(("sample", params, n_steps))
                        resend[i] = False
                    out[i] = self._check(i, self._recv(i, self.timeout_s))
                except (_Dead, OSError, BrokenPipeError) as exc:
                    # the dead worker's partial segment never arrives; its replacement re-samples all of it
                    self._replace(i, str(exc) or type(exc).__name__)
                    resend[i] = True
        return cast("list[Segment]", out)  # the loop above filled every slot

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close",))
            except (OSError, BrokenPipeError, AttributeError):
                pass
        for p in self.procs:
            if p is not None:
                p.join(5)
                if p.is_alive():
                    p.kill()
                    p.join(1)
        for c in self.conns:
            try:
                c.close()
            except (OSError, AttributeError):
                pass


class RaySampler(Sampler):
    """Ray actors each holding a `RolloutWorker`; `ray.init(address)` (None: a local Ray)."""

    def __init__(self, args: list[WorkerArgs], address: str | None = None, max_restarts: int = 20,
                 timeout_s: float = 600.0):
        try:
            import ray
        except ImportError as exc:
            raise DishError("sampler.backend 'ray' needs the optional extra: pip install ray") from exc
        self.ray = ray
        if not ray.is_initialized():
            kw: dict[str, Any] = {"address": address} if address else {"num_cpus": max(len(args), 1)}
            ray.init(include_dashboard=False, log_to_driver=False, **kw)
        self._Remote = ray.remote(num_cpus=1)(RolloutWorker)
        self.args = list(args)
        self.max_restarts = max_restarts
        self.timeout_s = timeout_s
        self.n_envs_total = sum(a.n_envs for a in args)
        self.reseed_key = 0
        self.failures: list[str] = []
        env = {"env_vars": {k: "1" for k in _THREAD_VARS}}
        self._runtime_env = env
        self.actors = [self._Remote.options(runtime_env=env).remote(**vars(a)) for a in args]
        self._get([a.ping.remote() for a in self.actors], 300, "start")

    def _get(self, ref: Any, timeout: float, what: str) -> Any:
        """ray.get, with an error raised inside an actor (its method or its constructor) turned into
        one WorkerFailure: deterministic, so never retried. Crashes and timeouts pass through."""
        ex = self.ray.exceptions
        try:
            return self.ray.get(ref, timeout=timeout)
        except ex.RayTaskError as exc:
            cause = getattr(exc, "cause", None) or exc
            raise WorkerFailure(f"sampler Ray worker raised during {what}: {_one_line(cause)}", detail=str(exc)) from None
        except ex.RayActorError as exc:
            if getattr(exc, "actor_init_failed", False):
                raise WorkerFailure(f"sampler Ray worker could not start: {_one_line(exc)}", detail=str(exc)) from None
            raise

    def worker_pids(self) -> list[int]:
        return self.ray.get([a.ping.remote() for a in self.actors])

    def _replace(self, i: int, why: str) -> None:
        self.failures.append(f"worker {i}: {why}")
        self.restarts += 1
        if self.restarts > self.max_restarts:
            raise WorkerFailure(f"sampler: {self.restarts} Ray worker failures (> sampler.max_restarts); last: {why}")
        try:
            self.ray.kill(self.actors[i])
        except Exception:  # noqa: BLE001  (already gone)
            pass
        self.args[i] = WorkerArgs(**{**vars(self.args[i]), "restart": self.args[i].restart + 1})
        self.actors[i] = self._Remote.options(runtime_env=self._runtime_env).remote(**vars(self.args[i]))
        self._get(self.actors[i].reseed.remote(self.reseed_key), 300, "reseed after restart")

    def reseed(self, key: int) -> None:
        self.reseed_key = key
        futs = [a.reseed.remote(key) for a in self.actors]
        for i, f in enumerate(futs):
            try:
                self._get(f, self.timeout_s, "reseed")
            except (self.ray.exceptions.RayActorError, self.ray.exceptions.GetTimeoutError) as exc:
                self._replace(i, type(exc).__name__)

    def sample(self, params: dict[str, Any], n_steps: int) -> list[Segment]:
        ref = self.ray.put(params)  # one broadcast of the weights per iteration
        futs = [a.sample.remote(ref, n_steps) for a in self.actors]
        out: list[Segment] = []
        for i, f in enumerate(futs):
            while True:
                try:
                    out.append(self._get(f, self.timeout_s, "sample"))
                    break
                except (self.ray.exceptions.RayActorError, self.ray.exceptions.GetTimeoutError) as exc:
                    self._replace(i, type(exc).__name__)
                    f = self.actors[i].sample.remote(ref, n_steps)
        return out

    def close(self) -> None:
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:  # noqa: BLE001
                pass
        self.actors = []


def make_sampler(backend: str, env_spec: EnvSpec, n_workers: int, envs_per_worker: int, seed: int,
                 command_weights: list[float], tasks: list[int], ray_address: str | None = None,
                 timeout_s: float = 600.0, max_restarts: int = 20,
                 switch_every_s: Sequence[float] | None = None, commander: Any = None,
                 task_weights: Sequence[float] | None = None) -> Sampler:
    """Build the sampler of `backend` ('inline' | 'local' | 'ray') with `n_workers` workers;
    `commander` (a CommandPlannerSpec): every worker plans h with it (iteration l >= 2)."""
    sw = None if switch_every_s is None else (float(switch_every_s[0]), float(switch_every_s[1]))
    tw = None if task_weights is None else [float(x) for x in task_weights]
    args = [WorkerArgs(env_spec, envs_per_worker, i, seed, list(command_weights), list(tasks), switch_every_s=sw,
                       commander=commander, task_weights=tw)
            for i in range(n_workers)]
    if backend == "inline":
        return InlineSampler(args)
    if backend == "local":
        return LocalSampler(args, timeout_s=timeout_s, max_restarts=max_restarts)
    if backend == "ray":
        return RaySampler(args, address=ray_address, max_restarts=max_restarts, timeout_s=timeout_s)
    raise DishError(f"sampler.backend: unknown backend {backend!r} (expected inline, local or ray)")
