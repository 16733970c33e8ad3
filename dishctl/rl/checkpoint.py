"""Imitate checkpoints: everything needed to resume bit-for-bit, tensors and plain types only.

A checkpoint is a torch.save'd dict (loaded with torch.load(weights_only=True)):
  format, version, iteration, samples, wall_s, restarts,
  config (resolved ImitateConfig as JSON text), env (EnvSpec kind + JSON config),
  facts (n_s, n_a, a_mean, a_std, a_min, a_max, dt), n_h, n_tasks, command_weights,
  learner: actor / critics / normalisers / optimiser states / minibatch-shuffle generator state.
Writes go to a temporary file first and are renamed, so a kill never leaves a torn checkpoint.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dishctl.errors import ArtifactError, SchemaError
from dishctl.rl.envs import EnvFacts
from dishctl.rl.networks import Actor, Normalizer
from dishctl.store import load_torch

FORMAT = "dishctl.imitate.checkpoint"
VERSION = 1
LATEST = "latest.pt"


def facts_to_dict(f: EnvFacts) -> dict:
    return {"n_s": f.n_s, "n_a": f.n_a, "dt": f.dt,
            **{k: torch.as_tensor(np.asarray(getattr(f, k), dtype=np.float64)) for k in ("a_mean", "a_std", "a_min", "a_max")}}


def facts_from_dict(d: dict) -> EnvFacts:
    return EnvFacts(n_s=int(d["n_s"]), n_a=int(d["n_a"]), dt=float(d["dt"]),
                    **{k: d[k].numpy() for k in ("a_mean", "a_std", "a_min", "a_max")})


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / LATEST
    if not path.is_file():
        raise ArtifactError(f"imitate checkpoint {path}: no such file")
    d = load_torch(path, "imitate checkpoint")
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ArtifactError(f"imitate checkpoint {path}: not a dishctl imitate checkpoint")
    if int(d.get("version", -1)) > VERSION:
        raise SchemaError(f"imitate checkpoint {path}: version {d['version']} is newer than this code ({VERSION})")
    return d


@dataclass
class Policy:
    """The learned pi(a|s,h) for playing / evaluating: `act(s (n_s,), h (n_h,), rng=None) -> a (n_a,)`
    in raw DeepMimic units; deterministic mean unless `noise` > 0 and an rng is given."""

    actor: Actor
    s_norm: Normalizer
    a_norm: Normalizer
    command_weights: list[float]
    dt: float

    @torch.no_grad()
    def act(self, s: np.ndarray, h: np.ndarray, noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        x = self.s_norm.normalize(torch.as_tensor(np.asarray(s, dtype=np.float32)).reshape(1, -1))
        hh = torch.as_tensor(np.asarray(h, dtype=np.float32)).reshape(1, -1)
        mu = self.actor(x, hh)[0].double().numpy()
        if noise > 0 and rng is not None:
            mu = mu + noise * rng.standard_normal(mu.shape)
        return mu * self.a_norm.std.numpy() + self.a_norm.mean.numpy()


def load_policy(path: str | Path) -> Policy:
    """The actor and normalisers of an imitate checkpoint (file, or folder holding latest.pt)."""
    d = load_checkpoint(path)
    cfg = json.loads(d["config"])
    facts = facts_from_dict(d["facts"])
    net = cfg["network"]
    actor = Actor(facts.n_s, int(d["n_h"]), facts.n_a, net["actor_hidden"], net["actor_init_output_scale"])
    actor.load_state_dict(d["learner"]["actor"])
    actor.eval()
    s_norm = Normalizer(facts.n_s, eps=net["state_norm_eps"], clip=float(net["state_norm_clip"]))
    s_norm.load_state_dict(d["learner"]["s_norm"])
    a_norm = Normalizer(facts.n_a, eps=0.0)
    a_norm.load_state_dict(d["learner"]["a_norm"])
    return Policy(actor, s_norm, a_norm, list(d["command_weights"]), facts.dt)
