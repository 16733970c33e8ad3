"""Trajectory following with the hierarchical controller (Sec. 4.2, Table Comp1 and App. Table Comp2).

For each internal model and each task (left / straight / right), episodes run the full
controller on the plant (the physics humanoid under pi(a|s,h), or any plant of controller.py):
the planner follows the task reference's horizontal root path with r_k = -|p_ref_k - p_k|^2,
replanning at 1 Hz. Per episode we measure (metres, RMS over time):

    ref_true   |p_ref(t) - p_true(t)| over the executed episode
    plan_ref   |p_plan_i(t_i + k dt) - p_ref(t_i + k dt)| over every plan i, k = 1..K_plan
    plan_true  |p_plan_i(t_i + k dt) - p_true(t_i + k dt)| where the executed path exists
    ref_cross  the cross-track part of ref_true: distance from p_true(t) to the reference path (its
               part within +-3 s of t), what steering can correct; the rest of ref_true is along the
               path, the walker early or late on the clip's own speed (h only steers)
    speed      executed path length over the reference's over the same time (1 = the clip's pace)
    plan_ref_seg, plan_true_seg
               plan_ref and plan_true over each plan's executed segment only, k = 1 .. 1 / (replan_hz
               dt) (the first second at 1 Hz): the other reading of the paper's "planned trajectory",
               the plans' executed parts joined into one. The paper does not say which it means; the
               table's plan_ref / plan_true (and the paper's targets as we hold them) are the whole-horizon ones
    recon      open-loop reconstruction of the model features along the episode: from the
               model's inferred state at the start of each window of W model steps, the model is
               stepped with the commands (or actions) that were applied and decoded; RMS over the
               window in units of the model's feature std (raw units for models without one)

'F' marks ref_true / plan_true of a cell in which the humanoid fell (paper: "not able to record
the true trajectory since the agent kept falling"); the numbers of the part before the fall are
kept in the JSON. Cells report mean and standard deviation over episodes.

Rows are (model, iteration): the same kind of internal model at DISH iteration l = 1 (DISH) and
l = 2 (DISH+), each driving its own iteration's policy, stand side by side, and every row carries
the paper's value of that cell (`PAPER_COMP1`, `PAPER_COMP2`; None = 'F' in the paper).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.planning.config import EvaluateConfig
from dishctl.planning.controller import EpisodeResult, HierarchicalController, Plant
from dishctl.planning.rewards import TrackingReward
from dishctl.planning.workers import HumanoidSetup
from dishctl.pool import SeededPool
from dishctl.registry import DISH, SAS, SHS, ZAZ, task_index

METRICS = ("recon", "ref_true", "plan_ref", "plan_true")
EXTRA_METRICS = ("ref_cross", "speed", "plan_ref_seg", "plan_true_seg")  # ours only: no paper value
CROSS_WINDOW_S = 3.0  # ref_cross looks for the nearest reference point within +-this of t
# make_plant(model key, task, seed) -> (plant, reference (R, 2), ref_dt[, history]): see `evaluate_following`
MakePlant = Callable[[Any, str, int], tuple]
FollowingJob = tuple[int, int, Any, str, int]  # (i, seed, model key, task, episode): `following_jobs`

# The paper's Table Comp1 (averages over the three tasks) and Table Comp2 (per task), metres;
# keyed by (model, iteration); None where the paper reports F (the humanoid kept falling).
PAPER_COMP1: dict[tuple[str, int], dict[str, float | None]] = {
    (DISH, 1): {"recon": 0.3820, "ref_true": 0.1638, "plan_ref": 0.1576, "plan_true": 0.0930},
    (DISH, 2): {"recon": 0.8414, "ref_true": 0.1452, "plan_ref": 0.1509, "plan_true": 0.1105},
    (SAS, 1): {"recon": 0.1289, "ref_true": None, "plan_ref": 0.1771, "plan_true": None},
    (SHS, 1): {"recon": 0.1393, "ref_true": 0.2226, "plan_ref": 0.1579, "plan_true": 0.2231},
    (ZAZ, 1): {"recon": 2.3351, "ref_true": None, "plan_ref": 0.2589, "plan_true": None},
}
_PaperRow = tuple[float | None, float | None, float | None]  # ref_true, plan_ref, plan_true
_PAPER_COMP2_BY_TASK: dict[tuple[str, int], dict[str, _PaperRow]] = {
    (DISH, 1): {"left": (0.1290, 0.1364, 0.0743), "straight": (0.2073, 0.1705, 0.1073), "right": (0.1550, 0.1661, 0.0974)},
    (DISH, 2): {"left": (0.1466, 0.1704, 0.1223), "straight": (0.1177, 0.1075, 0.1177), "right": (0.1711, 0.1747, 0.0988)},
    (SAS, 1): {"left": (None, 0.2474, None), "straight": (None, 0.0660, None), "right": (None, 0.2178, None)},
    (SHS, 1): {"left": (0.2525, 0.2036, 0.3167), "straight": (0.1385, 0.0561, 0.1280), "right": (0.2767, 0.2140, 0.2247)},
    (ZAZ, 1): {"left": (None, 0.2731, None), "straight": (None, 0.1994, None), "right": (None, 0.3044, None)},
}
PAPER_COMP2: dict[tuple[str, int, str], dict[str, float | None]] = {
    (m, it, task): dict(zip(("ref_true", "plan_ref", "plan_true"), v))
    for (m, it), per_task in _PAPER_COMP2_BY_TASK.items()
    for task, v in per_task.items()
}


def row_key(name: str | tuple[str, int]) -> tuple[str, int]:
    """(model, iteration) of a models-dict key: a bare name is iteration 1."""
    return (name, 1) if isinstance(name, str) else (str(name[0]), int(name[1]))


def row_label(model: str, iteration: int) -> str:
    """'dish/iter-2': the key of a (model, iteration) row in metrics and file names."""
    return f"{model}/iter-{iteration}"


def _interp_path(t_query: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Positions (M, 2) of the path p (T, 2) sampled at times t (T,), at times t_query (M,)."""
    return np.stack([np.interp(t_query, t, p[:, 0]), np.interp(t_query, t, p[:, 1])], axis=1)


