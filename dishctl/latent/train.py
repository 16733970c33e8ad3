"""Fitting an internal model (DISH's APIAE or a baseline) on training windows, and its diagnostics.

The loop (`fit`) reads top to bottom: normalise the windows once, then per epoch shuffle, take
optimiser steps on batches of windows (each model supplies `loss(batch)`), measure windows/s, and
every `eval_every` epochs evaluate the held-out windows (ELBO for DISH, reconstruction RMS for all)
with a fixed-seed generator, so curve points are comparable. The held-out objective (minus the ELBO
for DISH, the held-out loss for the baselines) drives a reduce-on-plateau (or cosine) learning-rate
schedule and early stopping, and the best evaluated weights are the result; `max_seconds` is only a
guard. A resumable checkpoint is written every `checkpoint_every` epochs. Plots (`plot_*`) draw the
training curve and open-loop model rollouts of the root path coloured by the command (the paper's
Fig. latent c/d); the latent-space figure and the planner-style metrics are in `quality`.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from dishctl.errors import DataError
from dishctl.latent.apiae import DishModel
from dishctl.latent.base import InternalModel
from dishctl.latent.config import PAPER_R, FitLatentConfig
from dishctl.latent.io import ModelMeta
from dishctl.latent.pathloss import PathStarts, held_path_metrics, path_starts
from dishctl.latent.rollouts import EpisodeSequence, WindowSet
from dishctl.latent.shards import ShardedStep, StepFn, make_step, mkldnn_matmul_flags  # noqa: F401  (ShardedStep: re-exported)
from dishctl.registry import DISH, MODELS

ProgressFn = Callable[..., None]


@dataclass
class Batch:
    """Normalised windows: xn (B, K, n_x), commands h (B, K-1, n_h), actions a_n (B, K-1, n_a); with
    the 'elbo+path' objective, the path-loss starts of the step and the weight of their loss
    (`dishctl.latent.pathloss`; DISH's `loss` adds path_weight times their path MSE)."""

    xn: Tensor
    h: Tensor
    a_n: Tensor
    path: PathStarts | None = None
    path_weight: float = 0.0


class WindowTensors:
    """A WindowSet as normalised torch tensors (normalised once, sliced per batch)."""

    def __init__(self, ws: WindowSet, model: InternalModel, device: str = "cpu"):
        x = torch.as_tensor(ws.x, dtype=torch.float32)
        self.xn = ((x - model.x_mean.cpu()) / model.x_std.cpu()).to(device)
        self.h = torch.as_tensor(ws.h, dtype=torch.float32).to(device)
        a = torch.as_tensor(ws.a, dtype=torch.float32)
        a_mean = getattr(model, "a_mean", None)
        self.a_n = ((a - a_mean.cpu()) / model.a_std.cpu()).to(device) if a_mean is not None else a.to(device)

    def __len__(self) -> int:
        return int(self.xn.shape[0])

    def batch(self, idx: Tensor | slice) -> Batch:
        return Batch(self.xn[idx], self.h[idx], self.a_n[idx])


def make_model(cfg: FitLatentConfig, meta: ModelMeta, seed: int | None = None) -> InternalModel:
    """A fresh model of kind cfg.model (same dt for all)."""
    seed = cfg.seed if seed is None else seed
    if cfg.model == DISH:
        return DishModel(cfg.apiae, meta, seed=seed)
    return MODELS.load(cfg.model)(cfg.baseline, meta, dt=cfg.apiae.dt, seed=seed)


@dataclass
class FitResult:
    model: InternalModel
    curve: list[dict[str, float]]
    metrics: dict[str, Any]
    held: WindowSet
    train: WindowSet
    stopped: str = "epochs"


def _check_windows(ws: WindowSet, cfg: FitLatentConfig, what: str) -> None:
    if len(ws) == 0:
        raise DataError(f"{what}: no windows")
    if cfg.model == DISH and ws.K != cfg.apiae.K:
        raise DataError(f"{what}: windows have K={ws.K} steps, the model is configured for K={cfg.apiae.K}")
    if abs(ws.dt - cfg.apiae.dt) > 1e-9:
        raise DataError(f"{what}: windows have dt={ws.dt} s, the model is configured for dt={cfg.apiae.dt} s")
    for name in ("x", "h", "a"):
        if not np.isfinite(getattr(ws, name)).all():
            raise DataError(f"{what}: {name} holds NaN/inf")


def evaluate(model: InternalModel, data: WindowTensors, seed: int, batch_size: int = 256,
             **kw: Any) -> dict[str, float]:
    """Held-out metrics averaged over `data` (window-weighted), with a generator seeded by `seed`;
    `kw` goes to the model's `evaluate` (DISH: R, the path-integral passes)."""
    gen = torch.Generator().manual_seed(int(seed))
    acc: dict[str, float] = {}
    n = len(data)
    model.eval()
    with torch.no_grad():
        for i in range(0, n, batch_size):
            b = data.batch(slice(i, i + batch_size))
            w = b.xn.shape[0] / n
            for k, v in model.evaluate(b, gen, **kw).items():
                # RMS values are averaged as mean squares
                acc[k] = acc.get(k, 0.0) + w * (v * v if "rms" in k else v)
    model.train()
    return {k: (math.sqrt(v) if "rms" in k else v) for k, v in acc.items()}


def held_objective(model_kind: str, row: dict[str, float], path_loss_weight: float | None = None) -> float:
    """The held-out quantity early stopping and the lr schedule minimise: minus the ELBO for DISH
    (nats/window), plus `path_loss_weight` times the held-out path MSE when the fit adds the path
    loss; the held-out training loss for the baselines (their appendix losses)."""
    if model_kind != DISH:
        return row["held_loss"]
    return -row["held_elbo"] + (path_loss_weight * row["held_path_mse"] if path_loss_weight else 0.0)


@dataclass
class _Progress:
    """What the fit loop must remember across a resume besides model, optimiser and generator."""

    epoch: int = 0
    elapsed: float = 0.0
    lr: float = 0.0
    best: float = math.inf  # best value of the selection metric so far (cfg.select_on)
    best_epoch: int = 0
    bad_evals: int = 0  # evaluations since the last improvement of the selection metric (early stopping)
    bad_lr: int = 0  # evaluations since the last improvement or lr reduction (plateau schedule)
    best_obj: float = math.nan  # best held-out objective (the lr schedule's); nan: as `best` (older checkpoints)
    n_evals: int = 0  # evaluations so far (open_loop_every counts them)
    bad_obj: int = 0  # evaluations since the held-out objective last improved (early_stop_on: objective)


def _save_state(path: Path, model: InternalModel, opt: torch.optim.Optimizer, prog: _Progress,
                curve: list[dict[str, float]], gen: torch.Generator, best_state: dict[str, Tensor] | None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": prog.epoch, "elapsed": prog.elapsed,
                "progress": json.dumps(prog.__dict__), "curve": json.dumps(curve), "gen": gen.get_state(),
                "best_state": best_state or {}}, tmp)
    tmp.replace(path)


