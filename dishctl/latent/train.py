"""Fitting an internal model (DISH's APIAE or a baseline) on training windows: the loop.

The loop (`fit`) reads top to bottom: normalise the windows once, then per epoch shuffle, take
optimiser steps on batches of windows (each model supplies `loss(batch)`), measure windows/s, and
every `eval_every` epochs evaluate the held-out windows (ELBO for DISH, reconstruction RMS for all)
with a fixed-seed generator, so curve points are comparable. The held-out objective (minus the ELBO
for DISH, the held-out loss for the baselines) drives a reduce-on-plateau (or cosine) learning-rate
schedule and early stopping, and the best evaluated weights are the result; `max_seconds` is only a
guard. A resumable checkpoint is written every `checkpoint_every` epochs. The held-out metrics are
in `metrics`, the batches in `batch`, the resumable state in `fit_state`, the figures in `plots`,
the curve's CSV in `curve_csv`; the latent-space figure and the planner-style metrics are in `quality`.
"""

from __future__ import annotations

import contextlib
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
from dishctl.latent.batch import Batch, WindowTensors  # noqa: F401  (Batch: benchmarks/ import it from here)
from dishctl.latent.config import PAPER_R, FitLatentConfig
from dishctl.latent.fit_state import FitProgress, resume, save_state
from dishctl.latent.io import ModelMeta
from dishctl.latent.metrics import evaluate, held_objective, open_loop_row
from dishctl.latent.openloop import decoded_root_path, root_path, step_rows  # noqa: F401  (tools/ import them from here)
from dishctl.latent.pathloss import PathStarts, held_path_metrics, path_starts
from dishctl.latent.rollouts import EpisodeSequence, WindowSet
from dishctl.latent.shards import StepFn, make_step, mkldnn_matmul_flags
from dishctl.registry import DISH, MODELS

ProgressFn = Callable[..., None]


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
    curve, prog, best_state = resume(ckpt, model, opt, gen, cfg)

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
                save_state(ckpt, model, opt, prog, curve, gen, best_state)
            if stop:
                stopped = stop
                break
    finally:
        sharded.close()  # worker processes end with the loop, however it ends
    if best_state is not None and (cfg.early_stop_patience is not None or cfg.select_on != "objective"):
        model.load_state_dict(best_state)  # the best evaluated weights, not the last
    final = _final_evaluation(model, ho, cfg, paths[1])
    metrics = _fit_metrics(cfg, curve, prog, stopped, final, len(train), len(ho))
    return FitResult(model=model.cpu(), curve=curve, metrics=metrics, held=held, train=train, stopped=stopped)


def _final_evaluation(model: InternalModel, ho: WindowTensors, cfg: FitLatentConfig,
                      held_paths: PathStarts | None) -> dict[str, float]:
    """The held-out metrics of the fitted weights (the fit's result)."""
    final = evaluate(model, ho, seed=cfg.seed + 12345)
    if model.kind == DISH and cfg.apiae.R < PAPER_R:
        # a fit at fewer passes (the authors' R = 1) is also judged at the paper's R, with the
        # adaptations run at evaluation, so that its ELBO reads beside the R = 4 fits'
        final["elbo_r4"] = evaluate(model, ho, seed=cfg.seed + 12345, R=PAPER_R)["elbo"]
    if held_paths is not None:
        final.update(held_path_metrics(model, held_paths))
    return final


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


def _schedule_lr(opt: torch.optim.Optimizer, prog: FitProgress, cfg: FitLatentConfig, epoch: int) -> None:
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


def _fit_metrics(cfg: FitLatentConfig, curve: list[dict[str, float]], prog: FitProgress, stopped: str,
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


def _evaluate_and_judge(model: InternalModel, ho: WindowTensors, cfg: FitLatentConfig, row: dict[str, float],
                        prog: FitProgress, epoch: int, best_state: dict[str, Tensor] | None,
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


__all__ = ["make_model", "fit", "FitResult", "matmul_precision"]