def path_errors(res: EpisodeResult, ref: np.ndarray, ref_dt: float, model_dt: float,
                seg_steps: int | None = None) -> dict[str, float]:
    """ref_true, plan_ref, plan_true RMS [m] of one episode (see the module docstring); with seg_steps
    (model steps between two replannings) also plan_ref_seg / plan_true_seg over k <= seg_steps."""
    t_true, p_true = res.t, res.poses[:, :2]
    t_ref = np.arange(ref.shape[0]) * ref_dt
    d = _interp_path(t_true, t_ref, ref) - p_true
    out = {"ref_true": float(np.sqrt(np.mean(np.sum(d * d, axis=1))))}
    out["ref_cross"] = _cross_track_rms(t_true, p_true, t_ref, ref)
    # the reference over the executed time span [0, t_end]
    ref_len = _path_length(_interp_path(np.concatenate([t_ref[t_ref < t_true[-1]], t_true[-1:]]), t_ref, ref))
    out["speed"] = _path_length(p_true) / ref_len if ref_len > 1e-9 else float("nan")
    pts = plan_point_errors(res, ref, ref_dt, model_dt)
    for name in ("plan_ref", "plan_true"):
        kk, e2 = pts[name]
        out[name] = float(np.sqrt(np.mean(e2))) if e2.size else float("nan")
        if seg_steps is not None:
            m = kk <= seg_steps
            out[name + "_seg"] = float(np.sqrt(np.mean(e2[m]))) if m.any() else float("nan")
    return out