@contextlib.contextmanager
def matmul_precision(mode: str):
    """Temporarily let oneDNN compute fp32 CPU matmuls in bf16 ('bf16'), or keep them exact ('fp32')."""
    flags = mkldnn_matmul_flags()
    if mode == "fp32" or flags is None:
        yield
        return
    old = flags.fp32_precision
    flags.fp32_precision = "bf16"
    try:
        yield
    finally:
        flags.fp32_precision = old


def fit(train: WindowSet, held: WindowSet, cfg: FitLatentConfig, progress: ProgressFn | None = None,
        checkpoint: str | Path | None = None, model: InternalModel | None = None,
        scalars: Callable[[dict[str, float]], None] | None = None,
        episodes: Sequence[EpisodeSequence] | None = None,
        train_episodes: Sequence[EpisodeSequence] | None = None) -> FitResult:
    """Fit cfg.model on `train` until the held-out objective stops improving, evaluating on `held`.

    `model`: start from these weights and this normalisation (a warm start) instead of a fresh
    model. Resumes from `checkpoint` if it exists (the resumed run continues the same schedule).
    `scalars` is called with every row of the curve as it is made (e.g. a `dishctl.tblog.ScalarLog`).
    `episodes`: the held-out episodes of the open-loop root error (`cfg.open_loop_every`,
    `cfg.select_on = 'root_err_5s'`) and, with the 'elbo+path' objective, of the held-out path loss;
    `train_episodes`: the training episodes the path loss is fitted on (`dishctl.latent.pathloss`).

    Subnormal floats are flushed to zero while fitting: the particle weights put gradients of
    1e-38 and below on most particles, x86 CPUs compute on subnormals many times slower, and
    values 1e-30 below the largest gradient change nothing (measured: -7% step time)."""
    torch.set_flush_denormal(True)
    try:
        with matmul_precision(cfg.matmul_precision):
            return _fit(train, held, cfg, progress, checkpoint, model, scalars, episodes, train_episodes)
    finally:
        torch.set_flush_denormal(False)  # torch's (and the CPU's) default


