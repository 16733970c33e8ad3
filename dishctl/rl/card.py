"""MODEL_CARD.md of an imitate artifact: what the policy is, how it was made, its non-default PPO
settings and its learning curve (block means of train_log.csv), read from the folder's own files.

Written by the `imitate` stage when an artifact completes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from dishctl.rl.checkpoint import load_checkpoint
from dishctl.rl.train import read_log

_PPO_KEYS = ("exploration", "actor_opt", "critic_opt", "h_lr_scale", "critic_warmup_iters", "batch_size",
             "minibatch_size", "desired_kl")
_OTHER_KEYS = ("task_weights", "root_rot_fail_deg", "commands", "seed")


def _fmt(x: float, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def curve_table(rows: list[dict[str, Any]], n_tasks: int, blocks: int = 12) -> list[str]:
    """Markdown rows: samples, wall time and per-task return, reward per step, episode length and
    in-loop evaluation yaw rate, each the mean over one of `blocks` consecutive blocks of iterations."""
    head = (["samples", "wall [min]"] + [f"return t{t}" for t in range(n_tasks)]
            + [f"reward/step t{t}" for t in range(n_tasks)] + [f"ep. length [s] t{t}" for t in range(n_tasks)]
            + [f"eval yaw [deg/s] t{t}" for t in range(n_tasks)])
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    block = max(1, len(rows) // blocks)
    for i in range(0, len(rows), block):
        b = rows[i:i + block]

        def mean(k: str, b: list[dict[str, Any]] = b) -> float:
            v = [float(r[k]) for r in b if k in r and not math.isnan(float(r[k]))]
            return sum(v) / len(v) if v else math.nan

        cells = ([str(int(b[-1]["samples"])), f"{float(b[-1]['wall_s']) / 60:.1f}"]
                 + [_fmt(mean(f"return_t{t}"), 1) for t in range(n_tasks)]
                 + [_fmt(mean(f"reward_per_step_t{t}")) for t in range(n_tasks)]
                 + [_fmt(mean(f"ep_len_s_t{t}")) for t in range(n_tasks)]
                 + [_fmt(mean(f"eval_yaw_dps_t{t}"), 1) for t in range(n_tasks)])
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def model_card(folder: str | Path, artifact_id: str, made_by: str, init: str | None = None,
               commands: dict[str, Any] | None = None, extra: str | None = None) -> str:
    """The card of the training folder `folder` (latest.pt + train_log.csv)."""
    folder = Path(folder)
    d = load_checkpoint(folder / "latest.pt")
    cfg = json.loads(d["config"])
    rows = [r for r in read_log(folder / "train_log.csv") if r["iteration"] <= d["iteration"]]
    n_t = int(d["n_tasks"])
    it = int(cfg.get("iteration", 1))
    if it == 1:
        src = f"h = w^T onehot(t), w = {d['command_weights']}"
    else:
        src = ("h planned by the particle filter on the iteration-" + str(it - 1) + " internal model"
               + (f" ({commands['internal_model']}, {commands.get('particles')} particles, "
                  f"{commands.get('replan_hz')} Hz)" if commands and "internal_model" in commands else ""))
    other = {k: cfg[k] for k in _OTHER_KEYS if cfg.get(k) not in (None, {}, {"switch_every_s": None})}
    card = [
        f"# imitate: {artifact_id}", "",
        f"Command-conditioned low-level policy pi(a|s,h) (DISH iteration {it}; {src}) trained with multi-task "
        "PPO (dishctl.rl) on the DeepMimic humanoid in pybullet; tasks 0/1/2 = the walker clips turn_left1 / "
        "0walk_forward / turn_right1 (the env config is in manifest.json).", "",
        f"- warm start: {init or json.loads(d['init']).get('init') or 'none'}",
        f"- samples: {d['samples']:,}, iterations: {d['iteration']}, wall time: {d['wall_s'] / 3600:.2f} h, "
        f"worker restarts: {d.get('restarts', 0)}",
        f"- made by: {made_by}",
        f"- warm-start it: `--init {artifact_id}`; extend it: the same command with a larger "
        "`imitate.total_samples` (it resumes from latest.pt)",
        "- files: latest.pt (actor, per-task critics, normalisers, optimiser states, RNG state, sample count; "
        "torch.load(weights_only=True)), train_log.csv (one row per PPO iteration)", "",
        "## Config (PPO and training settings)", "", "```json",
        json.dumps({"ppo": {k: cfg["ppo"][k] for k in _PPO_KEYS if k in cfg["ppo"]}, **other,
                    "sampler": cfg["sampler"]}, indent=1), "```", "",
        "## Curve (block means of the training log)", "", *curve_table(rows, n_t), "",
    ]
    if extra:
        card.append(extra)
    return "\n".join(card) + "\n"