def plan_point_errors(res: EpisodeResult, ref: np.ndarray, ref_dt: float,
                      model_dt: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per planned point of every plan, (k, squared distance [m^2]): 'plan_ref' against the reference
    (every k), 'plan_true' against the executed path (the k whose time it reached)."""
    t_true, p_true = res.t, res.poses[:, :2]
    t_ref = np.arange(ref.shape[0]) * ref_dt
    e_ref, e_true, k_ref, k_true = [], [], [], []
    for pr in res.plans:
        K = pr.path.shape[0] - 1
        k = np.arange(1, K + 1)
        tk = pr.t + k * model_dt
        pk = pr.path[1:, :2]
        e_ref.append(np.sum((pk - _interp_path(tk, t_ref, ref)) ** 2, axis=1))
        k_ref.append(k)
        inside = tk <= t_true[-1] + 1e-9
        if inside.any():
            e_true.append(np.sum((pk[inside] - _interp_path(tk[inside], t_true, p_true)) ** 2, axis=1))
            k_true.append(k[inside])

    def cat(ks: list[np.ndarray], es: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return (np.concatenate(ks), np.concatenate(es)) if es else (np.zeros(0, int), np.zeros(0))

    return {"plan_ref": cat(k_ref, e_ref), "plan_true": cat(k_true, e_true)}


def segment_steps(cfg: EvaluateConfig, model_dt: float) -> int:
    """Model steps of a plan executed before the next replanning (the '_seg' metrics' k range)."""
    return max(1, int(round(1.0 / (cfg.controller.replan_hz * model_dt))))


def _path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _cross_track_rms(t_true: np.ndarray, p_true: np.ndarray, t_ref: np.ndarray, ref: np.ndarray,
                     window_s: float = CROSS_WINDOW_S) -> float:
    """RMS over t of the distance from p_true(t) to the reference polyline restricted to the
    segments whose times lie within +-window_s of t (so a path that loops back on itself is not
    matched to a part the walker is nowhere near in time)."""
    a, b = ref[:-1], ref[1:]  # segments (S, 2)
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    ta, tb = t_ref[:-1], t_ref[1:]
    sq = np.empty(len(t_true))
    for i, (t, p) in enumerate(zip(t_true, p_true)):
        m = (tb >= t - window_s) & (ta <= t + window_s)
        if not m.any():
            m = np.ones_like(m)
        s = np.clip(np.sum((p - a[m]) * ab[m], axis=1) / L2[m], 0.0, 1.0)
        q = a[m] + s[:, None] * ab[m]
        sq[i] = float(np.min(np.sum((q - p) ** 2, axis=1)))
    return float(np.sqrt(np.mean(sq)))


@torch.no_grad()
def reconstruction_rms(
    model: InternalModel,
    features: np.ndarray,
    controls: np.ndarray,
    window: int = 10,
    history: int = 10,
    n_particles: int = 64,
    generator: torch.Generator | None = None,
) -> float:
    """Open-loop reconstruction RMS of features (M, n_x) sampled every model step, driven by
    `controls` (M-1, n_u) (controls[j] applied from frame j to j+1); see the module docstring."""
    M = features.shape[0]
    if M < 2:
        return float("nan")
    x = torch.as_tensor(features, dtype=torch.float32)
    u = torch.as_tensor(controls, dtype=torch.float32).reshape(M - 1, -1)
    std = getattr(model, "x_std", None)
    scale = std if isinstance(std, torch.Tensor) and std.numel() == model.n_x else torch.ones(model.n_x)
    sq, n = 0.0, 0
    for j in range(0, M - 1, window):
        lo = max(0, j - history + 1)
        z = model.initial_state(x[lo : j + 1], n_particles, generator)  # (P, n_state)
        W = min(window, M - j)
        for k in range(W):
            if k > 0:
                z = model.step(z, u[j + k - 1].expand(z.shape[0], -1), None)
            e = (model.decode(z).mean(0) - x[j + k]) / scale
            sq += float((e * e).mean())
            n += 1
    return math.sqrt(sq / n)


@dataclass
class EpisodeMetrics:
    model: str
    task: str
    episode: int
    seed: int
    fell: bool
    fall_time: float | None
    duration: float
    recon: float
    ref_true: float
    plan_ref: float
    plan_true: float
    plan_seconds: float
    n_plans: int
    iteration: int = 1
    ref_cross: float = float("nan")
    speed: float = float("nan")
    plan_ref_seg: float = float("nan")
    plan_true_seg: float = float("nan")

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class EvaluationReport:
    """All episodes, plus the aggregated tables."""

    episodes: list[EpisodeMetrics]
    skipped: dict[str, str] = field(default_factory=dict)  # model -> why it was not evaluated
    results: dict[tuple[str, str, int, int], EpisodeResult] = field(default_factory=dict)  # (model, task, episode, iteration)

    def cell(self, model: str, task: str | None, iteration: int | None = None) -> dict:
        """Mean / std / falls of every metric over the episodes of (model, task) (of one
        iteration, or all), or over all tasks of the model when task is None (Table Comp1)."""
        rows = [e for e in self.episodes if e.model == model and (task is None or e.task == task)
                and (iteration is None or e.iteration == iteration)]
        out: dict = {"episodes": len(rows), "falls": int(sum(e.fell for e in rows))}
        for m in METRICS + EXTRA_METRICS:
            v = np.array([getattr(e, m) for e in rows], dtype=float)
            v = v[np.isfinite(v)]
            out[m] = float(v.mean()) if v.size else float("nan")
            out[m + "_std"] = float(v.std()) if v.size else float("nan")
        out["fell"] = out["falls"] > 0
        return out

    @property
    def models(self) -> list[str]:
        return list(dict.fromkeys(e.model for e in self.episodes))

    @property
    def rows(self) -> list[tuple[str, int]]:
        """(model, iteration) of every table row, in evaluation order."""
        return list(dict.fromkeys((e.model, e.iteration) for e in self.episodes))

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(e.task for e in self.episodes))

    def comp1(self) -> list[dict]:
        """Table Comp1 rows: per (model, iteration), averaged over the tasks, with the paper's values."""
        out = []
        for m, it in self.rows:
            paper = PAPER_COMP1.get((m, it), {})
            out.append({"model": m, "iteration": it, **self.cell(m, None, it),
                        **{f"paper_{k}": paper.get(k) for k in METRICS}, "in_paper": bool(paper)})
        return out

    def comp2(self) -> list[dict]:
        """Table Comp2 rows: per (model, iteration) and task, with the paper's values."""
        out = []
        for m, it in self.rows:
            for t in self.tasks:
                paper = PAPER_COMP2.get((m, it, t), {})
                out.append({"model": m, "iteration": it, "task": t, **self.cell(m, t, it),
                            **{f"paper_{k}": paper.get(k) for k in METRICS[1:]}, "in_paper": bool(paper)})
        return out


TRUE_PATH_METRICS = ("ref_true", "plan_true", "ref_cross", "speed", "plan_true_seg")  # on the executed path: F if it fell


def fmt_cell(row: dict, metric: str) -> str:
    """'mean ± std', or 'F' for a trajectory measured on the humanoid in a cell where it fell."""
    if metric not in row:
        return "-"  # a table written before the metric existed
    if metric in TRUE_PATH_METRICS and row["fell"]:
        return "F"
    v, s = row[metric], row[metric + "_std"]
    return "nan" if not np.isfinite(v) else f"{v:.4f}±{s:.4f}"


def run_following_episode(
    model: InternalModel,
    plant: Plant,
    reference: np.ndarray,
    ref_dt: float,
    cfg: EvaluateConfig,
    generator: torch.Generator,
    history: tuple[np.ndarray, np.ndarray] | None = None,
) -> EpisodeResult:
    """One trajectory-following episode of cfg.episode_s seconds on an already reset plant
    (`history`: the lead-in's frames and commands, see `HierarchicalController.run`)."""
    ccfg = cfg.controller
    if model.control == "a" and not ccfg.apply_sequence:
        # action-searching models plan a sequence of actions, not a command held for 1 s
        ccfg = ccfg.model_copy(update={"apply_sequence": True})
    ctl = HierarchicalController(model, cfg.planner, ccfg, generator)
    reward = TrackingReward(reference, ref_dt, model.dt)
    res = ctl.run(plant, reward, cfg.episode_s, reference=reference, history=history)
    res.info["ref_dt"] = float(ref_dt)
    return res


def episode_metrics(model_name: str, task: str, episode: int, seed: int, model: InternalModel, res: EpisodeResult, ref_dt: float, cfg: EvaluateConfig,
                    iteration: int = 1) -> EpisodeMetrics:
    assert res.reference is not None, "episode_metrics needs a trajectory-following episode (with a reference)"
    err = path_errors(res, res.reference, ref_dt, model.dt, seg_steps=segment_steps(cfg, model.dt))
    # feature_u holds what the model searched (h, or the action for sas'/zaz') at each model step
    rec = reconstruction_rms(model, res.features, res.feature_u, window=cfg.recon_window, generator=torch.Generator().manual_seed(seed))
    return EpisodeMetrics(
        model=model_name, task=task, episode=episode, seed=seed, fell=res.fell, fall_time=res.fall_time,
        duration=res.duration, recon=rec, plan_seconds=res.plan_seconds, n_plans=len(res.plans), iteration=iteration, **err,
    )  # fmt: skip


def following_jobs(keys: Iterable[str | tuple[str, int]], cfg: EvaluateConfig) -> list[FollowingJob]:
    """(i, seed, model key, task, episode) of every episode, in table order (models, tasks, episodes):
    episode e of task t uses seed cfg.seed + 1000 t + e."""
    jobs = [(cfg.seed + 1000 * task_index(task) + e, name, task, e)
            for name in keys for task in cfg.tasks for e in range(cfg.episodes)]
    return [(i, *j) for i, j in enumerate(jobs)]


def following_episode(models: dict[str | tuple[str, int], InternalModel], make_plant: MakePlant, cfg: EvaluateConfig,
                      job: FollowingJob) -> tuple[EpisodeMetrics, EpisodeResult]:
    """One episode of `following_jobs` on a plant `make_plant` resets, and its metrics."""
    _, seed, name, task, e = job
    started = make_plant(name, task, seed)
    plant, ref, ref_dt = started[:3]
    history = started[3] if len(started) > 3 else None
    model = models[name]
    res = run_following_episode(model, plant, ref, ref_dt, cfg, torch.Generator().manual_seed(seed), history)
    m, it = row_key(name)
    return episode_metrics(m, task, e, seed, model, res, ref_dt, cfg, iteration=it), res


def _report(done: Iterable[tuple[int, tuple[EpisodeMetrics, EpisodeResult]]], total: int,
            progress: Callable[[int, int, str], None] | None) -> EvaluationReport:
    """The report of finished episodes, taken in episode order."""
    report = EvaluationReport([])
    for n, (_, (metrics, res)) in enumerate(done, start=1):
        report.episodes.append(metrics)
        report.results[(metrics.model, metrics.task, metrics.episode, metrics.iteration)] = res
        if progress is not None:
            progress(n, total, f"{row_label(metrics.model, metrics.iteration)}/{metrics.task}/{metrics.episode}")
    return report


def evaluate_following(
    models: dict[str | tuple[str, int], InternalModel],
    make_plant: MakePlant,
    cfg: EvaluateConfig,
    progress: Callable[[int, int, str], None] | None = None,
) -> EvaluationReport:
    """Run cfg.episodes episodes of every (model, task), one after another. A key of `models` is a
    model name (iteration 1) or (name, iteration): one table row each.

    `make_plant(model_key, task, seed) -> (plant, reference (R, 2), ref_dt[, history])` resets a
    plant for the task at the start of an episode and gives the task's reference root path from
    t = 0 (at least episode_s + K_plan dt long), and optionally the frames of a lead-in before
    t = 0 (see `HierarchicalController.run`). Seeds: `following_jobs`.
    """
    jobs = following_jobs(models, cfg)
    return _report(((j[0], following_episode(models, make_plant, cfg, j)) for j in jobs), len(jobs), progress)


def write_report(report: EvaluationReport, out_dir: str | Path, plots: bool = True) -> dict[str, Path]:
    """comp1.csv, comp2.csv, episodes.csv, metrics.json and (plots) paths_<model>_<task>.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}

    def write_csv(name: str, rows: list[dict], keys: list[str]):
        p = out / name
        with p.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("F" if ((k in TRUE_PATH_METRICS and r.get("fell"))
                                        or (k.startswith("paper_") and r.get("in_paper") and r.get(k) is None))
                                else r.get(k)) for k in keys})
        files[name] = p

    stat_keys = [k for m in METRICS + EXTRA_METRICS for k in (m, m + "_std")]
    write_csv("comp1.csv", report.comp1(), ["model", "iteration", "episodes", "falls", *stat_keys,
                                             *(f"paper_{m}" for m in METRICS)])
    write_csv("comp2.csv", report.comp2(), ["model", "iteration", "task", "episodes", "falls", *stat_keys,
                                             *(f"paper_{m}" for m in METRICS[1:])])
    ep_rows = [e.as_dict() for e in report.episodes]
    with (out / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ep_rows[0]) if ep_rows else ["model"])
        w.writeheader()
        w.writerows(ep_rows)
    files["episodes.csv"] = out / "episodes.csv"
    metrics = {"comp1": report.comp1(), "comp2": report.comp2(), "episodes": ep_rows, "skipped": report.skipped}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
    files["metrics.json"] = out / "metrics.json"
    if plots:
        for m, it in report.rows:
            for t in report.tasks:
                eps = [(k, r) for k, r in report.results.items() if k[0] == m and k[1] == t and k[3] == it]
                if eps:
                    p = out / f"paths_{m}_iter{it}_{t}.png"
                    plot_following([r for _, r in eps], p, f"{m} (iteration {it}) / {t}")
                    files[p.name] = p
    return files


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)


def plot_following(results: list[EpisodeResult], path: str | Path, title: str = "") -> Path:
    """Reference, planned (every replanning) and executed root paths, one panel per episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), squeeze=False)
    for ax, r in zip(axes[0], results):
        if r.reference is not None:
            m = int(round((r.duration + 5.0) / r.info.get("ref_dt", 0.1))) + 1
            ax.plot(r.reference[:m, 0], r.reference[:m, 1], "k--", lw=1.5, label="reference")
        draw_episode(ax, r, lw=0.8, alpha=0.7)
    return save_panels(fig, axes, path, title)