def _set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def _fit(train: WindowSet, held: WindowSet, cfg: FitLatentConfig, progress: ProgressFn | None,
         checkpoint: str | Path | None, model: InternalModel | None,
         scalars: Callable[[dict[str, float]], None] | None = None,
         episodes: Sequence[EpisodeSequence] | None = None,
         train_episodes: Sequence[EpisodeSequence] | None = None) -> FitResult:
    _check_windows(train, cfg, "training windows")
    if cfg.open_loop_every is not None and not episodes:
        raise DataError("fit_latent.open_loop_every needs held-out episodes for the open-loop root error")
    if cfg.select_on == "root_err_5s" and not any(
            len(ep) > (cfg.open_loop_history or cfg.apiae.K) - 1 + round(5.0 / cfg.apiae.dt) for ep in episodes or ()):
        raise DataError("fit_latent.select_on 'root_err_5s': no held-out episode is long enough for a 5 s "
                        "open-loop prediction after its history")
    _check_windows(held, cfg, "held-out windows")
    device = cfg.device
    n_shards = _set_threads(cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = _initial_model(train, cfg, model).to(device)
    train = _cap_training_windows(train, cfg)
    tr = WindowTensors(train, model, device)
    ho = WindowTensors(_held_out_sample(held, cfg), model, device)
    paths = _path_starts(cfg, model, train_episodes, episodes)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    curve, prog, best_state = _resume(ckpt, model, opt, gen, cfg)

    B = min(cfg.batch_size, len(tr))
    stopped = "epochs"
    t_start = time.perf_counter() - prog.elapsed
    sharded = make_step(n_shards, model, cfg.shard_workers, flush_denormal=True)
    start_epoch = prog.epoch
    try:
        for epoch in range(start_epoch, cfg.epochs):
            _schedule_lr(opt, prog, cfg, epoch)
            row = _train_epoch(model, tr, opt, sharded, gen, B, cfg, epoch, device, paths[0])
            row["lr"] = prog.lr
            last = epoch + 1 == cfg.epochs
            over_time = _over_time(cfg, t_start)
            converged = False
            if _evaluation_due(cfg, epoch, start_epoch, last, over_time):
                best_state, converged = _evaluate_and_judge(model, ho, cfg, row, prog, epoch, best_state, episodes,
                                                            paths[1])
            curve.append(row)
            if scalars is not None:
                scalars(row)
            prog.epoch, prog.elapsed = epoch + 1, time.perf_counter() - t_start
            _report_progress(progress, row, epoch, cfg)
            stop = _stop_reason(converged, over_time)
            if ckpt is not None and _checkpoint_due(cfg, epoch, last, stop):
                _save_state(ckpt, model, opt, prog, curve, gen, best_state)
            if stop:
                stopped = stop
                break
    finally:
        sharded.close()  # worker processes end with the loop, however it ends
    if best_state is not None and (cfg.early_stop_patience is not None or cfg.select_on != "objective"):
        model.load_state_dict(best_state)  # the best evaluated weights, not the last
    final = evaluate(model, ho, seed=cfg.seed + 12345)
    if model.kind == DISH and cfg.apiae.R < PAPER_R:
        # a fit at fewer passes (the authors' R = 1) is also judged at the paper's R, with the
        # adaptations run at evaluation, so that its ELBO reads beside the R = 4 fits'
        final["elbo_r4"] = evaluate(model, ho, seed=cfg.seed + 12345, R=PAPER_R)["elbo"]
    if paths[1] is not None:
        final.update(held_path_metrics(model, paths[1]))
    metrics = _fit_metrics(cfg, curve, prog, stopped, final, len(train), len(ho))
    return FitResult(model=model.cpu(), curve=curve, metrics=metrics, held=held, train=train, stopped=stopped)


def _path_starts(cfg: FitLatentConfig, model: InternalModel, train_episodes: Sequence[EpisodeSequence] | None,
                 held_episodes: Sequence[EpisodeSequence] | None) -> tuple[PathStarts | None, PathStarts | None]:
    """(training, held-out) starts of the path loss, in the model's normalisation; (None, None)
    unless the objective is 'elbo+path'."""
    pl = cfg.path_loss
    if pl is None:
        return None, None
    if model.kind != DISH:
        raise DataError(f"fit_latent.objective 'elbo+path' is for the DISH model only, not {model.kind!r}")
    out = []
    for what, eps in (("training", train_episodes), ("held-out", held_episodes)):
        p = path_starts(eps or (), model, cfg.apiae.K, pl.horizon_s, pl.start_every_s)
        if p is None:
            raise DataError(f"fit_latent.objective 'elbo+path': no {what} episode is long enough for a "
                            f"{pl.horizon_s:g} s path after {cfg.apiae.K} frames of history")
        out.append(p.to(cfg.device))
    return out[0], out[1]


def _set_threads(cfg: FitLatentConfig) -> int:
    """Set torch's intra-op threads for this fit; the number of shards (see dishctl.latent.shards)."""
    # One intra-op thread per shard (see dishctl.latent.shards); GPU work is one stream of ops.
    n_shards = cfg.num_threads if cfg.device == "cpu" else 1
    torch.set_num_threads(1 if n_shards > 1 else cfg.num_threads)
    return n_shards


def _cap_training_windows(train: WindowSet, cfg: FitLatentConfig) -> WindowSet:
    """At most cfg.max_windows training windows, a seeded random subset kept in order."""
    if cfg.max_windows is not None and len(train) > cfg.max_windows:
        train = train.subset(np.sort(np.random.default_rng(cfg.seed).permutation(len(train))[: cfg.max_windows]))
    return train


def _held_out_sample(held: WindowSet, cfg: FitLatentConfig) -> WindowSet:
    """The cfg.eval_windows held-out windows every evaluation uses, a seeded random subset kept in order."""
    ho_idx = np.random.default_rng(cfg.seed + 1).permutation(len(held))[: cfg.eval_windows]
    return held.subset(np.sort(ho_idx))


def _schedule_lr(opt: torch.optim.Optimizer, prog: _Progress, cfg: FitLatentConfig, epoch: int) -> None:
    """Set this epoch's learning rate: the cosine schedule's, else the plateau schedule's `prog.lr`."""
    if cfg.lr_schedule == "cosine":
        prog.lr = cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * epoch / cfg.epochs))
    _set_lr(opt, prog.lr)


