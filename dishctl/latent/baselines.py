"""The ablation baselines of DISH (paper Sec. 4.1, App. "Training internal models", Table base).

All three use the transition architecture of DISH (a softmax over `n_linear` locally linear
models, Euler step of dt) with other inputs, and the appendix losses (normalised feature units):

* sas'  (no command, no latent):  L = sum_k |s_k - s~_k|^2,  s~_k = f(s~_{k-1}, a_{k-1}),  s~_1 = s_1
* shs'  (command, no latent):     L = sum_k |s_k - s~_k|^2,  s~_k = f(s~_{k-1}, h_{k-1}),  s~_1 = s_1
* zaz'  (latent, no command):     a VAE x -> z (3-D) -> x trained per frame (encoder tanh(128) ->
  (mean, log-var), decoder = the DISH generative net), plus latent dynamics trained by supervised
  learning through the frozen decoder g: L = sum_k |s_k - g(z~_k)|^2, z~_k = f(z~_{k-1}, a_{k-1}),
  z~_1 = the VAE's latent of s_1 ("VAE + latent dynamics", following World Models).

The sas'/zaz' planner searches the 36-D action (control = 'a'); shs' searches h. Their transition
is deterministic, so `n_noise` = 0 and the planner explores through the control alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dishctl.errors import DataError
from dishctl.latent.base import InternalModel
from dishctl.latent.config import BaselineConfig
from dishctl.latent.io import ModelMeta, load_weights, read_payload, save_model
from dishctl.latent.nets import GaussianDecoder, LocallyLinear, init_linear_
from dishctl.registry import SAS, SHS, ZAZ


class _NormalisedModel(InternalModel):
    """Shared plumbing: feature/action normalisation buffers, root-motion reading, persistence."""

    # Buffers, registered in __init__; declared so they type as Tensor, not Tensor | Module.
    x_mean: Tensor
    x_std: Tensor
    a_mean: Tensor
    a_std: Tensor
    rm_index: Tensor
    rm_sign: Tensor

    def __init__(self, cfg: BaselineConfig, meta: ModelMeta, dt: float):
        super().__init__()
        self.cfg, self.meta = cfg, meta
        self.n_x = meta.n_x
        self.dt = float(dt)
        self.n_noise = 0
        self.register_buffer("x_mean", torch.zeros(meta.n_x))
        self.register_buffer("x_std", torch.ones(meta.n_x))
        self.register_buffer("a_mean", torch.zeros(meta.n_a))
        self.register_buffer("a_std", torch.ones(meta.n_a))
        self.register_buffer("rm_index", torch.tensor(meta.root_motion_index, dtype=torch.long))
        self.register_buffer("rm_sign", torch.tensor(meta.root_motion_sign, dtype=torch.float32))

    def set_normalisation(self, x_mean: Tensor | np.ndarray, x_std: Tensor | np.ndarray,
                          a_mean: Tensor | np.ndarray | None = None, a_std: Tensor | np.ndarray | None = None,
                          **_: Any) -> None:
        with torch.no_grad():
            self.x_mean.copy_(torch.as_tensor(x_mean, dtype=torch.float32))
            self.x_std.copy_(torch.as_tensor(x_std, dtype=torch.float32).clamp_min(1e-6))
            if a_mean is not None:
                self.a_mean.copy_(torch.as_tensor(a_mean, dtype=torch.float32))
            if a_std is not None:
                self.a_std.copy_(torch.as_tensor(a_std, dtype=torch.float32).clamp_min(1e-6))

    def normalise(self, x: Tensor) -> Tensor:
        return (x - self.x_mean) / self.x_std

    def _control_in(self, u: Tensor) -> Tensor:
        """Raw planner control -> the transition input (normalised action, or h as is)."""
        return (u - self.a_mean) / self.a_std if self.control == "a" else u

    def config_dict(self) -> dict[str, Any]:
        return {"baseline": self.cfg.model_dump(mode="json"), "dt": self.dt}

    def save(self, path: str | Path) -> None:
        save_model(self, path)

    @classmethod
    def from_payload(cls, payload: dict[str, Any], source: str = "") -> "_NormalisedModel":
        c = payload["config"]
        model = cls(BaselineConfig(**c["baseline"]), payload["meta"], dt=c["dt"])
        return load_weights(model, payload["state"], source)

    @classmethod
    def load(cls, path: str | Path) -> "_NormalisedModel":
        return cls.from_payload(read_payload(path, expect_kind=cls.kind), source=str(path))

    def _check_hist(self, x_hist: Tensor) -> Tensor:
        x_hist = torch.as_tensor(x_hist, dtype=torch.float32)
        if x_hist.dim() != 2 or x_hist.shape[1] != self.n_x or x_hist.shape[0] < 1:
            raise DataError(f"x_hist must be (T >= 1, {self.n_x}), got {tuple(x_hist.shape)}")
        if not torch.isfinite(x_hist).all():
            raise DataError("x_hist contains NaN or inf")
        return x_hist


class _StateSpaceModel(_NormalisedModel):
    """sas' / shs': the model state is the normalised feature vector itself."""

    def __init__(self, cfg: BaselineConfig, meta: ModelMeta, dt: float = 0.1, seed: int = 0):
        super().__init__(cfg, meta, dt)
        self.n_state = meta.n_x
        n_y = meta.n_a if self.control == "a" else meta.n_h
        self.n_u = n_y
        g = torch.Generator().manual_seed(int(seed))
        self.dyn = LocallyLinear(meta.n_x, n_y, cfg.n_linear, cfg.init_A, cfg.init_sigma, g)

    def _inputs(self, batch: Any) -> Tensor:
        return batch.a_n if self.control == "a" else batch.h

    def rollout_normalised(self, s1: Tensor, y: Tensor) -> Tensor:
        """s1 (B, n_x), inputs y (B, K-1, n_y) -> s~ (B, K, n_x), s~_1 = s1."""
        s = s1
        out = [s]
        for k in range(y.shape[1]):
            s = self.dyn.euler(s, y[:, k], self.dt)
            out.append(s)
        return torch.stack(out, dim=1)

    def loss(self, batch: Any, generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, float]]:
        """The appendix loss sum_k |s_k - s~_k|^2 (normalised units), averaged over windows."""
        pred = self.rollout_normalised(batch.xn[:, 0], self._inputs(batch))
        sq = ((pred - batch.xn) ** 2).sum(-1)  # (B, K)
        loss = sq.sum(1).mean()
        return loss, {"loss": loss.item(), "rollout_rms": sq.detach().mean().div(self.n_x).sqrt().item()}

    @torch.no_grad()
    def evaluate(self, batch: Any, generator: torch.Generator | None = None) -> dict[str, float]:
        pred = self.rollout_normalised(batch.xn[:, 0], self._inputs(batch))
        err = pred - batch.xn
        return {
            "loss": float((err ** 2).sum(-1).sum(1).mean()),
            "recon_rms": float(err.pow(2).mean().sqrt()),  # K-step rollout error, normalised units
            "recon_rms_raw": float((err * self.x_std).pow(2).mean().sqrt()),
        }

    @torch.no_grad()
    def latent(self, batch: Any, generator: torch.Generator | None = None) -> Tensor:
        """No latent space: the normalised features themselves (B, K, n_x)."""
        return batch.xn

    def initial_state(self, x_hist: Tensor, n: int, generator: torch.Generator | None = None,
                      h_hist: Tensor | None = None) -> Tensor:
        """The last observed frame (normalised), copied n times: the state is observed."""
        s = self.normalise(self._check_hist(x_hist)[-1])
        return s.unsqueeze(0).expand(int(n), -1).contiguous()

    def step(self, state: Tensor, u: Tensor, noise: Tensor | None = None) -> Tensor:
        return self.dyn.euler(state, self._control_in(u), self.dt)

    def root_motion(self, state: Tensor) -> Tensor:
        idx = self.rm_index
        return (state[..., idx] * self.x_std[idx] + self.x_mean[idx]) * self.rm_sign

    def decode(self, state: Tensor) -> Tensor:
        return state * self.x_std + self.x_mean


class SASModel(_StateSpaceModel):
    """sas': state-action-state transition model (no command, no latent)."""

    kind = SAS
    control = "a"