def draw_episode(ax, r: EpisodeResult, lw: float, alpha: float) -> None:
    """One episode's planned paths (every replanning), executed path and fall mark on a top-down panel."""
    for i, pr in enumerate(r.plans):
        ax.plot(pr.path[:, 0], pr.path[:, 1], color="tab:orange", lw=lw, alpha=alpha, label="planned" if i == 0 else None)
    ax.plot(r.poses[:, 0], r.poses[:, 1], color="tab:blue", lw=2, label="executed")
    if r.fell:
        ax.plot(*r.poses[-1, :2], "rx", ms=10, mew=2, label=f"fell at {r.fall_time:.1f} s")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.grid(alpha=0.3)


def save_panels(fig, axes, path: str | Path, title: str) -> Path:
    """The legend of the first panel, the title, and the figure written to `path` (closed)."""
    import matplotlib.pyplot as plt

    axes[0][0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def humanoid_plants(
    models: dict[str | tuple[str, int], InternalModel],
    env,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray] | dict,
    cfg: EvaluateConfig,
) -> MakePlant:
    """The `make_plant` of `evaluate_following` on the physics humanoid: each episode resets `env` (a
    `HumanoidImitationEnv`) on the task's clip at planar pose (0, 0, 0) and a start phase drawn
    from the episode seed, and the humanoid walks `cfg.lead_in_s` under pi(a|s,h) at the task's own
    command (env.h after the reset: the l = 1 high level w^T t); the reference is then the clip's
    root path from there, placed on the walker's planar pose. Command-searching models drive
    pi(a|s,h) = `policy` (or `policy[key]`, per models key: each iteration's model with its own
    iteration's policy); action-searching ones (sas', zaz') apply their actions."""
    from dishctl.planning.scene import HumanoidPlant, reference_path, reset_at

    ref_dt = 0.1
    ref_len = cfg.episode_s + cfg.planner.horizon * ref_dt + 1.0

    def make_plant(name: str | tuple[str, int], task: str, seed: int):
        phase = float(np.random.default_rng(seed).random())
        obs, info = reset_at(env, (0.0, 0.0, 0.0), seed, task=task_index(task), phase=phase)
        model = models[name]
        act = policy[name] if isinstance(policy, dict) else policy
        obs, info, history = lead_in(env, act, obs, info, cfg.lead_in_s, model.dt, record_actions=model.control == "a")
        if history is not None:
            env.place_reference(info["planar_pose"])
        ref = reference_path(env, ref_len, ref_dt)
        plant = HumanoidPlant(env, act if model.control == "h" else None, obs, info, control=model.control)
        return plant, ref, ref_dt, history

    return make_plant