def _over_time(cfg: FitLatentConfig, t_start: float) -> bool:
    """Whether the fit has run past cfg.max_seconds since `t_start`."""
    return cfg.max_seconds is not None and time.perf_counter() - t_start > cfg.max_seconds


def _evaluation_due(cfg: FitLatentConfig, epoch: int, start_epoch: int, last: bool, over_time: bool) -> bool:
    """Whether to evaluate after `epoch`: every eval_every epochs, at the end, and on the first epoch of a (re)start."""
    return (epoch + 1) % cfg.eval_every == 0 or last or over_time or epoch == start_epoch


def _report_progress(progress: ProgressFn | None, row: dict[str, float], epoch: int, cfg: FitLatentConfig) -> None:
    """Pass the epoch's headline numbers to the progress callback, if any."""
    if progress is not None:
        info = {k: row[k] for k in ("train_loss", "held_elbo", "held_recon_rms", "windows_per_s", "lr") if k in row}
        progress(epoch + 1, cfg.epochs, "fit-latent", **info)


def _stop_reason(converged: bool, over_time: bool) -> str | None:
    """Why the fit stops after this epoch ('early_stop', 'max_seconds'), or None to go on."""
    return "early_stop" if converged else "max_seconds" if over_time else None


def _checkpoint_due(cfg: FitLatentConfig, epoch: int, last: bool, stop: str | None) -> bool:
    """Whether to write the checkpoint after `epoch`: every checkpoint_every epochs, at the end and on a stop."""
    return bool((epoch + 1) % cfg.checkpoint_every == 0 or last or stop)


