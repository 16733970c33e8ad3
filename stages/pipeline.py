"""`dishctl pipeline`: the L-iteration DISH loop (paper Algorithm 2), planned from the declared stages.

Every declared stage says where it runs in the loop (`Stage.pipeline`: imitate, collect-rollouts and
fit-latent per model at every l = 1..L; evaluate and navigate per map at L) and what it reads
(`Stage.inputs`); the plan is those steps in dependency order, earlier iterations first:

    for l in 1..L:  imitate(l) -> collect-rollouts(l) -> fit-latent(l, model) for each model
    then:           evaluate(L), navigate(L, map) for each map

imitate(l >= 2) warm-starts from imitate(l-1) and takes its commands h from the planner on
fit-latent(l-1, command_planner.model), so both are its inputs: a change anywhere in iteration 1
reruns the stages of iteration 2 that depend on it, and nothing else. A new stage module with a
`STAGE` joins the plan where its inputs put it.

Each step is skipped as "up to date" when its artifact exists with the same config and inputs,
so rerunning the pipeline after an interruption resumes where it stopped; a step that runs says why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from dishctl.config import RunConfig
from dishctl.errors import ArtifactError, ConfigError, DataError, Unfinished
from dishctl.store import ArtifactStore
from stages._common import Opts, ProgressFn, Stage, StageResult, all_stages, make_ctx, no_progress, prepare, run_stage, status
from stages._estimate import Estimate, estimate, measured_rates


@dataclass(frozen=True)
class Step:
    """One planned stage run."""

    stage: Stage
    iteration: int
    opts: Opts

    @property
    def label(self) -> str:
        words = self.stage.label(self.opts)
        return f"{self.stage.name}{' ' + words if words else ''} (iter {self.iteration})"


def plan(cfg: RunConfig, stages: dict[str, Stage] | None = None) -> list[Step]:
    """The pipeline's steps for L = cfg.iterations, each after the steps making its inputs
    (ties: earlier iteration first, then the order the stages are declared in)."""
    stages = all_stages() if stages is None else stages
    steps = [Step(st, l, dict(o)) for st in stages.values() if st.pipeline is not None
             for l, o in st.pipeline(cfg, cfg.iterations)]
    made = {_key_id(cfg, s): i for i, s in enumerate(steps)}
    deps = [{made[n] for n in _input_ids(cfg, s) if n in made} - {i} for i, s in enumerate(steps)]
    rank = sorted(range(len(steps)), key=lambda i: (steps[i].iteration, i))
    order: list[int] = []
    while len(order) < len(steps):
        ready = next((i for i in rank if i not in order and deps[i] <= set(order)), None)
        if ready is None:
            raise ConfigError("pipeline: the declared stages' inputs form a cycle: "
                              + ", ".join(steps[i].label for i in rank if i not in order))
        order.append(ready)
    return [steps[i] for i in order]


def _key_id(cfg: RunConfig, step: Step) -> str:
    return step.stage.key(cfg, step.iteration, step.stage.opts(step.opts)).id


def _input_ids(cfg: RunConfig, step: Step) -> list[str]:
    return [n.id for n in step.stage.inputs(cfg, step.iteration, step.stage.opts(step.opts))]


def planned_steps(cfg: RunConfig) -> list[tuple[str, str, int, Opts]]:
    """(label, stage name, iteration, options) in the order the pipeline runs them."""
    return [(s.label, s.stage.name, s.iteration, s.opts) for s in plan(cfg)]


def dry_run(cfg: RunConfig, store: ArtifactStore) -> list[tuple[str, str, Estimate | None]]:
    """(label, what it would do, estimated time) per step without running anything: 'up to date', 'run:
    <why>' (which config keys or inputs changed, or 'new'), or 'after <id>' when an earlier step remakes
    one of its inputs, or 'blocked: <error>' when an input is missing that no step makes. The estimate
    is the step's work over this machine's measured rate (`stages._estimate`); None when up to date."""
    out: list[tuple[str, str, Estimate | None]] = []
    remade: set[str] = set()
    rates = measured_rates(store)
    for step in plan(cfg):
        key = _key_id(cfg, step)
        opts = step.stage.opts(step.opts)
        guess = estimate(cfg, step.stage.name, step.iteration, opts, rates)
        waits = [i for i in _input_ids(cfg, step) if i in remade]
        if waits:
            out.append((step.label, f"run: after {', '.join(waits)} (remade by an earlier step)", guess))
            remade.add(key)
            continue
        ctx = make_ctx(step.stage, cfg, store, step.iteration, step.opts)
        try:
            done, why = status(ctx, prepare(ctx))
        except (ArtifactError, DataError) as exc:
            out.append((step.label, f"blocked: {exc}", guess))
            remade.add(key)
            continue
        if done is not None and step.stage.finished(ctx, done):
            out.append((step.label, "up to date", None))
        else:
            if done is not None:  # extended (imitate asked for more samples): only the rest is left
                guess = estimate(cfg, step.stage.name, step.iteration, opts, rates, previous=done)
            out.append((step.label, f"run: {why or 'extends the finished artifact'}", guess))
            remade.add(key)
    return out


def run_pipeline(cfg: RunConfig, store: ArtifactStore, *, force: bool = False, progress: ProgressFn = no_progress,
                 on_stage: Callable[[str, StageResult], None] | None = None,
                 on_start: Callable[[str], None] | None = None) -> list[StageResult]:
    """Run the plan's steps in order. A step that ends unfinished (imitate stopped by its time box,
    `imitate.max_wall_s`, short of `total_samples`) ends the pipeline there, so nothing downstream is
    made from a policy that is still training: the next call extends it and goes on."""
    results = []
    for step in plan(cfg):
        if on_start:
            on_start(step.label)
        res = run_stage(step.stage, cfg, store, iteration=step.iteration, force=force, progress=progress, **step.opts)
        results.append(res)
        if on_stage:
            on_stage(step.label, res)
        ctx = make_ctx(step.stage, cfg, store, step.iteration, step.opts)
        prepare(ctx)
        if not step.stage.finished(ctx, res.artifact):
            raise Unfinished(f"pipeline: {step.label} stopped unfinished ({res.artifact.id}: "
                             f"{step.stage.replace_reason(ctx, res.artifact)}); rerun the same command to go on")
    return results