def humanoid_following(
    models: dict[str | tuple[str, int], InternalModel],
    env,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray] | dict,
    cfg: EvaluateConfig,
    progress: Callable[[int, int, str], None] | None = None,
) -> EvaluationReport:
    """`evaluate_following` on the physics humanoid (`humanoid_plants`), in this process."""
    return evaluate_following(models, humanoid_plants(models, env, policy, cfg), cfg, progress)


class _FollowingWorker:
    """A worker's world (`HumanoidSetup.build`) and its plants, built once."""

    def __init__(self, setup: HumanoidSetup, cfg: EvaluateConfig):
        self.world, self.cfg = setup.build(cfg.num_threads), cfg
        self.make_plant = humanoid_plants(self.world.models, self.world.env, self.world.policies, cfg)

    def close(self) -> None:
        self.world.close()


def _following_job(w: _FollowingWorker, job: FollowingJob) -> tuple[EpisodeMetrics, EpisodeResult]:
    return following_episode(w.world.models, w.make_plant, w.cfg, job)


def humanoid_following_workers(setup: HumanoidSetup, cfg: EvaluateConfig,
                               progress: Callable[[int, int, str], None] | None = None) -> EvaluationReport:
    """`humanoid_following` on the world of `setup` (`setup.models` keys are the rows; each drives
    `setup.policies[key]`), its episodes in cfg.workers processes of `dishctl.pool.SeededPool`, each
    building the world once (cfg.workers = 1, or a single episode: in this process). The report is
    the one of a single process, episode for episode: every episode is reset from its own seed."""
    jobs = following_jobs(setup.models, cfg)
    timeout_s = max(600.0, 60.0 * (cfg.episode_s + cfg.lead_in_s))  # a hung worker, not a slow one
    with SeededPool(min(cfg.workers, len(jobs)), _FollowingWorker, (setup, cfg), _following_job,
                    timeout_s=timeout_s, label="evaluate") as pool:
        return _report(pool.run(jobs), len(jobs), progress)


