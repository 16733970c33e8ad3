"""Time-boxed ablation of the walker's training (issue 9): each variant is `dishctl imitate` on the
paper profile, from the same warm start, the same seed and the same wall time, one after another
with the CPU to itself; then one table from their logs.

    PYTHONPATH=. .venv/bin/python benchmarks/walker_ablation.py run --minutes 20 [--variants A B C D]
    PYTHONPATH=. .venv/bin/python benchmarks/walker_ablation.py table [--variants ...]

Artifacts: artifacts/abl-<variant>/iter-1/imitate (git-ignored). A variant that already ran is
resumed, not redone (`imitate.max_wall_s` is a per-call time box), so a killed ablation continues.
The table reads each variant's train_log.csv: reward per step per task over the last 10% of the
samples, episode length, the in-loop evaluation's yaw rate at h = -1 / 0 / +1 (mean-action episode
from phase 0, in the env users get: no root-rotation failure) and samples/s.
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
from pathlib import Path

WARM_START = "reference/iter-1/imitate"
COMMON = [
    "imitate.root_rot_fail_deg=90",
    "imitate.eval_every=10",
    "imitate.total_samples=1000000000",
]
OPTIMISER = [  # "the optimiser side changed": DeepMimic's 0.05 noise, rate-masked, KL-adaptive actor step
    "imitate.ppo.exploration.noise_beg=0.05",
    "imitate.ppo.exploration.noise_end=0.05",
    "imitate.ppo.exploration.rate_beg=0.5",
    "imitate.ppo.exploration.rate_end=0.2",
    "imitate.ppo.desired_kl=0.01",
]
SWITCH = ["imitate.commands.switch_every_s=[1.0,3.0]"]
VARIANTS = {
    "A": ("sync + root-rot fail, today's optimiser", COMMON),
    "B": ("A + command switching every U(1,3) s", COMMON + SWITCH),
    "C": ("A + optimiser (noise 0.05, rate 0.5, KL-adaptive 0.01)", COMMON + OPTIMISER),
    "D": ("C + command switching every U(1,3) s", COMMON + OPTIMISER + SWITCH),
    # 2026-12-17, from the reference policy (A continued to 6.46M samples; its right turn flat at
    # -34 ... -36 deg/s over the last 4M): a 4x actor step, and the weak right task drawn half the time
    "F": ("A + actor Adam step 2e-5 (4x)", COMMON + ["imitate.ppo.actor_opt.lr=2.0e-5"]),
    "E": ("A + task draws 1/4, 1/4, 1/2 (right task twice as often)", COMMON + ["imitate.task_weights=[1.0,1.0,2.0]"]),
}


def run_variant(name: str, minutes: float, config: str) -> int:
    sets = VARIANTS[name][1] + [f"imitate.max_wall_s={minutes * 60:.0f}"]
    cmd = [str(Path(sys.executable).parent / "dishctl"), "imitate", "--config", config, "--run", f"abl-{name}",
           "--init", WARM_START] + [x for s in sets for x in ("--set", s)]
    print(" ".join(cmd), flush=True)
    return subprocess.call(cmd)


def _f(r: dict, k: str) -> float:
    v = r.get(k, "")
    return float(v) if v not in ("", None) else math.nan


def _mean(xs: list[float]) -> float:
    xs = [x for x in xs if math.isfinite(x)]
    return sum(xs) / len(xs) if xs else math.nan


def log_of(name: str, root: Path) -> Path | None:
    for base in (root / f"abl-{name}" / "iter-1" / "imitate", root / f"abl-{name}" / "iter-1" / ".partial-imitate"):
        if (base / "train_log.csv").is_file():
            return base / "train_log.csv"
    return None


def table(names: list[str], root: Path, at_samples: float | None = None) -> str:
    """One row per variant; with at_samples, every figure is taken at that sample count instead
    of at the end (equal samples rather than equal wall time: the load of the machine varied)."""
    where = "last 10%" if at_samples is None else f"at {at_samples / 1e6:.2f}M samples"
    out = [f"| variant | what | samples | samples/s | reward/step L / S / R ({where}) | episode s L / S / R | "
           "eval yaw deg/s at h=-1 / 0 / +1 (last 3 evals) | eval speed m/s L / S / R |",
           "|---|---|---|---|---|---|---|---|"]
    for n in names:
        p = log_of(n, root)
        if p is None:
            out.append(f"| {n} | {VARIANTS[n][0]} | not run | | | | | |")
            continue
        rows = list(csv.DictReader(open(p)))
        sps = _f(rows[-1], "samples") / _f(rows[-1], "wall_s")
        if at_samples is not None:
            rows = [r for r in rows if _f(r, "samples") <= at_samples]
        total = _f(rows[-1], "samples")
        tail = [r for r in rows if _f(r, "samples") >= 0.9 * total]
        evals = [r for r in rows if r.get("eval_yaw_dps_t0", "") not in ("",)][-3:]
        rps = " / ".join(f"{_mean([_f(r, f'reward_per_step_t{t}') for r in tail]):.3f}" for t in range(3))
        eps = " / ".join(f"{_mean([_f(r, f'ep_len_s_t{t}') for r in tail]):.1f}" for t in range(3))
        yaw = " / ".join(f"{_mean([_f(r, f'eval_yaw_dps_t{t}') for r in evals]):+.1f}" for t in range(3))
        spd = " / ".join(f"{_mean([_f(r, f'eval_speed_t{t}') for r in evals]):.2f}" for t in range(3))
        out.append(f"| {n} | {VARIANTS[n][0]} | {total / 1e6:.2f}M | {sps:.0f} | {rps} | {eps} | {yaw} | {spd} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["run", "table"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--config", default="configs/humanoid.yaml")
    ap.add_argument("--artifacts", default="artifacts")
    a = ap.parse_args()
    if a.what == "run":
        for n in a.variants:
            rc = run_variant(n, a.minutes, a.config)
            print(f"variant {n}: exit {rc}", flush=True)
    print(table(a.variants, Path(a.artifacts)))
    done = [log_of(n, Path(a.artifacts)) for n in a.variants]
    if all(done) and len(done) > 1:
        n_min = min(_f(list(csv.DictReader(open(p)))[-1], "samples") for p in done)
        print()
        print(table(a.variants, Path(a.artifacts), at_samples=n_min))


if __name__ == "__main__":
    main()
