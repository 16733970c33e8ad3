"""Where plan-true comes from: the planned-versus-executed error by look-ahead and by direction.

    .venv/bin/python -m tools.plan_true_by_horizon --run reference --iter 2 \
        [--iterations 1,2] [--episodes 5] [--policy RUN/iter-L/imitate] [--set FIELD=VALUE ...] [--openloop] [--out results.json]

Runs the trajectory-following episodes of `dishctl evaluate` (the same env, lead-in, seeds, planner
and controller as the stage, on the run's shipped policies and DISH models of the named iterations;
read-only: nothing is written into the store) and splits each plan's error against the executed
path (plan-true) by how far ahead the planned point lies (k = 1..K_plan model steps) and by its
direction in the frame of the executed walker at that time:

- along: the planned point ahead (+) or behind (-) the executed one, along the executed heading
  (the model's pace against the walker's);
- lateral: to the left (+) or right (-) of it (the model's turn against the walker's).

For each task it prints the RMS plan-true at 1 s, 2 s, 3 s, 5 s ahead, and the mean and RMS of the
along / lateral parts over all k. A mean lateral offset of the sign of the turn means the model
predicts a tighter turn than the walker makes (the plan lies inside the executed circle); one
against it, a wider one. The table's plan-true is the RMS over all k (`dishctl.planning.evaluate`).

`plan_true_seg` / `plan_ref_seg` (and `plan_ref`, all k) read the paper's "planned trajectory" the other
way it can be read: as the part of each plan that is executed before the next replanning (k = 1 ..
1 / (replan_hz dt), the first second at 1 Hz), the plans' segments joined into one trajectory. The
paper does not say which it means; the stage reports the whole-horizon reading, and so do the targets.

With `--openloop` it also separates the model from the planner. At every plan after the first
(whose history is the lead-in's, not kept in the episode), the same model predicts the root path
from the same 10 frames of history, with the same inference, under the commands the walker was
*then given* (read from the episode; the plan's own future commands are not what was executed
after the next replanning). That prediction is scored against the executed path ("model-true":
the model's open-loop error on the evaluation's own episodes) and against the plan ("plan-model":
what the planner's choice of future commands and its particle average add). Rows `model-true`
and `plan-model` are printed beside `plan` (the plan-true of the same plans, so the three are over
the same points), and `features-true`: the recorded root-motion features integrated the same way
(the floor of `fit-latent`'s open-loop metric, on these episodes).
"""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def split_errors(res, model_dt: float, plans=None) -> dict[str, np.ndarray]:
    """Per planned point inside the executed span: k, along and lateral error [m] (plan - true, in
    the executed walker's frame), for the episode's plans or for `plans` (paths made at the same times)."""
    from dishctl.planning.evaluate import _interp_path

    t_true, p_true, yaw_true = res.t, res.poses[:, :2], np.unwrap(res.poses[:, 2])
    ks, along, lat = [], [], []
    for pr in res.plans if plans is None else plans:
        K = pr.path.shape[0] - 1
        tk = pr.t + np.arange(1, K + 1) * model_dt
        inside = tk <= t_true[-1] + 1e-9
        if not inside.any():
            continue
        k = np.arange(1, K + 1)[inside]
        d = pr.path[1:, :2][inside] - _interp_path(tk[inside], t_true, p_true)
        yaw = np.interp(tk[inside], t_true, yaw_true)
        c, s = np.cos(yaw), np.sin(yaw)
        ks.append(k)
        along.append(c * d[:, 0] + s * d[:, 1])
        lat.append(-s * d[:, 0] + c * d[:, 1])
    if not ks:
        return {"k": np.zeros(0, int), "along": np.zeros(0), "lateral": np.zeros(0)}
    return {"k": np.concatenate(ks), "along": np.concatenate(along), "lateral": np.concatenate(lat)}


def ref_errors(res, model_dt: float) -> dict[str, np.ndarray]:
    """Per planned point (every k, as the stage's plan-ref): k and |plan - reference|^2, against the
    episode's reference path (its time step in info['ref_dt'], set by `run_following_episode`)."""
    from dishctl.planning.evaluate import plan_point_errors

    k, e2 = plan_point_errors(res, res.reference, res.info["ref_dt"], model_dt)["plan_ref"]
    return {"ref_k": k, "ref_e2": e2}


class _NoReward:
    """r_k = 0: every particle keeps its weight (the open-loop prediction's mean over q0)."""

    def __call__(self, k, p, yaw):
        import torch

        return torch.zeros(p.shape[0], dtype=p.dtype)

    def at(self, t0):
        return self


