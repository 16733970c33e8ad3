"""Particle-filter planning in the internal model's state space (Algorithm 1, Sec. 3.3).

For every particle i = 1..N (all at once, batched):
    z_1^(i) ~ q(. | x_hist)                                   (model.initial_state)
    for k = 1..K_plan:
        w_k^(i) ~ N(0, noise_scale^2 I)                      (exploration noise of the command)
        u_k^(i) = u_nom_k + w_k^(i)
        z_{k+1}^(i) = model.step(z_k^(i), u_k^(i))           (Alg. 1 line 5; f + sigma (h + w))
        (v_fwd, v_left, yaw_rate) = model.root_motion(z)     (only what the path reward needs)
        yaw += yaw_rate dt;  p += R(yaw) (v_fwd, v_left) dt   (horizontal root path)
        log W^(i) += r_k(p^(i)) / lambda                     (Alg. 1 line 7, in log space)
        normalise; resample the whole histories when ESS < threshold N       (lines 9-10)
    u*_k = sum_i W^(i) u_k^(i)                               (line 12: h_1* = h_nom + E_W[w_1])

Resampling a history is done by keeping each step's values in that step's particle order and the
resampling ancestors, and gathering every final particle's lineage once at the end (what copying
the histories at each resampling would give, bit for bit, at O(K N) instead of O(K^2 N) memory
traffic; tests/test_planning_planner_identity.py keeps the copying filter as the reference).

Iterating the pass around the previous u* is adaptive path-integral control; `resample=False`
keeps the weights only (the cross-entropy flavour). Everything is (N, ...) tensors: there is no
Python loop over particles, only over the K_plan steps.

Two choices beyond the algorithm box, both configurable (PlannerConfig): the exploration noise
can be held for `hold_steps` model steps (the controller holds each command for a whole
replanning period, 10 steps at 1 Hz, and the plan should predict that), and the nominal u_nom is
the previous plan shifted by the elapsed time (`warm_start`; u_nom = 0 reproduces Alg. 1).

Weights are kept as log-weights shifted by their maximum, so rewards of -1e5 (crash) for all
particles do not produce NaNs.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.particles import systematic_resample as resample_rows
from dishctl.planning.config import PlannerConfig
from dishctl.planning.rewards import TaskReward
from dishctl.registry import DISH


@dataclass
class Plan:
    """Result of one planning call.

    u: (K, n_u) weighted-mean control sequence u*_{1:K}; u[0] is the command to apply.
    path: (K+1, 3) weighted-mean planned root pose (X, Y, yaw), row 0 = the current pose.
    samples: (S, K+1, 2) a few particle paths (for plots).
    expected_return: weighted mean of sum_k r_k over the final particles.
    ess_min: smallest effective sample size seen (fraction of N).
    n_resample: how many resampling steps happened.
    """

    u: np.ndarray
    path: np.ndarray
    samples: np.ndarray
    expected_return: float
    ess_min: float
    n_resample: int
    info: dict = field(default_factory=dict)

    @property
    def u_first(self) -> np.ndarray:
        return self.u[0]


def systematic_resample(logw: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Indices (N,) drawn by systematic resampling from log-weights (N,) (normalised here)."""
    return resample_rows((logw - torch.logsumexp(logw, 0)).unsqueeze(0), generator)[0]


def shift_controls(u: np.ndarray, steps: float) -> np.ndarray:
    """Shift a (K, n_u) control sequence `steps` model steps into the past (fractional steps are
    interpolated linearly), holding the last value: the warm start of the next plan."""
    K = u.shape[0]
    t = np.arange(K) + steps
    idx = np.arange(K)
    return np.stack([np.interp(t, idx, u[:, j]) for j in range(u.shape[1])], axis=1)


