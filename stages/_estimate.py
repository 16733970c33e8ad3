"""How long each planned pipeline step takes on this machine: the step's amount of work, from the
profile, over this machine's measured rate, from the finished artifacts of the same stage in the
store (their manifests' `resources.wall_s` beside what they did); where the store has none yet, the
rate the reference chain measured on a 2-core machine (`FALLBACK`, named as such in the output).

Work per stage: imitate, PPO samples; collect-rollouts, control steps; fit-latent, one fit of its
model kind (capped by fit_latent.max_seconds); evaluate, simulated seconds of its episodes;
navigate, episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dishctl.config import RunConfig
from dishctl.store import ArtifactStore

#: units per second on the reference's 2-core machine (docs/results.md): PPO 860 samples/s, rollouts
#: 1,100 steps/s, a DISH fit ~58 min and a baseline's ~11 min, evaluation 0.19 s of wall per simulated
#: second (1024 particles at 1 Hz), navigation ~15 s an episode (1024 particles at 4 Hz)
FALLBACK: dict[str, float] = {"imitate": 860.0, "collect-rollouts": 1100.0, "fit-latent:dish": 1 / 3500.0,
                              "fit-latent": 1 / 660.0, "evaluate": 1 / 0.19, "navigate": 1 / 15.0}


@dataclass(frozen=True)
class Estimate:
    seconds: float
    measured: bool  # from this store's artifacts (else FALLBACK)


def _evaluate_units(ev: dict[str, Any]) -> float:
    rows = len(ev.get("models", [])) * len(ev.get("iterations") or [1, 2])
    return float(ev.get("episodes", 1)) * len(ev.get("tasks", [0, 1, 2])) * rows * (
        float(ev.get("episode_s", 10.0)) + float(ev.get("lead_in_s", 1.0)))


def _done_units(stage: str, m: dict[str, Any]) -> float | None:
    """What a finished artifact did, in its stage's units (None: unknown)."""
    metrics, config = m.get("metrics", {}), m.get("config", {})
    if stage == "imitate":
        # its own training wall (an extended artifact's manifest times the last call only)
        wall = float(metrics.get("wall_s") or 0.0)
        return float(metrics.get("samples", 0)) / wall if wall > 0 else None
    if stage == "collect-rollouts":
        return metrics.get("n_steps")
    if stage == "fit-latent":
        return 1.0
    if stage == "evaluate":
        comp = metrics.get("comp1") or {}
        comp = list(comp.values()) if isinstance(comp, dict) else comp
        ev = config.get("evaluate", {})
        return float(sum(r.get("episodes", 0) for r in comp)) * (float(ev.get("episode_s", 10.0))
                                                                   + float(ev.get("lead_in_s", 1.0))) or None
    if stage == "navigate":
        return metrics.get("episodes")
    return None


def measured_rates(store: ArtifactStore) -> dict[str, float]:
    """Units per second of each stage (fit-latent per model kind) over this store's finished artifacts
    that record their wall time."""
    done: dict[str, list[float]] = {}
    wall: dict[str, list[float]] = {}
    for aid, status, _ in store.iter_artifacts():
        if status != "complete":
            continue
        try:
            m = store.get(aid, check=False).manifest
        except Exception:  # an unreadable manifest is listed by `artifacts ls`, not estimated from
            continue
        stage = m.get("stage", "")
        key = f"{stage}:{m.get('variant')}" if stage == "fit-latent" else stage
        units = _done_units(stage, m)
        w = float(m.get("resources", {}).get("wall_s") or 0.0)
        if units is None or (stage != "imitate" and w <= 0):
            continue
        done.setdefault(key, []).append(float(units))
        wall.setdefault(key, []).append(1.0 if stage == "imitate" else w)  # imitate's units are a rate already
    return {k: sum(done[k]) / sum(wall[k]) for k in done if sum(wall[k]) > 0}


def _planned_units(cfg: RunConfig, stage: str, iteration: int, opts: dict[str, Any],
                   previous: Any | None) -> float | None:
    c = cfg.at_iteration(iteration)
    if stage == "imitate":
        have = int(previous.metrics.get("samples", 0)) if previous is not None else 0
        return max(c.imitate.total_samples - have, 0)
    if stage == "collect-rollouts":
        return c.collect.episodes * c.collect.episode_seconds * c.env.control_hz
    if stage == "fit-latent":
        return 1.0
    if stage == "evaluate":
        ev = c.evaluate.model_dump()
        ev["iterations"] = ev["iterations"] or list(range(1, iteration + 1))
        return _evaluate_units(ev)
    if stage == "navigate":
        return float(c.navigate.episodes)
    return None


def estimate(cfg: RunConfig, stage: str, iteration: int, opts: dict[str, Any], rates: dict[str, float],
             previous: Any | None = None) -> Estimate | None:
    """Seconds the step would take (None: a stage this module does not know)."""
    units = _planned_units(cfg, stage, iteration, opts, previous)
    if units is None:
        return None
    key = f"{stage}:{opts.get('model') or 'dish'}" if stage == "fit-latent" else stage
    rate, measured = rates.get(key), True
    if rate is None:
        rate, measured = FALLBACK.get(key, FALLBACK.get(stage)), False
    if not rate:
        return None
    seconds = units / rate
    if stage == "fit-latent":
        cap = cfg.at_iteration(iteration).fit_latent.max_seconds
        seconds = min(seconds, cap) if cap else seconds
    return Estimate(seconds, measured)


def hms(seconds: float) -> str:
    m = int(round(seconds / 60.0))
    return f"{m // 60} h {m % 60:02d} min" if m >= 60 else f"{m} min"


__all__: list[str] = ["Estimate", "FALLBACK", "estimate", "hms", "measured_rates"]
