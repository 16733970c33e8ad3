"""Sections 1 and 2 of the report: the low-level policy per iteration (samples, throughput, the
in-training evaluation's yaw rate and speed by command) and the internal models per iteration
(epochs, held-out reconstruction, open-loop root error, ELBO)."""

from __future__ import annotations

from typing import Any

from dishctl.latent.config import PAPER_R
from dishctl.report.cells import TASKS, fmt, mean, mean_std, model_label, table
from dishctl.report.collect import Report, read_csv
from dishctl.store import Artifact

# The clips' own yaw rates (deg/s, left turn positive), measured from the reference motion.
CLIP_YAW_DPS = {"left": 45.0, "straight": 0.0, "right": -43.0}


def elbo_r4(a: Any) -> Any:
    """A DISH fit's held-out ELBO at R = 4: its own held-out ELBO when it was fitted at R = 4 (the
    default), `held_elbo_r4` when fitted at fewer passes; None for the baselines and where unknown."""
    m = a.metrics
    if "held_elbo_r4" in m:
        return m["held_elbo_r4"]
    R = a.manifest.get("config", {}).get("fit_latent", {}).get("apiae", {}).get("R", PAPER_R)
    return m.get("held_elbo") if R == PAPER_R else None


def policy_section(rep: Report) -> list[str]:
    lines = ["## 1. The low-level policy pi(a | s, h)", ""]
    arts = rep.of_stage("imitate")
    if not arts:
        return lines + ["No `imitate` artifact in this run.", ""]
    rows, figs = [], []
    for a in arts:
        rows.append(_policy_row(rep, a))
        g = rep.fig(a, "learning_curve.png", f"learning curve, iteration {a.manifest.get('iteration')}")
        if g:
            figs.append(g)
    lines += table(["artifact", "L", "samples", "wall [h]", "samples/s (last 20 iters)",
                    "reward/step left / straight / right (last iter)",
                    "yaw [deg/s] h=-1 (left)", "yaw h=0 (straight)", "yaw h=+1 (right)", "evaluations"], rows)
    lines += ["", "Yaw rate by command: the in-training evaluation (train_log.csv `eval_yaw_dps_t*`, "
              "deterministic actions, random phase), mean +- std over the last evaluations listed. "
              f"The clips turn at {CLIP_YAW_DPS['left']:+.0f} / 0 / {CLIP_YAW_DPS['right']:+.0f} deg/s "
              "(turn_left1 / 0walk_forward / turn_right1); a larger sample of episodes is in each "
              "artifact's MODEL_CARD.md.", ""]
    lines += figs + [""]
    return lines


def _policy_row(rep: Report, a: Artifact) -> list[Any]:
    """One imitate artifact's row: its training and the last five evaluations' yaw and speed per task."""
    m = a.metrics
    log = read_csv(a, "train_log.csv")
    evals = [r for r in log if r.get("eval_yaw_dps_t0") not in (None, "", "nan")]
    last = evals[-5:]
    cells = []
    for t in range(len(TASKS)):
        ys = [float(r[f"eval_yaw_dps_t{t}"]) for r in last]
        vs = [float(r[f"eval_speed_t{t}"]) for r in last if r.get(f"eval_speed_t{t}") not in (None, "")]
        cells.append(f"{mean_std(ys, 1, signed=True)} ({fmt(mean(vs), 2)} m/s)" if ys else "–")
    sps = [float(r["samples_per_s"]) for r in log[-20:] if r.get("samples_per_s")]
    rps = " / ".join(fmt(m.get(f"reward_per_step_t{t}")) for t in range(3))
    secs = last[0].get("eval_seconds_t0") if last else None
    return [rep.use(a), a.manifest.get("iteration"), f"{int(m.get('samples', 0)):,}", fmt(m.get("wall_s", 0) / 3600, 2),
            fmt(mean(sps), 0), rps, *cells, f"{len(last)} x 4 x {fmt(secs, 0)} s" if last else "–"]


def models_section(rep: Report) -> list[str]:
    lines = ["## 2. The internal models", ""]
    arts = rep.of_stage("fit-latent")
    if not arts:
        return lines + ["No `fit-latent` artifact in this run.", ""]
    rows, figs = [], []
    for a in arts:
        m, it = a.metrics, a.manifest.get("iteration", 1)  # the store writes it; 1 as elsewhere in the report
        model = str(m.get("model") or a.manifest.get("variant"))  # str: as the table would print it
        rows.append([rep.use(a), model_label(model, it), m.get("epochs", "–"), m.get("stopped", "–"),
                     fmt(m.get("held_recon_rms")), fmt(m.get("root_err_1s")), fmt(m.get("root_err_5s")),
                     fmt(elbo_r4(a), 1), fmt(m.get("held_elbo_first_pass"), 1),
                     m.get("warm_start", "scratch")])
        for name, alt in (("curve.png", "fit curve"), ("latent.png", "latent space"), ("rollouts.png", "rollouts")):
            g = rep.fig(a, name, f"{alt}: {model_label(model, it)}")
            if g:
                figs.append(g)
    lines += table(["artifact", "model", "epochs", "stopped by", "held-out recon RMS [of std]",
                    "open-loop root error 1 s [m]", "5 s [m]", "held-out ELBO (R=4)", "ELBO (R=1)",
                    "warm start"], rows)
    lines += ["", "Paper: reconstruction 0.382 (DISH), 0.841 (DISH+), 0.129 (sas'), 0.139 (shs'), 2.335 "
              "(zaz'). Root error: the planar root path predicted open loop from held-out episodes under "
              "the recorded commands (sas'/zaz': actions), RMS at 1 s and 5 s.", ""]
    lines += figs + [""]
    return lines