def lead_in(env, act: Callable[[np.ndarray, np.ndarray], np.ndarray], obs: np.ndarray, info: dict, seconds: float,
            model_dt: float, record_actions: bool = False) -> tuple[np.ndarray, dict, tuple[np.ndarray, np.ndarray] | None]:
    """Walk a reset humanoid env for `seconds` (rounded to whole model steps) under pi(a|s,h) =
    `act` at its present command env.h. Returns the last (obs, info) and the history the
    controller takes: the model-step frames before the present one and the control applied from
    each to the next (h, or with `record_actions` the action of that model step's last control
    step, for action-searching models); None for 0 s. A fall during it shows in the episode's
    first step."""
    spm = max(1, int(round(model_dt / env.dt)))
    n_model = int(round(seconds / model_dt))
    if n_model <= 0:
        return obs, info, None
    h = np.asarray(env.h, dtype=np.float32).reshape(-1)
    frames = [np.asarray(info["features"], dtype=np.float32).copy()]
    controls = []
    for i in range(n_model * spm):
        a = act(obs, h)
        obs, _, _, _, info = env.step(a)
        if (i + 1) % spm == 0:
            frames.append(np.asarray(info["features"], dtype=np.float32).copy())
            controls.append(np.asarray(a, dtype=np.float32).reshape(-1).copy() if record_actions else h.copy())
    x = np.stack(frames[:-1])  # the last frame is the episode's first
    return obs, info, (x, np.stack(controls))