def _fit_metrics(cfg: FitLatentConfig, curve: list[dict[str, float]], prog: _Progress, stopped: str,
                 final: dict[str, float], n_train: int, n_held: int) -> dict[str, Any]:
    """The fit's summary metrics: epochs run, why it stopped, the final held-out metrics and the median throughput."""
    wps = [r["windows_per_s"] for r in curve]
    return {
        "model": cfg.model, "epochs": int(curve[-1]["epoch"]) if curve else 0, "stopped": stopped,
        "best_epoch": prog.best_epoch, "lr_final": prog.lr,
        "train_windows": n_train, "held_windows": n_held, **{f"held_{k}": v for k, v in final.items()},
        "windows_per_s_median": float(np.median(wps)) if wps else 0.0,
    }


def _initial_model(train: WindowSet, cfg: FitLatentConfig, model: InternalModel | None) -> InternalModel:
    """The warm-start model (checked against the data and the configured kind), or a fresh one
    normalised to the training windows."""
    if model is None:
        model = make_model(cfg, train.meta)
        model.set_normalisation(x_mean=train.x_mean, x_std=train.x_std, a_mean=train.a_mean, a_std=train.a_std)
        return model
    if model.meta.feature_set != train.meta.feature_set or model.n_x != train.meta.n_x:
        raise DataError(f"the windows have feature set {train.meta.feature_set!r} (n_x={train.meta.n_x}), the model "
                        f"was built for {model.meta.feature_set!r} (n_x={model.n_x})")
    if model.kind != cfg.model:
        raise DataError(f"warm start from a {model.kind!r} model, but the fit is configured for {cfg.model!r}")
    # The weights are the start; the hyper-parameters (e.g. apiae.noise_dt, K) are this fit's config.
    fresh = make_model(cfg, model.meta)
    try:
        fresh.load_state_dict(model.state_dict())
    except RuntimeError as e:
        raise DataError(f"warm start: the model's architecture differs from this fit's config "
                        f"({str(e).splitlines()[0]})") from None
    return fresh


def _resume(ckpt: Path | None, model: InternalModel, opt: torch.optim.Optimizer, gen: torch.Generator,
            cfg: FitLatentConfig) -> tuple[list[dict[str, float]], _Progress, dict[str, Tensor] | None]:
    """(curve, progress, best weights) of a resumed fit, restoring model, optimiser and generator;
    a fresh start when there is no checkpoint."""
    if ckpt is None or not ckpt.is_file():
        return [], _Progress(lr=cfg.lr), None
    st = torch.load(ckpt, map_location="cpu", weights_only=True)
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    gen.set_state(st["gen"])
    prog = _Progress(**json.loads(st["progress"])) if "progress" in st else \
        _Progress(epoch=int(st["epoch"]), elapsed=float(st["elapsed"]), lr=cfg.lr)
    return json.loads(st["curve"]), prog, st.get("best_state") or None