class ParticlePlanner:
    """Algorithm 1 for any `InternalModel` (searches h for dish/shs, a for sas/zaz)."""

    def __init__(self, model: InternalModel, config: PlannerConfig | None = None, generator: torch.Generator | None = None):
        self.model = model
        self.cfg = config or PlannerConfig()
        self.device = torch.device(self.cfg.device)
        if generator is not None and generator.device.type != self.device.type:
            # torch draws on a device only from a generator of that device: derive one, seeded
            # from the given generator so the run stays reproducible
            g = torch.Generator(device=self.device)
            g.manual_seed(int(torch.randint(0, 2**62, (1,), generator=generator)))
            generator = g
        self.generator = generator
        self.dt = float(model.dt)
        self.n_u = int(model.n_u)
        takes_passes = "passes" in inspect.signature(model.initial_state).parameters
        self._infer_kw = {"passes": self.cfg.infer_passes} if self.cfg.infer_passes and takes_passes else {}
        # Exploration scale and centre per control dimension (see plan()).
        a_mean, a_std = getattr(model, "a_mean", None), getattr(model, "a_std", None)
        if model.control == "a" and isinstance(a_std, torch.Tensor) and a_std.numel() == self.n_u:
            self._u_scale = self.cfg.noise_scale * a_std.detach().float().to(self.device)
            # an action-searching model with the action std has its mean too (latent baselines' buffers)
            self._u_center = cast(torch.Tensor, a_mean).detach().float().to(self.device)
        else:
            self._u_scale = torch.full((self.n_u,), self.cfg.noise_scale, device=self.device)
            self._u_center = torch.zeros(self.n_u, device=self.device)

    @torch.inference_mode()
    def plan(
        self,
        x_hist: torch.Tensor | np.ndarray,
        pose: np.ndarray,
        reward: TaskReward,
        nominal: np.ndarray | None = None,
        hold_steps: int | None = None,
        h_hist: np.ndarray | None = None,
    ) -> Plan:
        """Plan from raw features x_hist (T, n_x) (oldest first) and the current planar pose
        (3,) = (X, Y, yaw); `reward` is already anchored at the current time. `nominal` (K, n_u)
        centres the exploration (default zero). `hold_steps` overrides the config's: each sampled
        exploration noise is held for that many model steps, so a plan whose first command is
        held for a whole replanning period by the controller also holds it in the prediction.
        `h_hist` (T, n_u): the controls applied during x_hist, for models whose inference uses them.

        Action-searching models (control 'a') are explored around their action mean a_mean with
        noise noise_scale * a_std per dimension (raw PD targets differ in scale per joint)."""
        cfg, K, _N = self.cfg, self.cfg.horizon, self.cfg.n_particles
        if nominal is None:
            u_nom = self._u_center.expand(K, self.n_u).clone()
        else:
            u_nom = torch.as_tensor(np.asarray(nominal, dtype=np.float32), device=self.device)
        if u_nom.shape != (K, self.n_u):
            raise ValueError(f"nominal controls must be ({K}, {self.n_u}), got {tuple(u_nom.shape)}")
        x_hist = torch.as_tensor(np.asarray(x_hist, dtype=np.float32) if not isinstance(x_hist, torch.Tensor) else x_hist, device=self.device)
        hold = hold_steps or cfg.hold_steps or 1
        out: Plan | None = None
        for _ in range(cfg.iterations):
            z0 = self._initial_particles(x_hist, h_hist)
            out = self._one_pass(z0, pose, reward, u_nom, hold)
            u_nom = torch.as_tensor(out.u, device=self.device)
        assert out is not None  # PlannerConfig.iterations > 0
        return out

    def _initial_particles(self, x_hist, h_hist) -> torch.Tensor:
        """z_1^(i) ~ q(. | x_hist) (Alg. 1 line 1): (N, n_state)."""
        N, g = self.cfg.n_particles, self.generator
        n = min(self.cfg.n_infer or N, N)
        kw: dict[str, Any] = dict(self._infer_kw)
        if h_hist is not None:
            kw["h_hist"] = torch.as_tensor(np.asarray(h_hist, dtype=np.float32))
        z = self.model.initial_state(x_hist, n, g, **kw).to(self.device)  # (n, n_state)
        if n < N:
            z = z[torch.randint(n, (N,), generator=g, device=self.device)]
        return z

    def _one_pass(self, z, pose, reward, u_nom, hold: int) -> Plan:
        cfg, K, N, dt, dev, g = self.cfg, self.cfg.horizon, self.cfg.n_particles, self.dt, self.device, self.generator
        model = self.model
        fast = folded_dish_dynamics(model)
        if fast is not None:  # the state carries a trailing 1 (the biases ride in the GEMMs)
            step, root_motion = fast
            z = torch.cat([z, torch.ones(z.shape[0], 1, dtype=z.dtype, device=z.device)], 1)
        else:
            step, root_motion = model.step, folded_root_motion(model)

        # Per-step values in the particle order of their step, and the resampling ancestors:
        # the whole histories are gathered along the lineages once at the end (O(K N)) instead of
        # reordering the histories at every resampling (O(K^2 N) copies).
        us: list[torch.Tensor] = []  # (N, n_u) controls applied at step k
        xys: list[torch.Tensor] = []  # (N, 2) planar position after step k
        yaws: list[torch.Tensor] = []  # (N,) heading after step k
        ancestors: list[torch.Tensor | None] = []  # (N,) indices taken after step k, or None
        pose0 = torch.as_tensor(np.asarray(pose, dtype=np.float32), device=dev)
        xy = pose0[:2].expand(N, 2)  # (N, 2)
        yaw = pose0[2].expand(N)  # (N,)
        logw = torch.full((N,), -math.log(N), device=dev)
        ret = torch.zeros(N, device=dev)  # sum_k r_k per particle history
        ess_min, n_res = 1.0, 0
        clamp = cfg.u_bound is not None and model.control == "h"
        lo, hi = (-cfg.u_bound, cfg.u_bound) if clamp and cfg.u_bound is not None else (None, None)
        u_rows = u_nom.unbind(0)  # K views of (n_u,)
        draw_model_noise = bool(cfg.model_noise and model.n_noise)

        # cos(yaw + off) = (cos, sin, -sin, cos): the heading rotation in one kernel
        rot_off = torch.tensor([0.0, -0.5 * math.pi, 0.5 * math.pi, 0.0], device=dev)
        inv_T = 1.0 / cfg.temperature
        for k in range(K):
            if k % hold == 0:
                w = torch.randn(N, self.n_u, generator=g, device=dev).mul_(self._u_scale)  # (N, n_u)
            u = torch.add(w, u_rows[k])
            if clamp:
                u.clamp_(lo, hi)
            dw = torch.randn(N, model.n_noise, generator=g, device=dev) if draw_model_noise else None
            z = step(z, u, dw)
            m = root_motion(z)  # (N, 3): v_fwd, v_left, yaw_rate
            v_fwd, v_left, yaw_rate = m.unbind(1)
            yaw = torch.add(yaw, yaw_rate, alpha=dt)
            rot = torch.cos(yaw.unsqueeze(1) + rot_off)  # (N, 4) = (c, s, -s, c)
            d = rot[:, :2] * v_fwd.unsqueeze(1)
            d.addcmul_(rot[:, 2:], v_left.unsqueeze(1))  # R(yaw) (v_fwd, v_left)
            xy = torch.add(xy, d, alpha=dt)
            us.append(u)
            xys.append(xy)
            yaws.append(yaw)
            r = reward(k + 1, xy, yaw)  # (N,)
            ret.add_(r)
            logw = torch.add(logw, r, alpha=inv_T)
            # ESS = (sum w)^2 / sum w^2 from exponentials shifted by the max; the log-weights are
            # only kept max-shifted (normalised at the end): torch.logsumexp on a vector costs
            # several times these few kernels
            logw = logw - logw.max()
            e = torch.exp(logw)
            s1 = e.sum()
            ess = float(s1 * s1 / torch.dot(e, e)) / N  # fraction of N
            ess_min = min(ess_min, ess)
            if cfg.resample and k < K - 1 and ess < cfg.ess_threshold:
                idx = systematic_resample(logw, g)
                # the held noise travels with its particle, so resampled blocks stay constant
                z, xy, yaw, ret, w = z[idx], xy[idx], yaw[idx], ret[idx], w[idx]
                ancestors.append(idx)
                logw = torch.full((N,), -math.log(N), device=dev)
                n_res += 1
            else:
                ancestors.append(None)

        # lineage of every final particle at each step: J[k] indexes step k's particle order
        j = torch.arange(N, device=dev)
        J = [j] * K
        for k in range(K - 2, -1, -1):
            a_k = ancestors[k]
            if a_k is not None:
                j = a_k[j]
            J[k] = j
        # row k * N + J[k][n] of the step-major stacks is final particle n's value at step k: one
        # index_select per history (a gather along dim 0 of (N, K, .) is several times slower)
        flat = (torch.stack(J, 1) + torch.arange(0, K * N, N, device=dev)).view(-1)  # (N * K,)
        U = torch.cat(us).index_select(0, flat).view(N, K, self.n_u)  # (N, K, n_u)
        P = torch.empty(N, K + 1, 3, device=dev)  # (N, K+1, 3) planar pose (X, Y, yaw)
        P[:, 0] = pose0
        P[:, 1:, :2] = torch.cat(xys).index_select(0, flat).view(N, K, 2)
        P[:, 1:, 2] = torch.cat(yaws).index_select(0, flat).view(N, K)

        if cfg.select == "mode":  # only the best history's neighbourhood (no mean across modes)
            best = int(torch.argmax(ret))
            d2 = (P[:, 1:, :2] - P[best, 1:, :2]).square().sum(-1).mean(1)  # (N,) mean squared path distance
            keep = d2 <= cfg.mode_radius**2
            keep[best] = True  # even if its own path is NaN, the best history stays
            logw = torch.where(keep, logw, torch.full_like(logw, -math.inf))
        W = torch.softmax(logw, 0)  # (N,) normalised
        u_star = torch.einsum("n,nkj->kj", W, U)  # (K, n_u)
        path = torch.einsum("n,nkj->kj", W, P)  # (K+1, 3)
        # Mean heading by circular mean, not the linear mean of unwrapped yaws of diverging particles.
        path[:, 2] = torch.atan2(torch.einsum("n,nk->k", W, torch.sin(P[:, :, 2])), torch.einsum("n,nk->k", W, torch.cos(P[:, :, 2])))
        S = min(cfg.n_paths_kept, N)
        if S:
            pick = torch.multinomial(W, S, replacement=True, generator=g)
            samples = P[pick, :, :2].cpu().numpy()
        else:
            samples = np.zeros((0, K + 1, 2), dtype=np.float32)
        return Plan(
            u=u_star.cpu().numpy(),
            path=path.cpu().numpy(),
            samples=samples,
            expected_return=float((W * ret).sum()),
            ess_min=ess_min,
            n_resample=n_res,
        )


