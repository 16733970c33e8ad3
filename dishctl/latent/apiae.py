"""DISH's internal model: a command-conditioned latent SDE learned with the Adaptive Path-Integral
Autoencoder (APIAE; Ha, Park et al., NeurIPS 2018, and DISH Sec. 3.2 / App. "Self-supervised
learning of latent dynamical models").

Generative model (paper Eq. prior, in the Euler form of the authors' code):

    z_{k+1} = z_k + (A(z_k) z_k + b(z_k)) dt + sigma(z_k) h_k dt + sigma(z_k) dw_k,  dw ~ N(0, dt I)
    z_1 ~ p0 = N(0, p0_var I),       x_k ~ N(mu(z_k), diag(exp(2 log_std(z_k))))

Proposal (paper Eq. proposal): the same SDE with the control h_k + u_k and z_1 ~ q0 = N(mu_hat,
Sigma_hat); the backward RNN gives q0 and the feed-forward u_hat, and R-1 path-integral adaptations
refine them (authors' `Update`): mu_hat <- (1 - eta) mu_hat + eta sum_l alpha_l z_1^l,
u_k <- u_k + eta sum_l alpha_l dw_k^l / dt, with eta the update rate and alpha the final particle
weights. The loss is minus the ELBO of the last pass (paper Eq. elbo),

    ELBO = E_q[ log p(x_{1:K} | z_{1:K}) + log p0(z_1)/q0(z_1) - sum_k (1/2 |u_k|^2 dt + u_k^T dw_k) ],

estimated as a particle filter's log normaliser (sum over steps of log mean weight, the authors'
'af' bound) with resampling whenever the effective sample size drops below `ess_threshold * L`.

`apiae.noise_dt = 1` gives the noise increment unit variance per step instead (dw ~ N(0, I), the
noise term sigma dw dt): the paper's discrete Eq. (prior) z' = f(z) + sigma(z)(h + w), in which h and
w have the same scale and a control u costs |u|^2 / 2 per step (the default, dt, makes one step's
noise sqrt(1/dt) times the command and u 1/dt times cheaper).

The command h is NOT a parameter of the posterior: it shifts the control prior from N(0, I) to
N(h, I) (paper footnote), so u is the posterior's deviation from the commanded input.

Features are normalised inside the model (mean/std of the training data, stored as buffers);
`decode` and `root_motion` return raw units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dishctl.errors import DataError, SchemaError
from dishctl.latent.base import InternalModel
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta, load_weights, read_payload, save_model
from dishctl.latent.nets import BackwardRNN, GaussianDecoder, LocallyLinear
from dishctl.latent.pathloss import path_mse
from dishctl.particles import systematic_resample
from dishctl.registry import DISH


@dataclass
class PassResult:
    """One path-integral pass over a batch of windows."""

    bound: Tensor  # (B,) log-normaliser estimate of the ELBO
    logw: Tensor  # (B, L) final normalised log weights
    z0: Tensor  # (B, L, n_z) initial states of the final particles' lineages
    dw: Tensor  # (B, L, K-1, n_u) noise of the final particles' lineages
    z_last: Tensor  # (B, L, n_z) final particles
    ess: Tensor  # (B,) mean effective sample size over steps
    path: Tensor | None  # (B, L, K, n_z) lineages, when asked for


@dataclass
class ElboResult:
    """The APIAE objective of a batch and what the diagnostics need."""

    elbo: Tensor  # (B,) ELBO of the last pass (the training objective)
    elbo_first: Tensor  # (B,) ELBO of the first pass (what R = 1 would report)
    ess: Tensor  # (B,) mean ESS of the last pass
    last: PassResult
    uff: Tensor | None = None  # (B, K-1, n_u) the feed-forward controls of the last pass (after the adaptations)


class DishModel(InternalModel):
    """APIAE latent SDE with the planner interface of `InternalModel` (state = z, control = h)."""

    kind = DISH
    control = "h"

    # Buffers, registered in __init__; declared so they type as Tensor, not Tensor | Module.
    x_mean: Tensor
    x_std: Tensor
    rm_index: Tensor
    rm_sign: Tensor

    def __init__(self, cfg: APIAEConfig, meta: ModelMeta, seed: int = 0):
        super().__init__()
        if meta.n_h != cfg.n_h:
            raise SchemaError(f"model config n_h={cfg.n_h} but the data has n_h={meta.n_h}")
        self.cfg, self.meta = cfg, meta
        self.n_x, self.n_z = meta.n_x, cfg.n_z
        self.n_u = self.n_noise = cfg.n_h
        self.n_state = cfg.n_z
        self.dt = float(cfg.dt)
        # variance of one step's noise increment dw (command units): dt (authors' code) or 1 (paper Eq.)
        self.noise_dt = float(cfg.noise_dt) if cfg.noise_dt is not None else self.dt
        g = torch.Generator().manual_seed(int(seed))
        self.dyn = LocallyLinear(cfg.n_z, cfg.n_h, cfg.n_linear, cfg.init_A, cfg.init_sigma, g)
        self.gen = GaussianDecoder(cfg.n_z, meta.n_x, cfg.gen_hidden, cfg.log_std_min, g)
        self.inf = BackwardRNN(meta.n_x, cfg.rnn_hidden, cfg.n_z, cfg.n_h, g)
        self.register_buffer("x_mean", torch.zeros(meta.n_x))
        self.register_buffer("x_std", torch.ones(meta.n_x))
        self.register_buffer("rm_index", torch.tensor(meta.root_motion_index, dtype=torch.long))
        self.register_buffer("rm_sign", torch.tensor(meta.root_motion_sign, dtype=torch.float32))
        if cfg.root_motion_weight != 1.0:
            w = torch.ones(meta.n_x)
            w[self.rm_index] = float(cfg.root_motion_weight)
            self.gen.set_feature_weight(w)

    # ---------------------------------------------------------------- data normalisation
    def set_normalisation(self, x_mean: Tensor | np.ndarray, x_std: Tensor | np.ndarray, **_: Any) -> None:
        """Store the training data's feature mean/std (the model works in normalised units)."""
        with torch.no_grad():
            self.x_mean.copy_(torch.as_tensor(x_mean, dtype=torch.float32))
            self.x_std.copy_(torch.as_tensor(x_std, dtype=torch.float32).clamp_min(1e-6))

    def normalise(self, x: Tensor) -> Tensor:
        return (x - self.x_mean) / self.x_std

    # ---------------------------------------------------------------- the APIAE objective
    def _pass(self, xn: Tensor, h: Tensor, mu0: Tensor, var0: Tensor, uff: Tensor, L: int,
              generator: torch.Generator | None, keep_path: bool) -> PassResult:
        """One sweep of the particle filter along the window (authors' `Simulate`).

        xn (B, K, n_x) normalised features, h (B, K-1, n_u), mu0/var0 (B, n_z), uff (B, K-1, n_u).
        """
        cfg, dt = self.cfg, self.dt
        B, K, _ = xn.shape
        n_z, n_u = self.n_z, self.n_u
        log_L = math.log(L)
        eps0 = torch.randn(B, L, n_z, generator=generator, dtype=xn.dtype, device=xn.device)
        nd = self.noise_dt
        dw = torch.randn(B, L, K - 1, n_u, generator=generator, dtype=xn.dtype, device=xn.device) * math.sqrt(nd)
        z = mu0.unsqueeze(1) + var0.sqrt().unsqueeze(1) * eps0  # (B, L, n_z)
        z0 = z
        # log q0(z) - log p0(z); the 2 pi terms cancel.
        log_q0 = -0.5 * (eps0 * eps0).sum(-1) - 0.5 * torch.log(var0).sum(-1, keepdim=True)
        log_p0 = -0.5 * (z * z).sum(-1) / cfg.p0_var - 0.5 * n_z * math.log(cfg.p0_var)
        lw = cfg.likelihood_weight
        logw = log_p0 - log_q0 - lw * self.gen.nll(z, xn[:, 0], cfg.grad_row_tol)  # (B, L)
        lse = torch.logsumexp(logw, dim=1)
        bound = lse - log_L
        logw = logw - lse.unsqueeze(1)
        # Inputs and control costs of every step at once: v = h + u + dw/dt enters through sigma(z).
        v = (cfg.command_scale * h + uff).unsqueeze(1) + dw / nd  # (B, L, K-1, n_u)
        u_dw = (uff.unsqueeze(1) * dw).sum(-1)  # (B, L, K-1)
        u_sq = 0.5 * nd * (uff * uff).sum(-1)  # (B, K-1), same for every particle
        ancestors: list[Tensor | None] = []
        path = [z] if keep_path else []
        ess_sum = torch.zeros(B, dtype=xn.dtype, device=xn.device)
        thr = cfg.ess_threshold * L
        arange_L = torch.arange(L, device=xn.device).expand(B, L)
        for k in range(K - 1):
            z = self.dyn.euler(z, v[:, :, k], dt)
            logw = logw - lw * self.gen.nll(z, xn[:, k + 1], cfg.grad_row_tol) - u_dw[:, :, k]
            lse = torch.logsumexp(logw, dim=1)
            bound = bound + lse - u_sq[:, k]
            logw = logw - lse.unsqueeze(1)
            with torch.no_grad():
                ess = 1.0 / torch.exp(2.0 * logw).sum(1)  # (B,)
                ess_sum += ess
                need = ess < thr if cfg.resample else None
            if need is not None and bool(need.any()):
                with torch.no_grad():
                    idx = torch.where(need.unsqueeze(1), systematic_resample(logw, generator), arange_L)
                z = z.gather(1, idx.unsqueeze(-1).expand(B, L, n_z))
                logw = logw.masked_fill(need.unsqueeze(1), -log_L)
                ancestors.append(idx)
            else:
                ancestors.append(None)
            if keep_path:
                path.append(z)
        # Trace the lineages of the final particles back to their z_1 and noises.
        j = arange_L
        dw_l = [dw[:, :, 0]] * (K - 1)
        zs_l: list[Tensor] = [z] * K
        for k in range(K - 2, -1, -1):
            if keep_path:
                zs_l[k + 1] = path[k + 1].gather(1, j.unsqueeze(-1).expand(B, L, n_z))
            anc = ancestors[k]
            if anc is not None:
                j = anc.gather(1, j)
            dw_l[k] = dw[:, :, k].gather(1, j.unsqueeze(-1).expand(B, L, n_u))
        z0_l = z0.gather(1, j.unsqueeze(-1).expand(B, L, n_z))
        if keep_path:
            zs_l[0] = z0_l
        return PassResult(
            bound=bound, logw=logw, z0=z0_l, dw=torch.stack(dw_l, dim=2), z_last=z,
            ess=ess_sum / (K - 1), path=torch.stack(zs_l, dim=2) if keep_path else None,
        )

    def elbo_normalised(self, xn: Tensor, h: Tensor, generator: torch.Generator | None = None,
                        R: int | None = None, L: int | None = None, keep_path: bool = False) -> ElboResult:
        """APIAE ELBO of windows xn (B, K, n_x) (normalised) under commands h (B, K-1, n_h).

        R passes (R-1 adaptations) of L particles each; only the last pass is returned in full.
        With cfg.adapt_grad == 'envelope' the adaptations run without a graph and the adapted
        q0 mean / controls enter the last pass as u_hat + const (straight-through to the RNN)."""
        cfg = self.cfg
        R = cfg.R if R is None else int(R)
        L = cfg.L if L is None else int(L)
        if xn.dim() != 3 or xn.shape[-1] != self.n_x:
            raise DataError(f"windows must be (B, K, {self.n_x}), got {tuple(xn.shape)}")
        if h.shape != (xn.shape[0], xn.shape[1] - 1, self.n_u):
            raise DataError(f"commands must be (B, K-1, {self.n_u}) = {(xn.shape[0], xn.shape[1] - 1, self.n_u)}, got {tuple(h.shape)}")
        mu0, var0, uff = self.inf(xn)
        first: Tensor | None = None
        envelope = cfg.adapt_grad == "envelope" and torch.is_grad_enabled()
        for r in range(R):
            last = r == R - 1
            if envelope and not last:
                with torch.no_grad():
                    res = self._pass(xn, h, mu0, var0, uff, L, generator, keep_path=False)
            else:
                res = self._pass(xn, h, mu0, var0, uff, L, generator, keep_path=keep_path and last)
            if first is None:
                first = res.bound
            if last:
                break
            alpha = res.logw.exp().unsqueeze(-1)  # (B, L, 1)
            d_mu = cfg.update_rate * ((alpha * res.z0).sum(1) - mu0)
            d_u = cfg.update_rate * (alpha.unsqueeze(-1) * res.dw).sum(1) / self.noise_dt
            if envelope:
                d_mu, d_u = d_mu.detach(), d_u.detach()
            mu0, uff = mu0 + d_mu, uff + d_u
        assert first is not None  # set by the first pass (R >= 1)
        return ElboResult(elbo=res.bound, elbo_first=first, ess=res.ess, last=res, uff=uff)

    def elbo(self, x: Tensor, h: Tensor, generator: torch.Generator | None = None, **kw: Any) -> ElboResult:
        """`elbo_normalised` on raw features x (B, K, n_x)."""
        return self.elbo_normalised(self.normalise(x), h, generator, **kw)

    def reconstruct_normalised(self, xn: Tensor, h: Tensor, generator: torch.Generator | None = None,
                               R: int | None = None) -> tuple[Tensor, Tensor, ElboResult]:
        """Posterior-mean reconstruction (B, K, n_x) (normalised) and posterior-mean latent path
        (B, K, n_z): weights of the last pass applied to the decoded lineages."""
        res = self.elbo_normalised(xn, h, generator, R=R, keep_path=True)
        alpha = res.last.logw.exp()[..., None, None]  # (B, L, 1, 1)
        path = res.last.path  # (B, L, K, n_z)
        assert path is not None  # kept: keep_path=True
        x_hat = (alpha * self.gen.mean(path)).sum(1)
        z_mean = (alpha * path).sum(1)
        return x_hat, z_mean, res

    # ---------------------------------------------------------------- what the fit loop calls
    def loss(self, batch: Any, generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, float]]:
        """Minus the APIAE ELBO (nats per window), averaged over the batch; plus `batch.path_weight`
        times the open-loop path MSE of `batch.path` when the batch carries path-loss starts
        (fit_latent.objective 'elbo+path', `dishctl.latent.pathloss`)."""
        res = self.elbo_normalised(batch.xn, batch.h, generator)
        loss = -res.elbo.mean()
        elbo = -loss.item()
        stats = {"elbo": elbo, "ess": float(res.ess.mean())}
        path = getattr(batch, "path", None)
        if path is not None and len(path):
            mse = path_mse(self, path)
            loss = loss + batch.path_weight * mse
            stats["path_mse"] = mse.item()
        return loss, {"loss": loss.item(), **stats}

    @torch.no_grad()
    def evaluate(self, batch: Any, generator: torch.Generator | None = None, R: int | None = None) -> dict[str, float]:
        """Held-out ELBO (last and first pass) and posterior-mean reconstruction RMS, with R passes
        (None: the model's own cfg.R)."""
        x_hat, _, res = self.reconstruct_normalised(batch.xn, batch.h, generator, R=R)
        err = x_hat - batch.xn
        return {
            "elbo": float(res.elbo.mean()),
            "elbo_first_pass": float(res.elbo_first.mean()),
            "ess": float(res.ess.mean()),
            "recon_rms": float(err.pow(2).mean().sqrt()),  # normalised units = fraction of data std
            "recon_rms_raw": float((err * self.x_std).pow(2).mean().sqrt()),
        }

    @torch.no_grad()
    def latent(self, batch: Any, generator: torch.Generator | None = None) -> Tensor:
        """Posterior-mean latent path (B, K, n_z) of each window."""
        return self.reconstruct_normalised(batch.xn, batch.h, generator)[1]

    # ---------------------------------------------------------------- planner interface
    def initial_state(self, x_hist: Tensor, n: int, generator: torch.Generator | None = None,
                      h_hist: Tensor | None = None, passes: int | None = None) -> Tensor:
        """n particles of z at the LAST frame of `x_hist` (T, n_x) raw features (oldest first).

        Runs the APIAE inference (R passes, or `passes`) on the last min(T, K) frames with
        max(n, L) particles and resamples n of the final particles by their weights. `h_hist`
        (T, n_h) are the commands that were applied (the last one is unused); None means h = 0."""
        dev = self.x_mean.device
        x_hist = torch.as_tensor(x_hist, dtype=torch.float32, device=dev)
        if x_hist.dim() != 2 or x_hist.shape[1] != self.n_x or x_hist.shape[0] < 1:
            raise DataError(f"x_hist must be (T >= 1, {self.n_x}), got {tuple(x_hist.shape)}")
        if not torch.isfinite(x_hist).all():
            raise DataError("x_hist contains NaN or inf")
        T = min(x_hist.shape[0], self.cfg.K)
        xn = self.normalise(x_hist[-T:]).unsqueeze(0)  # (1, T, n_x)
        if h_hist is None:
            h = torch.zeros(1, T - 1, self.n_u, device=dev)
        else:
            h = torch.as_tensor(h_hist, dtype=torch.float32, device=dev).reshape(-1, self.n_u)[-T:][:-1].unsqueeze(0)
        L = max(int(n), self.cfg.L)
        with torch.no_grad():
            if T == 1:
                mu0, var0, _ = self.inf(xn)
                z = mu0 + var0.sqrt() * torch.randn(L, self.n_z, generator=generator, device=dev)
                logw = -self.cfg.likelihood_weight * self.gen.nll(z.unsqueeze(0), xn[:, 0])  # (1, L): condition on the frame
                logw = logw - torch.logsumexp(logw, 1, keepdim=True)
                z_last = z.unsqueeze(0)
            else:
                res = self.elbo_normalised(xn, h, generator, R=passes, L=L).last
                z_last, logw = res.z_last, res.logw
            idx = torch.multinomial(logw.exp()[0], int(n), replacement=True, generator=generator)
        return z_last[0, idx].contiguous()

    def step(self, state: Tensor, u: Tensor, noise: Tensor | None = None) -> Tensor:
        """z' = z + (A z + b) dt + sigma (h dt + sqrt(dt) noise): state (N, n_z), u = h (N, n_h),
        noise (N, n_h) standard normal (the dw of the SDE divided by sqrt(dt)) or None."""
        v = u * self.cfg.command_scale if self.cfg.command_scale != 1.0 else u
        if noise is not None:
            v = v + noise / math.sqrt(self.noise_dt)
        return self.dyn.euler(state, v, self.dt)  # fused z + dt f(z, v): ~3x the unfused planner step

    def root_motion(self, state: Tensor) -> Tensor:
        """(N, n_z) -> (N, 3) (v_fwd, v_left, yaw_rate), decoding only the 3 root-motion outputs.

        The planner calls this N x K_plan times a plan, so the 3 decoder rows, the feature
        de-normalisation and the signs are folded into one (3, 128) map applied to the transposed
        hidden layer (128, N): two GEMMs, no per-feature work.
        """
        idx = self.rm_index
        scale = self.x_std[idx] * self.rm_sign  # (3,)
        hid = torch.addmm(self.gen.l1.bias[:, None], self.gen.l1.weight, state.reshape(-1, state.shape[-1]).t()).tanh()
        w2 = self.gen.l2.weight[idx] * scale[:, None]  # (3, 128)
        b2 = self.gen.l2.bias[idx] * scale + self.x_mean[idx] * self.rm_sign  # (3,)
        return torch.addmm(b2[:, None], w2, hid).t().reshape(*state.shape[:-1], 3)

    def decode(self, state: Tensor) -> Tensor:
        """(N, n_z) -> (N, n_x) raw feature means."""
        return self.gen.mean(state) * self.x_std + self.x_mean

    # ---------------------------------------------------------------- persistence
    def config_dict(self) -> dict[str, Any]:
        return self.cfg.model_dump(mode="json")

    def save(self, path: str | Path) -> None:
        save_model(self, path)

    @classmethod
    def from_payload(cls, payload: dict[str, Any], source: str = "") -> "DishModel":
        model = cls(APIAEConfig(**payload["config"]), payload["meta"])
        return load_weights(model, payload["state"], source)

    @classmethod
    def load(cls, path: str | Path) -> "DishModel":
        return cls.from_payload(read_payload(path, expect_kind=cls.kind), source=str(path))