class SHSModel(_StateSpaceModel):
    """shs': state-command-state transition model (command, no latent)."""

    kind = SHS
    control = "h"


class ZAZModel(_NormalisedModel):
    """zaz': VAE latent (n_z) + latent dynamics driven by actions (no command)."""

    kind = ZAZ
    control = "a"

    def __init__(self, cfg: BaselineConfig, meta: ModelMeta, dt: float = 0.1, seed: int = 0):
        super().__init__(cfg, meta, dt)
        self.n_z = self.n_state = cfg.n_z
        self.n_u = meta.n_a
        g = torch.Generator().manual_seed(int(seed))
        self.enc_hidden = init_linear_(nn.Linear(meta.n_x, cfg.gen_hidden), g)
        self.enc_out = init_linear_(nn.Linear(cfg.gen_hidden, 2 * cfg.n_z), g)
        self.gen = GaussianDecoder(cfg.n_z, meta.n_x, cfg.gen_hidden, -5.0, g)
        self.dyn = LocallyLinear(cfg.n_z, meta.n_a, cfg.n_linear, cfg.init_A, cfg.init_sigma, g)

    def encode(self, xn: Tensor) -> tuple[Tensor, Tensor]:
        """q(z | x): xn (..., n_x) -> mean (..., n_z), log-variance (..., n_z)."""
        out = self.enc_out(torch.tanh(self.enc_hidden(xn)))
        return out[..., : self.n_z], out[..., self.n_z:].clamp(-12.0, 6.0)

    def _latent_rollout(self, z1: Tensor, a_n: Tensor) -> Tensor:
        z = z1
        out = [z]
        for k in range(a_n.shape[1]):
            z = self.dyn.euler(z, a_n[:, k], self.dt)
            out.append(z)
        return torch.stack(out, dim=1)  # (B, K, n_z)

    def loss(self, batch: Any, generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, float]]:
        """VAE negative ELBO per frame (beta-weighted KL) + the appendix rollout loss through the
        decoder with its weights held fixed (the dynamics is fitted to the VAE, not vice versa)."""
        xn = batch.xn  # (B, K, n_x)
        B, K, _ = xn.shape
        mu, logvar = self.encode(xn)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        z = mu + torch.exp(0.5 * logvar) * eps
        nll = self.gen.nll(z.reshape(B * K, 1, self.n_z), xn.reshape(B * K, -1)).view(B, K)
        kl = 0.5 * (mu * mu + logvar.exp() - 1.0 - logvar).sum(-1)  # (B, K)
        vae = (nll + self.cfg.vae_beta * kl).sum(1).mean()
        z_roll = self._latent_rollout(mu[:, 0].detach(), batch.a_n)
        x_roll, _ = self.gen(z_roll, detach_params=True)
        roll = ((x_roll - xn) ** 2).sum(-1).sum(1).mean()
        loss = vae + roll
        return loss, {"loss": loss.item(), "vae": vae.item(), "rollout": roll.item()}

    @torch.no_grad()
    def evaluate(self, batch: Any, generator: torch.Generator | None = None) -> dict[str, float]:
        xn = batch.xn
        B, K, _ = xn.shape
        mu, logvar = self.encode(xn)
        x_vae = self.gen.mean(mu)
        x_roll = self.gen.mean(self._latent_rollout(mu[:, 0], batch.a_n))
        # the training loss at the posterior mean (no sampling), for early stopping
        nll = self.gen.nll(mu.reshape(B * K, 1, self.n_z), xn.reshape(B * K, -1)).view(B, K)
        kl = 0.5 * (mu * mu + logvar.exp() - 1.0 - logvar).sum(-1)
        loss = (nll + self.cfg.vae_beta * kl).sum(1).mean() + ((x_roll - xn) ** 2).sum(-1).sum(1).mean()
        return {
            "loss": float(loss),
            "recon_rms": float((x_roll - xn).pow(2).mean().sqrt()),  # K-step rollout via the latent
            "recon_rms_raw": float(((x_roll - xn) * self.x_std).pow(2).mean().sqrt()),
            "vae_recon_rms": float((x_vae - xn).pow(2).mean().sqrt()),
        }

    @torch.no_grad()
    def latent(self, batch: Any, generator: torch.Generator | None = None) -> Tensor:
        return self.encode(batch.xn)[0]

    def initial_state(self, x_hist: Tensor, n: int, generator: torch.Generator | None = None,
                      h_hist: Tensor | None = None) -> Tensor:
        """n samples of q(z | x_last) from the VAE encoder."""
        xn = self.normalise(self._check_hist(x_hist)[-1])
        with torch.no_grad():
            mu, logvar = self.encode(xn)
            eps = torch.randn(int(n), self.n_z, generator=generator)
            return mu + torch.exp(0.5 * logvar) * eps

    def step(self, state: Tensor, u: Tensor, noise: Tensor | None = None) -> Tensor:
        return self.dyn.euler(state, self._control_in(u), self.dt)

    def root_motion(self, state: Tensor) -> Tensor:
        idx = self.rm_index
        return (self.gen.mean(state, idx) * self.x_std[idx] + self.x_mean[idx]) * self.rm_sign

    def decode(self, state: Tensor) -> Tensor:
        return self.gen.mean(state) * self.x_std + self.x_mean
