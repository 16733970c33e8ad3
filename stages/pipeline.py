"""`dishctl pipeline`: the L-iteration DISH loop (paper Algorithm 2) as the same stage calls.

    for l in 1..L:  imitate(l) -> collect-rollouts(l) -> fit-latent(l, model) for each model
    then:           evaluate(L), navigate(L, map) for each map

imitate(l >= 2) warm-starts from imitate(l-1) and takes its commands h from the planner on
fit-latent(l-1, command_planner.model), so both are its inputs: a change anywhere in iteration 1
reruns the stages of iteration 2 that depend on it, and nothing else. evaluate(L) has one row per
(model, iteration 1..L): DISH and DISH+ side by side.

Each stage is skipped as "up to date" when its artifact exists with the same config and inputs,
so rerunning the pipeline after an interruption resumes where it stopped. A stage that is not
built yet stops the pipeline with its own message and a non-zero exit.
"""

from __future__ import annotations

from typing import Any, Callable

from stages._common import StageResult, load_stage, no_progress


def planned_steps(cfg: Any) -> list[tuple[str, str, int, dict[str, Any]]]:
    """(label, stage module, iteration, options) in the order the pipeline runs them."""
    steps: list[tuple[str, str, int, dict[str, Any]]] = []
    L = cfg.iterations
    for l in range(1, L + 1):
        steps.append((f"imitate (iter {l})", "imitate", l, {}))
        steps.append((f"collect-rollouts (iter {l})", "collect_rollouts", l, {}))
        for m in cfg.pipeline.models:
            steps.append((f"fit-latent {m} (iter {l})", "fit_latent", l, {"model": m}))
    if cfg.pipeline.evaluate:
        steps.append((f"evaluate (iter {L})", "evaluate", L, {}))
    for mp in cfg.pipeline.maps:
        steps.append((f"navigate {mp} (iter {L})", "navigate", L, {"map_name": mp}))
    return steps


def run_pipeline(cfg: Any, store: Any, *, force: bool = False, progress=no_progress,
                 on_stage: Callable[[str, StageResult], None] | None = None,
                 on_start: Callable[[str], None] | None = None) -> list[StageResult]:
    results = []
    for label, module, l, opts in planned_steps(cfg):
        if on_start:
            on_start(label)
        res = load_stage(module).run(cfg, store, iteration=l, force=force, progress=progress, **opts)
        results.append(res)
        if on_stage:
            on_stage(label, res)
    return results