def _train_epoch(model: InternalModel, tr: WindowTensors, opt: torch.optim.Optimizer, sharded: StepFn,
                 gen: torch.Generator, B: int, cfg: FitLatentConfig, epoch: int, device: str,
                 paths: PathStarts | None = None) -> dict[str, float]:
    """One pass over the training windows in full batches of B (a non-finite batch is skipped), each
    with `cfg.path_loss.starts` path-loss starts drawn at random when `paths` is given; the curve row with
    the mean training statistics and the throughput."""
    t0 = time.perf_counter()
    n = len(tr)
    perm = torch.randperm(n, generator=gen)
    sums: dict[str, float] = {}
    steps = skipped = 0
    for i in range(0, n - B + 1, B):  # full batches only: every step sees B windows
        batch = tr.batch(perm[i:i + B].to(device))
        if paths is not None and cfg.path_loss is not None:
            pick = torch.randint(0, len(paths), (cfg.path_loss.starts,), generator=gen)
            batch.path, batch.path_weight = paths.subset(pick.to(device)), cfg.path_loss.weight
        opt.zero_grad(set_to_none=True)
        loss, stats = sharded(model, batch, gen)
        if not math.isfinite(loss):
            skipped += 1
            continue
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        steps += 1
        for k, v in stats.items():
            sums[k] = sums.get(k, 0.0) + v
    if steps == 0:
        raise DataError(f"epoch {epoch + 1}: every batch gave a non-finite loss; the model diverged")
    dt_epoch = time.perf_counter() - t0
    return {"epoch": epoch + 1, **{f"train_{k}": v / steps for k, v in sums.items()},
            "windows_per_s": steps * B / dt_epoch, "epoch_s": dt_epoch, "skipped_batches": skipped}


def _improves(value: float, best: float, min_delta: float, min_delta_abs: float | None = None) -> bool:
    """Whether `value` beats `best` (lower is better) by min_delta relative to |best|, or, when
    min_delta_abs is given, by that much absolute if it is the smaller tolerance."""
    tol = min_delta * abs(best if math.isfinite(best) else value)
    if min_delta_abs is not None:
        tol = min(tol, min_delta_abs)
    return math.isfinite(value) and value < best - tol


def open_loop_row(model: InternalModel, episodes: Sequence[EpisodeSequence], cfg: FitLatentConfig) -> dict[str, float]:
    """The held-out open-loop root error at 1 s and 5 s as curve columns (held_root_err_1s/5s): starts
    every 2 s, `cfg.open_loop_history` frames of history, a fixed seed, so points are comparable."""
    from dishctl.latent.quality import open_loop_root_error

    m = open_loop_root_error(model, episodes, cfg.open_loop_history or cfg.apiae.K, starts_every_s=2.0,
                             n_particles=cfg.quality_particles, seed=cfg.seed + 777)
    return {f"held_{k}": v for k, v in m.items() if k in ("root_err_1s", "root_err_5s")}


def _evaluate_and_judge(model: InternalModel, ho: WindowTensors, cfg: FitLatentConfig, row: dict[str, float],
                        prog: _Progress, epoch: int, best_state: dict[str, Tensor] | None,
                        episodes: Sequence[EpisodeSequence] | None = None,
                        held_paths: PathStarts | None = None) -> tuple[dict[str, Tensor] | None, bool]:
    """Add the held-out metrics to `row` (and the open-loop root error when due); keep the weights
    when the selection metric (`cfg.select_on`) improved; step the plateau schedule when the held-out
    objective did not; (best weights, converged by early stopping)."""
    row.update({f"held_{k}": v for k, v in evaluate(model, ho, seed=cfg.seed + 12345).items()})
    if held_paths is not None:
        row.update({f"held_{k}": v for k, v in held_path_metrics(model, held_paths).items()})
    if cfg.open_loop_every is not None and episodes and prog.n_evals % cfg.open_loop_every == 0:
        row.update(open_loop_row(model, episodes, cfg))
    prog.n_evals += 1
    obj = held_objective(cfg.model, row, cfg.path_loss.weight if cfg.path_loss else None)
    if math.isnan(prog.best_obj):  # a checkpoint from before best_obj: `best` was the objective's
        prog.best_obj = prog.best if cfg.select_on == "objective" else math.inf
    if _improves(obj, prog.best_obj, cfg.early_stop_min_delta, cfg.early_stop_min_delta_abs):
        prog.best_obj, prog.bad_lr, prog.bad_obj = obj, 0, 0
    else:
        prog.bad_lr += 1
        prog.bad_obj += 1
        if cfg.lr_schedule == "plateau" and prog.bad_lr > cfg.lr_patience and prog.lr > cfg.lr_min:
            prog.lr, prog.bad_lr = max(prog.lr * cfg.lr_factor, cfg.lr_min), 0
    sel = obj if cfg.select_on == "objective" else row.get("held_root_err_5s")
    if sel is not None:  # None: the selection metric is not computed at this evaluation
        abs_tol = cfg.early_stop_min_delta_abs if cfg.select_on == "objective" else None
        if _improves(sel, prog.best, cfg.early_stop_min_delta, abs_tol):
            prog.best, prog.best_epoch, prog.bad_evals = sel, epoch + 1, 0
            best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        else:
            prog.bad_evals += 1
    elif cfg.early_stop_on == "select":
        return best_state, False
    bad = prog.bad_obj if cfg.early_stop_on == "objective" else prog.bad_evals
    return best_state, cfg.early_stop_patience is not None and bad >= cfg.early_stop_patience