def openloop_records(res, model, ec, n_particles: int, seed: int):
    """For each plan after the first, three paths (objects with .t and .path (K+1, 3)) on the same
    times: the model's mean predicted path from the plan's history under the commands executed after
    it, the plan itself, and the recorded root-motion features integrated from the plan's pose.

    The prediction runs through the planner itself with no exploration and equal weights (noise
    1e-6, no resampling, an infinite temperature), so its inference of z_1 and its path integration
    are the plan's own, and the two differ only by the commands."""
    import torch

    from dishctl.latent.train import decoded_root_path
    from dishctl.planning.planner import ParticlePlanner

    K, T = ec.planner.horizon, ec.controller.history_steps
    cfg = ec.planner.model_copy(update=dict(n_particles=n_particles, noise_scale=1e-6, resample=False, temperature=1e9,
                                            warm_start=False, n_paths_kept=0, u_bound=None, iterations=1, hold_steps=1))
    planner = ParticlePlanner(model, cfg, torch.Generator().manual_seed(seed))
    pass_h = "h_hist" in inspect.signature(model.initial_state).parameters
    X, U = res.features, res.feature_u.reshape(len(res.feature_u), -1)
    idx, sign = np.asarray(model.meta.root_motion_index), np.asarray(model.meta.root_motion_sign)
    ol, pl, fl = [], [], []
    for pr in res.plans:
        m = int(round(pr.t / model.dt))
        if m + 1 < T or m >= len(U):
            continue
        x_hist = X[m + 1 - T: m + 1]
        h_hist = None
        if pass_h:  # as the controller: commands from each frame to the next, then the one in force
            h_hist = np.concatenate([U[m + 1 - T: m], U[m - 1: m]], 0)
        fut = U[m: m + K]
        if len(fut) < K:  # past the episode's end the points are not scored; pad with the last
            fut = np.concatenate([fut, np.repeat(fut[-1:], K - len(fut), 0)], 0)
        out = planner.plan(x_hist, pr.pose, _NoReward(), nominal=fut, hold_steps=1, h_hist=h_hist)
        ol.append(SimpleNamespace(t=pr.t, path=out.path))
        pl.append(pr)
        # the floor: the recorded root-motion features themselves, integrated as the model's are
        rec = (X[m: m + K + 1][:, idx] * sign)[:, None].astype(np.float64)
        fpath = decoded_root_path(rec, model.dt, model.meta.step_motion, np.asarray(pr.pose, dtype=np.float64)[None])[:, 0]
        if len(fpath) < K + 1:
            fpath = np.concatenate([fpath, np.repeat(fpath[-1:], K + 1 - len(fpath), 0)], 0)
        fl.append(SimpleNamespace(t=pr.t, path=fpath))
    return ol, pl, fl


def plan_vs(plans_a, plans_b, model_dt: float, t_end: float) -> dict[str, np.ndarray]:
    """Per planned point inside the executed span (as `split_errors`): k and the distance between two
    lists of paths made at the same times, in `summarise`'s form (the whole distance as 'along')."""
    ks, d = [], []
    for a, b in zip(plans_a, plans_b):
        K = a.path.shape[0] - 1
        inside = a.t + np.arange(1, K + 1) * model_dt <= t_end + 1e-9
        ks.append(np.arange(1, K + 1)[inside])
        d.append(np.linalg.norm(a.path[1:, :2] - b.path[1:, :2], axis=1)[inside])
    dist = np.concatenate(d)
    return {"k": np.concatenate(ks), "along": dist, "lateral": np.zeros_like(dist)}


