"""`dishctl fit-latent`: fit the internal model (APIAE latent SDE, or a baseline sas/shs/zaz) on the
rollouts of an iteration (paper Sec. 3.2, App. "Training internal models").

Reads: <run>/iter-<l>/collect-rollouts (or the artifact given by --rollouts) and, at l >= 2 with
`fit_latent.warm_start` (the default), <run>/iter-<l-1>/fit-latent-<model> to start from; `--init
<artifact id>` names the model to start from instead, at any iteration (e.g. refitting a model under a
changed objective, `fit_latent.apiae.noise_dt` or `K`).
Writes: <run>/iter-<l>/fit-latent-<model>/ with model.pt (tensor-only, `dishctl.latent.io`),
train_state.pt (resumable optimiser state), curve.csv / curve.png, latent.png (held-out latent
trajectories coloured by h, two views), rollouts.png and MODEL_CARD.md (what the model is, what it
was fitted on, how well it predicts the root path the way the planner uses it).
The manifest's inputs link the rollouts (and the warm-start model); `extra` names the policy the
rollouts came from.

Warm start is the default because iteration l's rollouts come from a policy fine-tuned from
iteration l-1's with that model's planner in the loop: the motion changes little, so starting from
the previous model converges in a fraction of the epochs and keeps the latent coordinates (and the
feature normalisation the model works in) continuous across iterations.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dishctl._base import identity_dump
from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.registry import DISH, MODELS
from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter
from stages._common import Ctx, Need, Option, Opts, Prepared, Stage, StageResult, no_progress, run_stage, tensorboard_scalars
from stages._inputs import MODEL_FILE, ROLLOUTS_FILE

# TensorBoard tags of curve.csv's columns, at step = epoch: train/<x> and held/<x> for train_<x> / held_<x>
TB_GROUPS = [("train", ("train_",)), ("held", ("held_",)), ("perf", ("windows_per_s", "epoch_s", "skipped_batches")),
             ("schedule", ("lr",))]


def _model(opts: Opts) -> str:
    return opts["model"] or DISH


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    model = _model(opts)
    needs = [Need("rollouts", opts["rollouts"] or ArtifactKey(cfg.run, iteration, "collect-rollouts"), "collect-rollouts")]
    if opts.get("init"):
        needs.append(Need("warm_start", opts["init"], "fit-latent"))
    elif cfg.fit_latent.warm_start and iteration >= 2:
        needs.append(Need("warm_start", ArtifactKey(cfg.run, iteration - 1, "fit-latent", model), "fit-latent",
                          remedy=f"the warm start of iteration {iteration} needs it (fit it first, or "
                                 "--set fit_latent.warm_start=false)"))
    return needs


def _prepare(ctx: Ctx) -> Prepared:
    fc = override(ctx.cfg.fit_latent, {"model": _model(ctx.opts), "seed": ctx.seed, "device": ctx.device}, "fit_latent")
    ctx.state["fit"] = fc
    config: dict[str, Any] = {"fit_latent": identity_dump(fc),
              "held_out_split": "by episode, seed of 'fit-latent-split' (the same for every model kind)"}
    return Prepared(config, [a for a in ctx.found.values() if a is not None])


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    from dishctl.latent.curve_csv import write_curve_csv
    from dishctl.latent.io import load_model
    from dishctl.latent.plots import plot_curve, plot_rollouts
    from dishctl.latent.quality import quality_report
    from dishctl.latent.rollouts import read_episodes, read_windows
    from dishctl.latent.train import fit

    fc = ctx.state["fit"]
    model = fc.model
    roll, prev = ctx.input("rollouts"), ctx.found.get("warm_start")
    ws = read_windows(roll.file(ROLLOUTS_FILE), K=fc.apiae.K)
    # one held-out split for every model kind, so DISH and the baselines are judged on the same episodes
    split_seed = ctx.cfg.stage_seed("fit-latent-split", ctx.iteration)
    train, held = ws.split_by_episode(fc.holdout_fraction, np.random.default_rng(split_seed))
    if len(held) == 0:
        held = train
    init = load_model(prev.file(MODEL_FILE), expect_kind=model) if prev is not None else None
    held_eps = sorted(set(held.episode.tolist()))
    episodes = read_episodes(roll.file(ROLLOUTS_FILE), held_eps)
    path_loss = fc.path_loss is not None
    train_eps = read_episodes(roll.file(ROLLOUTS_FILE), sorted(set(train.episode.tolist()))) if path_loss else None
    with tensorboard_scalars(w, ctx.progress, "epoch", TB_GROUPS, strip_prefix=True) as scalars:
        res = fit(train, held, fc, progress=ctx.progress, checkpoint=w.dir / "train_state.pt", model=init,
                  scalars=scalars, episodes=episodes if fc.open_loop_every is not None or path_loss else None,
                  train_episodes=train_eps)
    res.model.save(w.dir / MODEL_FILE)
    write_curve_csv(res.curve, w.dir / "curve.csv")
    plot_curve(res.curve, w.dir / "curve.png", title=f"fit-latent {model}: {roll.id}")
    h_max = float(roll.manifest.get("config", {}).get("collect", {}).get("commands", {}).get("h_max", 1.5))
    quality = quality_report(res.model, episodes, fc.open_loop_history or fc.apiae.K, fc.gait_hz, seed=fc.seed,
                             figure=w.dir / "latent.png", h_range=h_max, n_particles=fc.quality_particles,
                             title=f"{model}: held-out latent trajectories ({len(episodes)} episodes)")
    yaw = plot_rollouts(res.model, held, w.dir / "rollouts.png", fc.plot_h, seconds=fc.plot_seconds,
                        n_starts=fc.plot_rollouts, seed=fc.seed)
    w.metrics.update(res.metrics)
    w.metrics.update(quality)
    w.metrics.update(yaw)
    if prev is not None:
        w.metrics["warm_start"] = prev.id
    (w.dir / "MODEL_CARD.md").write_text(_model_card(w.key.id, roll, ws, fc, res, w.metrics, prev))
    w.extra.update({"rollouts": roll.id, "policy": roll.manifest.get("extra", {}).get("policy"),
                    "feature_set": ws.meta.feature_set, "held_out_episodes": held_eps,
                    "warm_start": prev.id if prev is not None else None})
    return _summary(w.metrics, fc, w.final / MODEL_FILE)


def _first_pass(m: dict[str, Any], R: int, note: str = "") -> str:
    """The first pass's held-out ELBO, as a clause; '' at R = 1, where it is the ELBO itself."""
    return f" ({m['held_elbo_first_pass']:.2f} at R = 1{note})" if R != 1 else ""