# ----------------------------------------------------------------------------- rollouts & plots
def root_path(root_motion: np.ndarray, dt: float, pose0: np.ndarray | None = None, after_step: bool = False) -> np.ndarray:
    """Integrate the planar root pose from root motion (T, N, 3) = (v_fwd, v_left, yaw_rate), row k
    for step k -> k+1. Default (instantaneous root motion at frame k): (X, Y) += R(yaw) (v_fwd, v_left)
    dt, then yaw += yaw_rate dt. `after_step` (the step-mean root motion of the '*_step' feature sets,
    row k read at frame k+1): yaw += yaw_rate dt first, then (X, Y) += R(yaw) (v_fwd, v_left) dt, the
    particle planner's order, exact for `dishctl.sim.features.step_root_motion`. Returns (T+1, N, 3)
    (X, Y, yaw)."""
    T, N, _ = root_motion.shape
    pose = np.zeros((T + 1, N, 3)) if pose0 is None else np.repeat(np.asarray(pose0, float)[None], T + 1, 0)
    for k in range(T):
        X, Y, yaw = pose[k, :, 0], pose[k, :, 1], pose[k, :, 2]
        v, vl, w = root_motion[k, :, 0], root_motion[k, :, 1], root_motion[k, :, 2]
        yaw_next = yaw + w * dt
        rot = yaw_next if after_step else yaw
        c, s = np.cos(rot), np.sin(rot)
        pose[k + 1, :, 0] = X + (c * v - s * vl) * dt
        pose[k + 1, :, 1] = Y + (s * v + c * vl) * dt
        pose[k + 1, :, 2] = yaw_next
    return pose


def step_rows(root_motion: np.ndarray, step_motion: bool) -> np.ndarray:
    """The T rows covering steps 0..T-1 of root motion read at frames 0..T (T+1, ...): frames 0..T-1
    for the instantaneous feature sets, frames 1..T (each the mean over the step that ends there)
    for the step sets."""
    return root_motion[1:] if step_motion else root_motion[:-1]


def decoded_root_path(root_motion: np.ndarray, dt: float, step_motion: bool, pose0: np.ndarray | None = None) -> np.ndarray:
    """`root_path` of the root motion read at frames 0..T (T+1, N, 3), each feature set in its own
    order (`step_rows`). Returns (T+1, N, 3)."""
    return root_path(step_rows(root_motion, step_motion), dt, pose0, after_step=step_motion)


@torch.no_grad()
def open_loop(model: InternalModel, x_hist: np.ndarray | Tensor, u_seq: np.ndarray | Tensor, n: int,
              generator: torch.Generator | None = None, noise: bool = True,
              h_hist: np.ndarray | Tensor | None = None) -> Tensor:
    """Open-loop model rollout: n particles from `x_hist` (T, n_x), then one step per control in
    u_seq (S, n_u). Returns the states (S+1, n, n_state)."""
    state = model.initial_state(torch.as_tensor(x_hist, dtype=torch.float32), n, generator,
                                **({"h_hist": torch.as_tensor(h_hist, dtype=torch.float32)} if h_hist is not None else {}))
    u_seq = torch.as_tensor(u_seq, dtype=torch.float32)
    out = [state]
    for k in range(u_seq.shape[0]):
        eps = torch.randn(n, model.n_noise, generator=generator) if (noise and model.n_noise) else None
        state = model.step(state, u_seq[k].expand(n, -1), eps)
        out.append(state)
    return torch.stack(out)


