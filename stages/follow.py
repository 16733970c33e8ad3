"""`dishctl follow`: trajectory following of a user's path, with any internal model and iteration.

Reads: a path file (`--path`, YAML or CSV; bare names resolve against configs/paths/), optionally a
map (`--map`, bare names against configs/maps/) the path lies in, <run>/iter-<l>/imitate (or
`--policy`) and <run>/iter-<l>/fit-latent-<model>. The path is checked against the walker's
turning radii and the map before any simulation: what it cannot follow is one line, what is only
hard a warning. The episodes, planner and metrics are evaluate's (Table Comp1): ref-true,
cross-track, pace, plan-ref, plan-true (whole horizon and executed segment), recon, falls.
Writes: <run>/iter-<l>/follow-<path>[-<map>]-<model>/ with metrics.json, episodes.csv and follow.png.
"""

from __future__ import annotations

from typing import Any

from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.planning.follow_config import FollowConfig
from dishctl.registry import MODELS
from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter
from stages._common import Ctx, Need, Option, Opts, Prepared, Stage, StageResult, env_identity, no_progress, note, run_stage
from stages._inputs import check_model_features, load_internal_model, make_env, policy_act, policy_need


def _follow_config(cfg: RunConfig, opts: Opts, seed: int | None = None) -> FollowConfig:
    """`follow` with the command's --path, --map, --model (and the stage's seed)."""
    return override(cfg.follow, {"path": opts["path"], "map": opts["map_name"], "model": opts["model"], "seed": seed}, "follow")


def _key(cfg: RunConfig, iteration: int, opts: Opts) -> ArtifactKey:
    from dishctl.planning.maps import load_map
    from dishctl.planning.paths import load_path

    fc = _follow_config(cfg, opts)
    where = f"-{load_map(fc.map).name}" if fc.map else ""
    return ArtifactKey(cfg.run, iteration, "follow", variant=f"{load_path(fc.path).name}{where}-{fc.model}")


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    fc = _follow_config(cfg, opts)
    _load_checked(fc)  # a bad or infeasible path fails first, before any artifact is looked up
    need = policy_need(cfg.run, iteration, opts["policy"])
    return ([need] if need is not None else []) + [
        Need("model", ArtifactKey(cfg.run, iteration, "fit-latent", fc.model), "fit-latent")]


def _load_checked(fc: FollowConfig) -> tuple[Any, Any, list[str]]:
    """(path, map or None, warnings); `ConfigError` for a bad file, `InfeasibleError` for a path the
    walker cannot follow."""
    from dishctl.planning.maps import load_map
    from dishctl.planning.paths import check_path, load_path, resolve_path_file

    spec = load_path(fc.path)
    world = load_map(fc.map) if fc.map else None
    return spec, world, check_path(spec, fc.walker, str(resolve_path_file(fc.path)), world)