def _at_r4(m: dict[str, Any]) -> str:
    """The held-out ELBO at the paper's R = 4 of a fit run at fewer passes, as a clause ('' otherwise)."""
    return (f"; {m['held_elbo_r4']:.2f} at R = 4, the adaptations run at evaluation"
            if "held_elbo_r4" in m else "")


def _summary(m: dict[str, Any], fc: Any, model_path: Any) -> list[Any]:
    lines = [f"model: {model_path}",
             f"{m['epochs']} epochs (stopped by {m['stopped']}, best at {m['best_epoch']}); held-out recon RMS "
             f"{m['held_recon_rms']:.3f} (fraction of feature std), {m['held_recon_rms_raw']:.4f} raw; "
             f"median {m['windows_per_s_median']:.0f} windows/s"]
    if "held_elbo" in m:
        lines.append(f"held-out ELBO {m['held_elbo']:.2f} nats/window at R = {fc.apiae.R}"
                     f"{_first_pass(m, fc.apiae.R)}{_at_r4(m)}{_tempered(fc)}")
    if "held_path_mse" in m:
        pl = fc.path_loss
        lines.append(f"objective: -ELBO + {pl.weight:g} x path MSE; held-out path MSE {m['held_path_mse']:.4f} m^2, "
                     f"RMS at {pl.horizon_s:g} s {m['held_path_rms_end']:.3f} m")
    errs = [f"{h}: {m[f'root_err_{h}']:.3f} m (floor {m[f'floor_root_err_{h}']:.3f})" for h in ("1s", "5s")
            if f"root_err_{h}" in m]
    if errs:
        lines.append("open-loop root error on held-out episodes, " + "; ".join(errs))
    return lines


_MODEL_OPTION = Option("model", "--model", DISH, "Internal model: " + MODELS.help() + ".")

STAGE = Stage(
    name="fit-latent", section="fit_latent",
    variant_option=(_MODEL_OPTION.flag, _MODEL_OPTION.default),
    summary="Fit the internal model (APIAE latent SDE, or an ablation baseline) on collected rollouts.",
    key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "fit-latent", _model(o)),
    inputs=_inputs, prepare=_prepare, body=_body, seed_name=lambda o: f"fit-latent-{_model(o)}",
    options=(
        _MODEL_OPTION,
        Option("rollouts", "--rollouts", help="collect-rollouts artifact id (default: this iteration's)."),
        Option("init", "--init", help="fit-latent artifact id to warm-start from, at any iteration (default: "
               "iteration l-1's model at l >= 2 with fit_latent.warm_start, else a fresh initialisation); "
               "its weights and feature normalisation are the start, the config's objective is what is fitted."),
    ),
    pipeline=lambda cfg, L: [(l, {"model": m}) for l in range(1, L + 1) for m in cfg.pipeline.fitted(l)],
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    return run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)


