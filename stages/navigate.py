"""`dishctl navigate`: reach a map's goal by planning commands with the internal model.

Reads: a map YAML (`--map`, bare names resolve against configs/maps/), <run>/iter-<l>/imitate and
<run>/iter-<l>/fit-latent-<model> (or the artifacts `--policy` and `--model-artifact` name, of any run: read as
inputs, never written, so a scratch run can plan with the shipped reference's policy and model).
Everything is validated before any simulation starts.
Writes: <run>/iter-<l>/navigate-<map>-<planner>-<model>[-geodesic]/ with metrics.json, episodes.csv, the
top-down plot navigate.png and, with --video, navigate.mp4.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from dishctl._base import identity_dump
from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.errors import ConfigError
from dishctl.planning.config import GOAL_DISTANCES, NavigateConfig
from dishctl.registry import DISH, MODELS, PARTICLE, PLANNERS
from dishctl.store import ArtifactKey, ArtifactStore, StageWriter
from stages._common import Ctx, Need, Option, Opts, Prepared, Stage, StageResult, env_identity, no_progress, run_stage
from stages._inputs import (
    check_model_features,
    env_config,
    load_internal_model,
    model_file,
    policy_act,
    policy_need,
    policy_ref,
)


def _navigate_config(cfg: RunConfig, opts: Opts, seed: int | None = None, device: str | None = None) -> NavigateConfig:
    """`navigate` with the command's --map, --model, --planner, --video (and the stage's seed and device)."""
    planner, goal = opts["planner"], opts.get("goal")
    nc = cfg.navigate
    if goal and goal not in GOAL_DISTANCES:
        raise ConfigError(f"--goal {goal!r}: not a goal distance; known: {', '.join(GOAL_DISTANCES)}")
    if goal and goal != nc.goal_distance.kind:  # another registered kind, at its own defaults
        nc = nc.model_copy(update={"goal_distance": GOAL_DISTANCES[goal]()})
    return override(nc, {
        "map": opts["map_name"], "model": opts["model"], "seed": seed, "video": True if opts["video"] else None,
        "planner_kind": PLANNERS.canonical(planner) if planner else None, "planner.device": device,
    }, "navigate")


def _key(cfg: RunConfig, iteration: int, opts: Opts) -> ArtifactKey:
    from dishctl.planning.maps import load_map

    nc = _navigate_config(cfg, opts)
    # the paper's reward keeps the plain name; the geodesic goal distance (an option) is its own artifact beside it
    reward = "" if nc.goal_distance.kind == "euclidean" else f"-{nc.goal_distance.kind}"
    return ArtifactKey(cfg.run, iteration, "navigate", variant=f"{load_map(nc.map).name}-{nc.planner_kind}-{nc.model}{reward}")


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    from dishctl.planning.maps import load_map

    nc = _navigate_config(cfg, opts)
    load_map(nc.map)  # a bad map fails first, before any artifact is looked up
    need = policy_need(cfg.run, iteration, opts["policy"])
    # the model artifact of another run enters the identity through the inputs (its id and digest)
    model = opts["model_artifact"] or ArtifactKey(cfg.run, iteration, "fit-latent", nc.model)
    return ([need] if need is not None else []) + [Need("model", model, "fit-latent")]




def _prepare(ctx: Ctx) -> Prepared:
    """Bad input fails here, before any simulation: the map, the policy, the model and its kind."""
    from dishctl.planning.maps import load_map

    nc = _navigate_config(ctx.cfg, ctx.opts, ctx.seed, ctx.device)
    spec = load_map(nc.map)
    p_art = ctx.found.get(f"policy@{ctx.iteration}")
    m_art = ctx.input("model")
    ctx.state.update(navigate=nc, map=spec, act=policy_act(ctx.opts["policy"], p_art),
                     model=check_model_features(ctx.cfg, load_internal_model(m_art, nc.model, ctx.device), m_art.id),
                     model_file=str(model_file(m_art)), policy_ref=policy_ref(ctx.opts["policy"], p_art))
    # the map is identified by what it resolves to (its name; its content is hashed below), not the
    # string typed: `--map bugtrap.yaml` and `--map bugtrap` are the same stage config
    return Prepared({"navigate": {**identity_dump(nc), "map": spec.name}, "map": spec.model_dump(mode="json"),
                     "env": env_identity(ctx.cfg), "policy": ctx.opts["policy"]},
                    ([p_art] if p_art is not None else []) + [m_art])


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    from dishctl.planning.navigate import humanoid_navigation_workers, summarise, write_report
    from dishctl.planning.workers import HumanoidSetup

    nc, spec = ctx.state["navigate"], ctx.state["map"]
    # each worker (or this process: navigate.workers = 1, one episode, or --video) builds the env, policy and model from their files
    setup = HumanoidSetup(env_config(ctx.cfg, spec.time_limit).model_dump(mode="json"),
                          {nc.model: (ctx.state["model_file"], nc.model)}, {nc.model: ctx.state["policy_ref"]}, ctx.device)
    rows, results, frames = humanoid_navigation_workers(setup, spec, nc, video=nc.video,
                                                        progress=lambda d, t, desc: ctx.progress(d, t, desc))
    write_report(rows, results, spec, w.dir, f"{spec.name}: {nc.model}, {nc.planner_kind} planner")
    if nc.video and frames:
        from dishctl.rl.playback import write_video

        write_video(frames, w.dir / "navigate.mp4", fps=nc.video_fps)
    w.metrics.update(summarise(rows))
    return [f"plot: {w.final / 'navigate.png'}"]


def _copy_video(res: StageResult, video: str | Path | None) -> StageResult:
    """`--video <file>.mp4`: a copy of the artifact's video there as well."""
    mp4 = res.artifact.path / "navigate.mp4"
    if video and mp4.is_file():
        target = Path(video)
        if target.suffix.lower() == ".mp4" and target.resolve() != mp4.resolve():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(mp4, target)
            res.summary.setdefault("lines", []).append(f"video: {target}")
        else:
            res.summary.setdefault("lines", []).append(f"video: {mp4}")
    return res


