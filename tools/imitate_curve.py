"""Learning curve of an imitate run from its train_log.csv: reward per step per task, episode
length per task, and the in-loop evaluation's yaw rate at h = -1 / 0 / +1, against samples.

    .venv/bin/python -m tools.imitate_curve artifacts/reference/iter-1/imitate/train_log.csv \
        --out artifacts/reference/iter-1/imitate/learning_curve.png [--mark 2031616]

--mark draws a vertical line at a sample count (e.g. where a warm start's own training ended).
Curves are moving averages over 20 iterations (evaluations: 5 points); samples/s is in the title.
"""

from __future__ import annotations

import argparse
import csv
import math

import numpy as np

NAMES = {0: "left (h=-1)", 1: "straight (h=0)", 2: "right (h=+1)"}


def _col(rows, k):
    return np.array([float(r[k]) if r.get(k, "") not in ("", None) else math.nan for r in rows])


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    out = np.full_like(x, np.nan)
    for i in range(len(x)):
        w = x[max(0, i - n + 1): i + 1]
        w = w[np.isfinite(w)]
        out[i] = w.mean() if len(w) else np.nan
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("--out", required=True)
    ap.add_argument("--mark", type=float, default=None)
    ap.add_argument("--offset", type=float, default=0.0, help="samples added to the x axis (warm start's samples)")
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(a.log)))
    x = _col(rows, "samples") + a.offset
    sps = _col(rows, "samples")[-1] / _col(rows, "wall_s")[-1]
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.5))
    for t in range(3):
        ax[0].plot(x, _smooth(_col(rows, f"reward_per_step_t{t}"), 20), label=NAMES[t])
        ax[1].plot(x, _smooth(_col(rows, f"ep_len_s_t{t}"), 20), label=NAMES[t])
        y = _col(rows, f"eval_yaw_dps_t{t}")
        ok = np.isfinite(y)
        if ok.any():
            ax[2].plot(x[ok], _smooth(y[ok], 5), label=f"eval {NAMES[t]}")
    ax[2].axhline(45.0, ls=":", c="C0", lw=1)
    ax[2].axhline(-43.0, ls=":", c="C2", lw=1)
    ax[0].set_ylabel("imitation reward per step")
    ax[1].set_ylabel("training episode length [s] (max 20)")
    ax[2].set_ylabel("yaw rate [deg/s], mean action, phase 0 (dotted: clips)")
    for g in ax:
        g.set_xlabel("samples")
        g.grid(alpha=0.3)
        g.legend(fontsize=8)
        if a.mark is not None:
            g.axvline(a.mark, c="k", lw=0.8, ls="--")
    fig.suptitle(f"{a.log}: {int(x[-1]):,} samples, {sps:.0f} samples/s")
    fig.tight_layout()
    fig.savefig(a.out, dpi=90)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