def _folded_decoder(model: InternalModel) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """(W1, b1, w2, b2) of the root-motion decoder hidden = tanh(W1 z + b1), motion = w2 hidden + b2,
    with the decoder rows, feature de-normalisation and signs folded into (w2, b2); None for a model
    without that structure (`gen.l1`, `gen.l2`, `rm_index`, `rm_sign`, `x_mean`, `x_std`)."""
    gen: Any = getattr(model, "gen", None)  # the decoder module, whatever its class (checked below)
    names = ("rm_index", "rm_sign", "x_mean", "x_std")
    if not (hasattr(gen, "l1") and hasattr(gen, "l2") and all(isinstance(getattr(model, n, None), torch.Tensor) for n in names)):
        return None
    idx, rm_sign, x_mean, x_std = (cast(torch.Tensor, getattr(model, n)) for n in names)  # Tensors: checked above
    scale = x_std[idx] * rm_sign  # (3,)
    w2 = gen.l2.weight[idx] * scale[:, None]  # (3, 128)
    b2 = (gen.l2.bias[idx] * scale + x_mean[idx] * rm_sign)[:, None]  # (3, 1)
    return gen.l1.weight, gen.l1.bias[:, None], w2, b2


def folded_root_motion(model: InternalModel):
    """`model.root_motion` as a function, with the per-call constant work done once per plan.

    DishModel.root_motion decodes the 3 root-motion outputs through a (3, 128) map it rebuilds
    on every call from the decoder's last layer, the feature std / mean and the signs (a handful
    of small kernels; at K_plan = 50 a quarter of a 1024-particle plan). For a model with that
    structure (`gen.l1`, `gen.l2`, `rm_index`, `rm_sign`, `x_mean`, `x_std`) the map is built
    here once and the same operations run per step, so the values are the model's own
    (checked on the first call; any other model keeps its own `root_motion`)."""
    dec = _folded_decoder(model)
    if dec is None:
        return model.root_motion
    W1, b1, w2, b2 = dec

    def root_motion(z: torch.Tensor) -> torch.Tensor:  # (N, n_z) -> (N, 3)
        hid = torch.addmm(b1, W1, z.t()).tanh_()  # (128, N)
        return torch.addmm(b2, w2, hid).t()

    probe = torch.zeros(2, W1.shape[1], device=W1.device)
    if not torch.equal(root_motion(probe), model.root_motion(probe)):
        return model.root_motion
    return root_motion


