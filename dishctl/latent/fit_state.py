"""A fit's resumable state: what the loop remembers besides the model, optimiser and generator
(`FitProgress`), written atomically as a tensor-only checkpoint (`save_state`) and read back on a
resumed call (`resume`), so that the resumed fit continues the same schedule."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from dishctl.latent.base import InternalModel
from dishctl.latent.config import FitLatentConfig


@dataclass
class FitProgress:
    """What the fit loop must remember across a resume besides model, optimiser and generator."""

    epoch: int = 0
    elapsed: float = 0.0
    lr: float = 0.0
    best: float = math.inf  # best value of the selection metric so far (cfg.select_on)
    best_epoch: int = 0
    bad_evals: int = 0  # evaluations since the last improvement of the selection metric (early stopping)
    bad_lr: int = 0  # evaluations since the last improvement or lr reduction (plateau schedule)
    best_obj: float = math.nan  # best held-out objective (the lr schedule's); nan: as `best` (older checkpoints)
    n_evals: int = 0  # evaluations so far (open_loop_every counts them)
    bad_obj: int = 0  # evaluations since the held-out objective last improved (early_stop_on: objective)


def save_state(path: Path, model: InternalModel, opt: torch.optim.Optimizer, prog: FitProgress,
               curve: list[dict[str, float]], gen: torch.Generator, best_state: dict[str, Tensor] | None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": prog.epoch, "elapsed": prog.elapsed,
                "progress": json.dumps(prog.__dict__), "curve": json.dumps(curve), "gen": gen.get_state(),
                "best_state": best_state or {}}, tmp)
    tmp.replace(path)


def resume(ckpt: Path | None, model: InternalModel, opt: torch.optim.Optimizer, gen: torch.Generator,
           cfg: FitLatentConfig) -> tuple[list[dict[str, float]], FitProgress, dict[str, Tensor] | None]:
    """(curve, progress, best weights) of a resumed fit, restoring model, optimiser and generator;
    a fresh start when there is no checkpoint."""
    if ckpt is None or not ckpt.is_file():
        return [], FitProgress(lr=cfg.lr), None
    st = torch.load(ckpt, map_location="cpu", weights_only=True)
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    gen.set_state(st["gen"])
    prog = FitProgress(**json.loads(st["progress"])) if "progress" in st else \
        FitProgress(epoch=int(st["epoch"]), elapsed=float(st["elapsed"]), lr=cfg.lr)
    return json.loads(st["curve"]), prog, st.get("best_state") or None