def _pipeline_steps(cfg: RunConfig, L: int) -> list[tuple[int, Opts]]:
    """Every `pipeline.navigate` entry at every iteration, with each navigating model that iteration fits."""
    pc = cfg.pipeline
    return [(l, {"map_name": n.map, "planner": p, "model": m, "goal": g})
            for l in range(1, L + 1) for n in pc.navigate
            for m in pc.fitted(l) if m in pc.navigate_models for p in n.planners for g in n.goals]


STAGE = Stage(
    name="navigate", section="navigate",
    variant_option=("--map", "bugtrap"),
    summary="Navigate a map (bug trap, clutter) by planning commands in latent space; no retraining.",
    key=_key, inputs=_inputs, prepare=_prepare, body=_body, seed_name=lambda o: "navigate",
    options=(
        Option("map_name", "--map", "bugtrap", "Map YAML; bare names resolve against configs/maps/."),
        Option("planner", "--planner", PARTICLE, "Planner: " + PLANNERS.help() + "."),
        Option("model", "--model", DISH, "Internal model to plan with: " + MODELS.choices() + "."),
        Option("goal", "--goal", None, "Goal distance of the reward: " + ", ".join(GOAL_DISTANCES)
               + " (default: the profile's navigate.goal_distance; another kind at its own defaults)."),
        Option("video", "--video", None, "Also render an mp4 with pybullet's camera.", Path),
        Option("policy", "--policy", help="Policy: an imitate artifact id or deepmimic:<name> (default: this iteration's)."),
        Option("model_artifact", "--model-artifact",
               help="Internal model: a fit-latent artifact id of --model's kind, of any run (default: this iteration's)."),
    ),
    pipeline=lambda cfg, L: _pipeline_steps(cfg, L),
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    res = run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
    return _copy_video(res, opts.get("video"))