def _tempered(fc: Any) -> str:
    """How to read the ELBO of a fit whose likelihood is weighted (apiae.likelihood_weight or
    apiae.root_motion_weight off 1)."""
    if fc.model != DISH:
        return ""
    notes = []
    if fc.apiae.likelihood_weight != 1.0:
        notes.append(f"likelihood weighted by {fc.apiae.likelihood_weight:g}")
    if fc.apiae.root_motion_weight != 1.0:
        notes.append(f"root-motion terms weighted by {fc.apiae.root_motion_weight:g}")
    return f" ({'; '.join(notes)}: not comparable with an unweighted ELBO)" if notes else ""


def _model_card(aid: str, roll: Artifact, ws: Any, fc: Any, res: Any, m: dict[str, Any], prev: Artifact | None) -> str:
    lines = [
        f"# internal model: {aid}",
        "",
        f"Kind `{fc.model}` ({f'APIAE latent SDE, n_z = {fc.apiae.n_z}' if fc.model == DISH else 'ablation baseline'}), "
        f"fitted by `dishctl fit-latent --model {fc.model}` on the rollouts `{roll.id}` "
        f"(policy: {roll.manifest.get('extra', {}).get('policy')}).",
        "",
        f"- data: feature set `{ws.meta.feature_set}` (n_x = {ws.meta.n_x}), {m['train_windows']} training / "
        f"{m['held_windows']} held-out windows of K = {ws.K} steps at dt = {ws.dt} s (held-out = whole episodes)",
        f"- training: {m['epochs']} epochs (stopped by {m['stopped']}; best held-out "
        f"{'objective' if fc.select_on == 'objective' else 'open-loop root error at 5 s'} at epoch "
        f"{m['best_epoch']}, whose weights these are), batch {fc.batch_size}, Adam lr {fc.lr} "
        f"({fc.lr_schedule} schedule, final {m['lr_final']:.2g}), early stopping after {fc.early_stop_patience} "
        f"evaluations without a {fc.early_stop_min_delta:g} relative improvement"
        + (f" (or {fc.early_stop_min_delta_abs:g} absolute, the smaller)" if fc.early_stop_min_delta_abs else "")
        + ", median "
        f"{m['windows_per_s_median']:.0f} windows/s"
        + (f"; warm start from `{prev.id}`" if prev is not None else "; fresh initialisation"),
        f"- held-out reconstruction RMS: {m['held_recon_rms']:.4f} of the feature std ({m['held_recon_rms_raw']:.4f} raw)",
    ]
    if "held_elbo" in m:
        lines.append(f"- held-out ELBO: {m['held_elbo']:.2f} nats/window at R = {fc.apiae.R}"
                     f"{_first_pass(m, fc.apiae.R, ', the first pass')}{_at_r4(m)}{_tempered(fc)}")
    pl = fc.path_loss
    if pl is not None:
        lines.append(f"- objective 'elbo+path': minus the ELBO plus {pl.weight:g} nats per m^2 of the open-loop path MSE "
                     f"over {pl.horizon_s:g} s ({pl.starts} training starts per step, every "
                     f"{pl.start_every_s:g} s of the episodes; `dishctl.latent.pathloss`), not the paper's ELBO "
                     f"alone; held-out path MSE {m['held_path_mse']:.4f} m^2, RMS error at {pl.horizon_s:g} s "
                     f"{m['held_path_rms_end']:.3f} m (the loss's deterministic inference)")
    for h in ("1s", "5s"):
        if f"root_err_{h}" in m:
            lines.append(f"- open-loop root-position error after {h[:-1]} s on held-out episodes: {m[f'root_err_{h}']:.3f} m "
                         f"over {m[f'root_err_{h}_n']} starts (integrating the recorded root-motion features: "
                         f"{m[f'floor_root_err_{h}']:.3f} m); inferred from K frames, rolled out under the recorded "
                         f"{'commands' if res.model.control == 'h' else 'actions'}")
    shares = [(k[len("gait_share@"):], v, m.get(f"peak_hz@{k[len('gait_share@'):]}")) for k, v in m.items()
              if k.startswith("gait_share@")]
    if shares:
        lines.append(f"- latent structure (share of the held-out latent trajectory's variance within 0.2 Hz of the "
                     f"gait frequency {fc.gait_hz:.3f} Hz or its harmonic; spectral peak): "
                     + ", ".join(f"{b}: {v:.2f} (peak {p:.2f} Hz)" for b, v, p in shares))
    lines += [
        "- files: model.pt (tensor-only; `dishctl.latent.io.load_model`), curve.csv/.png (training curve), "
        "latent.png (held-out latent trajectories coloured by h, two views), rollouts.png (open-loop root paths "
        "coloured by h), train_state.pt (resume state)",
        "",
    ]
    return "\n".join(lines)