def _prepare(ctx: Ctx) -> Prepared:
    """Bad input fails here, before any simulation: the path, the map, the policy, the model."""
    fc = _follow_config(ctx.cfg, ctx.opts, ctx.seed)
    ev = override(ctx.cfg.evaluate, {"planner.device": ctx.device}, "evaluate")
    spec, world, warnings = _load_checked(fc)
    p_art = ctx.found.get(f"policy@{ctx.iteration}")
    m_art = ctx.input("model")
    ctx.state.update(follow=fc, evaluate=ev, path=spec, map=world, warnings=warnings,
                     act=policy_act(ctx.opts["policy"], p_art),
                     model=check_model_features(ctx.cfg, load_internal_model(m_art, fc.model, ctx.device), m_art.id))
    for w in warnings:
        note(ctx.progress, f"warning: {w}")
    # the path and the map are identified by their content, not by the string typed
    protocol = {k: ev.model_dump(mode="json")[k] for k in ("planner", "controller", "lead_in_s", "recon_window")}
    return Prepared({"follow": {**fc.model_dump(mode="json"), "path": spec.name, "map": world.name if world else None},
                     "path": spec.model_dump(mode="json"), "map": world.model_dump(mode="json") if world else None,
                     "evaluate": protocol, "env": env_identity(ctx.cfg), "policy": ctx.opts["policy"]},
                    ([p_art] if p_art is not None else []) + [m_art])


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    import torch

    from dishctl.planning.follow import humanoid_path_following, manifest_metrics, write_report

    fc, ev, spec, world = ctx.state["follow"], ctx.state["evaluate"], ctx.state["path"], ctx.state["map"]
    torch.set_num_threads(fc.num_threads)
    seconds = (fc.episode_s or 0.0) + ev.lead_in_s + fc.speed_probe_s
    if fc.episode_s is None:  # the whole path: its duration at the slowest pace it may be run at
        from dishctl.planning.follow import reference_speed
        from dishctl.planning.paths import reference

        speed, _ = reference_speed(spec, fc)
        seconds += reference(spec, speed or 0.5 * fc.walker.speed)[1]
    env = make_env(ctx.cfg, seconds)
    try:
        report = humanoid_path_following(ctx.state["model"], fc.model, env, ctx.state["act"], spec, fc, ev, world,
                                         iteration=ctx.iteration,
                                         progress=lambda d, t, desc: ctx.progress(d, t, "follow", episode=desc))
    finally:
        env.close()
    report.warnings = ctx.state["warnings"] + report.warnings
    title = f"{spec.name}: {fc.model} (iteration {ctx.iteration})" + (f" in {world.name}" if world else "")
    write_report(report, w.dir, world, plots=fc.plots, title=title)
    w.metrics.update(manifest_metrics(report))
    lines: list[Any] = [follow_table(w.metrics, title)]
    at = "its times" if report.speed is None else f"{report.speed:.2f} m/s ({report.speed_source})"
    lines.append(f"reference: {spec.name}, {report.duration:.1f} s at {at}; pace = walked length / the reference's")
    lines += [f"warning: {x}" for x in report.warnings]
    if fc.plots:
        lines.append(f"plot: {w.final / 'follow.png'}")
    return lines


def _reused(ctx: Ctx, art: Artifact) -> list[Any]:
    return [follow_table(art.metrics, art.id)] + [f"warning: {x}" for x in art.metrics.get("warnings", [])]


def follow_table(m: dict, title: str):
    """The Comp1 metrics of one path as a rich table (F: on the executed path of a run that fell)."""
    from rich.table import Table

    t = Table(title=f"{title}: RMS in metres over {m.get('episodes')} episodes (F = fell)")
    cols = [("ref_true", "ref-true"), ("ref_cross", "cross-track"), ("speed", "pace"), ("plan_ref", "plan-ref"),
            ("plan_true", "plan-true"), ("recon", "recon")]
    for _, label in cols:
        t.add_column(label, justify="right", no_wrap=True)
    t.add_column("falls", justify="right", no_wrap=True)
    cells = ["F" if m.get(k) is None and m.get("falls") else ("nan" if m.get(k) is None else f"{m[k]:.3f}") for k, _ in cols]
    t.add_row(*cells, f"{m.get('falls')}/{m.get('episodes')}")
    return t


STAGE = Stage(
    name="follow", section="follow",
    variant_option=("--path", "s_curve"),
    summary="Follow a path of your own (YAML or CSV waypoints) with the planner: Comp1's metrics and a plot.",
    key=_key, inputs=_inputs, prepare=_prepare, body=_body, reused=_reused, seed_name=lambda o: "follow",
    options=(
        Option("path", "--path", None, "Path file (YAML or CSV); bare names resolve against configs/paths/ (default follow.path)."),
        Option("map_name", "--map", None, "Map the path lies in (its frame and obstacles); bare names resolve against configs/maps/."),
        Option("model", "--model", None, "Internal model to plan with: " + MODELS.choices() + " (default follow.model)."),
        Option("policy", "--policy", help="Policy: an imitate artifact id or deepmimic:<name> (default: this iteration's)."),
    ),
    pipeline=lambda cfg, L: [(L, {"path": p}) for p in cfg.pipeline.paths],
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    return run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