def folded_dish_dynamics(model: InternalModel):
    """(step, root_motion) of a DISH model on an augmented state [z, 1] (N, n_z + 1), with the
    same values as `model.step` / `model.root_motion` on z, bit for bit, or None for any other model.

    The two small GEMMs of a step whose bias broadcasts over the particles (the gate logits
    Wg z + cg and the decoder's hidden layer W1 z + b1) are `addmm`s that first copy the bias into
    every column of the output; with the trailing 1 the bias is one more column of the weight and
    each is a plain `mm` (the same sum of products, the bias added last: checked on the first call,
    with the fallback when a BLAS orders it otherwise). The 1 is also the 1 of the dynamics'
    features phi = [z, 1, v]."""
    dyn: Any = getattr(model, "dyn", None)
    dec = _folded_decoder(model)
    if (getattr(model, "kind", None) != DISH or dec is None or not hasattr(dyn, "gate") or not hasattr(dyn, "M")
            or dyn.n_x > dyn.n_linear):
        return None
    n_z, dt, noise_dt = int(dyn.n_x), float(model.dt), float(getattr(model, "noise_dt", model.dt))
    scale = float(getattr(getattr(model, "cfg", None), "command_scale", 1.0))
    Wg = torch.cat([dyn.gate.weight, dyn.gate.bias[:, None]], 1).t().contiguous()  # (n_z + 1, n_m)
    Mv = dyn.M.view(dyn.n_linear, -1)  # (n_m, P * n_z), P = n_z + 1 + n_v
    W1, b1, w2, b2 = dec
    W1 = torch.cat([W1, b1], 1).contiguous()  # (128, n_z + 1)

    def step(za: torch.Tensor, u: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        v = u * scale if scale != 1.0 else u
        if noise is not None:
            v = v + noise / math.sqrt(noise_dt)
        N = za.shape[0]
        alpha = torch.softmax(torch.mm(za, Wg), dim=-1)  # (N, n_m)
        C = (alpha @ Mv).view(N, -1, n_z)  # (N, P, n_z)
        phi = torch.cat([za, v], 1)  # [z, 1, v]
        out = torch.empty_like(za)
        out[:, n_z] = 1.0
        dz = torch.bmm(phi.unsqueeze(1), C).view(N, n_z).mul_(dt)
        torch.add(dz, za[:, :n_z], out=out[:, :n_z])
        return out

    def root_motion(za: torch.Tensor) -> torch.Tensor:  # (N, n_z + 1) -> (N, 3)
        hid = torch.mm(W1, za.t()).tanh_()  # (128, N)
        return torch.addmm(b2, w2, hid).t()

    probe = torch.randn(64, n_z, generator=torch.Generator(device=W1.device).manual_seed(0), device=W1.device)
    probe_a = torch.cat([probe, torch.ones(64, 1, device=W1.device)], 1)
    u = torch.linspace(-1.5, 1.5, 64, device=W1.device)[:, None].expand(64, int(model.n_u)).contiguous()
    out = step(probe_a, u)
    same = (torch.equal(out[:, :n_z], model.step(probe, u)) and bool((out[:, n_z] == 1).all())
            and torch.equal(root_motion(probe_a), model.root_motion(probe)))
    return (step, root_motion) if same else None