def plot_curve(curve: list[dict[str, float]], path: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in curve]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    key = "train_elbo" if "train_elbo" in curve[0] else "train_loss"
    axes[0].plot(ep, [r[key] for r in curve], label=key)
    he = [(r["epoch"], r["held_elbo"]) for r in curve if "held_elbo" in r]
    if he:
        axes[0].plot(*zip(*he), "o-", label="held_elbo")
    axes[0].set_xlabel("epoch")
    axes[0].legend()
    hr = [(r["epoch"], r["held_recon_rms"]) for r in curve if "held_recon_rms" in r]
    if hr:
        axes[1].plot(*zip(*hr), "o-")
    axes[1].set_xlabel("epoch")
    axes[1].set_ylabel("held-out recon RMS (fraction of std)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_rollouts(model: InternalModel, held: WindowSet, path: str | Path, h_values: list[float],
                  seconds: float = 5.0, n_starts: int = 9, seed: int = 0, title: str = "") -> dict[str, float]:
    """Open-loop model rollouts of the root path in the horizontal plane, coloured by a constant h
    (paper Fig. latent c/d). Action-driven models roll out under a constant random action per path.
    Returns the mean final yaw per h (a summary of the command's effect)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gen = torch.Generator().manual_seed(seed)
    steps = int(round(seconds / model.dt))
    starts = np.linspace(0, len(held) - 1, min(n_starts, len(held))).astype(int)
    fig, ax = plt.subplots(figsize=(6, 5.5))
    cmap = plt.get_cmap("coolwarm")
    summary: dict[str, float] = {}
    hmin, hmax = min(h_values), max(h_values)
    for hv in h_values:
        finals = []
        for i in starts:
            if model.control == "h":
                u = np.full((steps, model.n_u), hv, dtype=np.float32)
            else:
                rng = np.random.default_rng(seed + int(i))
                a = held.a_mean + 0.5 * held.a_std * rng.standard_normal(held.a_mean.shape)
                u = np.repeat(a[None].astype(np.float32), steps, 0)
            h_hist = np.concatenate([held.h[i], held.h[i][-1:]])  # commands of the observed window
            states = open_loop(model, held.x[i], u, 1, gen, h_hist=h_hist)  # (S+1, 1, n_state)
            with torch.no_grad():
                rm = model.root_motion(states.reshape(-1, model.n_state)).reshape(steps + 1, 1, 3).numpy()
            pose = decoded_root_path(rm, model.dt, model.meta.step_motion)
            finals.append(pose[-1, 0, 2])
            colour = cmap((hv - hmin) / (hmax - hmin + 1e-9)) if model.control == "h" else None
            ax.plot(pose[:, 0, 0], pose[:, 0, 1], color=colour, lw=1)
        summary[f"final_yaw_h={hv:g}"] = float(np.mean(finals))
        if model.control != "h":
            break  # no command: one set of paths
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    if model.control == "h":
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(hmin, hmax))
        fig.colorbar(sm, ax=ax, label="command h")
    ax.set_title(title or f"{model.kind}: open-loop root paths, {seconds:g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def write_curve_csv(curve: list[dict[str, float]], path: str | Path) -> None:
    keys: list[str] = []
    for r in curve:
        keys += [k for k in r if k not in keys]
    with open(path, "w") as f:
        f.write(",".join(keys) + "\n")
        for r in curve:
            f.write(",".join("" if k not in r else f"{r[k]:.6g}" for k in keys) + "\n")


__all__ = ["Batch", "WindowTensors", "make_model", "fit", "FitResult", "evaluate", "root_path", "open_loop",
           "plot_curve", "plot_rollouts", "write_curve_csv"]