def summarise(parts: list[dict[str, np.ndarray]], model_dt: float, seg_steps: int = 0) -> dict[str, float]:
    """RMS plan-true over all k and at 1/2/3/5 s, along/lateral parts; with seg_steps, also over k <= seg_steps
    (the executed segment) and, for parts that carry the reference ('ref_k', 'ref_e2'), plan-ref."""
    k = np.concatenate([p["k"] for p in parts])
    a = np.concatenate([p["along"] for p in parts])
    b = np.concatenate([p["lateral"] for p in parts])
    e2 = a * a + b * b
    out = {"plan_true": float(np.sqrt(e2.mean())), "n_points": int(len(k))}
    if seg_steps:
        m = k <= seg_steps
        out["plan_true_seg"] = float(np.sqrt(e2[m].mean())) if m.any() else float("nan")
    ref = [p for p in parts if "ref_k" in p]
    if ref:
        rk = np.concatenate([p["ref_k"] for p in ref])
        r2 = np.concatenate([p["ref_e2"] for p in ref])
        out["plan_ref"] = float(np.sqrt(r2.mean()))
        if seg_steps:
            out["plan_ref_seg"] = float(np.sqrt(r2[rk <= seg_steps].mean()))
    for sec in (1.0, 2.0, 3.0, 5.0):
        m = k == int(round(sec / model_dt))
        out[f"at_{sec:g}s"] = float(np.sqrt(e2[m].mean())) if m.any() else float("nan")
        # the mean distance, as `fit-latent`'s open-loop metric reports it (RMS >= mean)
        out[f"mean_at_{sec:g}s"] = float(np.sqrt(e2[m]).mean()) if m.any() else float("nan")
    out.update(along_mean=float(a.mean()), along_rms=float(np.sqrt((a * a).mean())),
               lateral_mean=float(b.mean()), lateral_rms=float(np.sqrt((b * b).mean())))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="reference")
    ap.add_argument("--iter", type=int, default=2)
    ap.add_argument("--iterations", default=None, help="comma-separated DISH iterations (default: the stage's)")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--config", default=str(REPO / "configs" / "humanoid.yaml"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--policy", default=None, help="imitate artifact id for the policy (as `dishctl evaluate --policy`; default: the run's)")
    ap.add_argument("--openloop", action="store_true",
                    help="also the model's open-loop prediction under the executed commands (model-true, plan-model)")
    ap.add_argument("--openloop-particles", type=int, default=256)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a config override of the evaluation, e.g. evaluate.controller.apply_sequence=true")
    args = ap.parse_args()

    import torch

    from dishctl.config import load_run_config
    from dishctl.planning.evaluate import humanoid_following, segment_steps
    from dishctl.store import ArtifactStore
    from stages import evaluate
    from stages._common import make_ctx, prepare
    from stages._inputs import make_env

    sets = [f"run={args.run}", "evaluate.models=[dish]", f"evaluate.episodes={args.episodes}", "evaluate.plots=false"]
    if args.iterations:
        sets.append(f"evaluate.iterations=[{args.iterations}]")
    cfg = load_run_config(args.config, sets + list(args.set))
    ctx = make_ctx(evaluate.STAGE, cfg, ArtifactStore(REPO / "artifacts"), args.iter, {"policy": args.policy})
    prepare(ctx)
    ec = ctx.state["evaluate"]
    torch.set_num_threads(ec.num_threads)
    env = make_env(cfg, ec.episode_s + ec.lead_in_s)
    try:
        report = humanoid_following(ctx.state["models"], env, ctx.state["policies"], ec)
    finally:
        env.close()
    rows = []
    for (m, it) in ctx.state["models"]:
        dt = ctx.state["models"][(m, it)].dt
        seg = segment_steps(ec, dt)
        by_task = {task: [] for task in ec.tasks}
        for (mm, tt, _e, ii), res in report.results.items():
            if (mm, ii) == (m, it):
                by_task[tt].append({**split_errors(res, dt), **ref_errors(res, dt)})
        for task, parts in by_task.items():
            rows.append({"model": m, "iteration": it, "task": task, "episodes": len(parts), **summarise(parts, dt, seg),
                         "per_episode": [summarise([q], dt)["plan_true"] for q in parts if len(q["k"])]})
        every = [q for parts in by_task.values() for q in parts]
        rows.append({"model": m, "iteration": it, "task": "all", "episodes": len(every), **summarise(every, dt, seg)})
    head = ["iteration", "task", "episodes", "plan_true", "at_1s", "at_2s", "at_3s", "at_5s", "along_mean", "along_rms",
            "lateral_mean", "lateral_rms", "plan_ref", "plan_true_seg", "plan_ref_seg"]
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(f"{r[h]:.3f}" if isinstance(r[h], float) else str(r[h]) for h in head))
    if args.openloop:
        rows.extend(openloop_rows(report, ctx.state["models"], ec, args.openloop_particles))
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


def openloop_rows(report, models, ec, n_particles: int) -> list[dict]:
    """model-true, plan-true and plan-model over the same plans (all but each episode's first)."""
    out = []
    head = ["iteration", "task", "what", "rms", "at_1s", "at_2s", "at_3s", "at_5s", "mean_at_1s", "mean_at_5s", "n_points"]
    print("\nopen-loop split (plans after the first): " + " | ".join(head))
    for (m, it) in models:
        model, dt = models[(m, it)], models[(m, it)].dt
        for task in ec.tasks:
            mt, pt, pm, ft = [], [], [], []
            for (mm, tt, e, ii), res in report.results.items():
                if (mm, tt, ii) != (m, task, it):
                    continue
                ol, pl, fl = openloop_records(res, model, ec, n_particles, seed=1000 * it + e)
                ft.append(split_errors(res, dt, fl))
                mt.append(split_errors(res, dt, ol))
                pt.append(split_errors(res, dt, pl))
                pm.append(plan_vs(pl, ol, dt, float(res.t[-1])))
            for what, parts in (("model-true", mt), ("plan", pt), ("plan-model", pm), ("features-true", ft)):
                r = {"model": m, "iteration": it, "task": task, "what": what, **summarise(parts, dt)}
                r["rms"] = r["plan_true"]
                out.append(r)
                print(" | ".join(f"{r[h]:.3f}" if isinstance(r[h], float) else str(r[h]) for h in head))
    return out


if __name__ == "__main__":
    main()
