"""Multi-task PPO for pi(a|s,h) as DeepMimic runs it (paper Sec. 3.3, App. low-level).

One iteration = one batch of ~`batch_size` samples from all workers, one pass (`epochs`) of
minibatch steps; at each step the critics get a step on `minibatch_size` samples and the actor a
step on `minibatch_size` *exploratory* samples (DeepMimic's exploration-rate masking: steps that
took the mean action carry no information about the ratio and are left out of the actor loss).

Targets: TD(lambda) returns, G_k = r_k + gamma ((1 - lambda) V(s_{k+1}) + lambda G_{k+1}),
with V(s_end) = fail_value after a fall, V(final state) after a time-limit truncation and
V(s_last) at the segment's end (bootstrap). Each sample is valued by the critic of its own task.
Advantage A = G - V, normalised over the exploratory samples and clipped to +-norm_adv_clip.
With `desired_kl` the actor's step adapts after every minibatch (rsl_rl's schedule): the exact
KL(pi_old || pi) = |mu - mu_old|^2 / (2 noise^2) of the fixed-std Gaussians is compared with the
target, and the step is divided by 1.5 above twice the target, multiplied by 1.5 below half of it.
Losses: critic 0.5 mean (norm(G) - V_norm(s))^2; actor -mean(min(A rho, A clip(rho, 1-eps, 1+eps)))
+ the bound penalty 0.5 mean sum (violation of the normalised action bounds)^2 + weight decay.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from dishctl.rl.config import NetworkConfig, OptimizerConfig, PPOConfig
from dishctl.rl.envs import EnvFacts
from dishctl.rl.networks import Actor, Critics, Normalizer
from dishctl.rl.sampler import Segment, Steps, gaussian_logp


@dataclass
class Batch(Steps):
    """Segments of all workers stacked along the env axis: arrays (N_env, T, ...) as in `Steps`;
    trunc_idx indexes (env, t) of the stacked arrays."""

    @property
    def n(self) -> int:
        return int(self.r.size)


def build_batch(segments: list[Segment]) -> Batch:
    offs = np.cumsum([0] + [seg.s.shape[0] for seg in segments])
    cat = lambda name: np.concatenate([getattr(seg, name) for seg in segments], axis=0)  # noqa: E731
    tidx = np.concatenate([seg.trunc_idx + np.array([offs[i], 0]) for i, seg in enumerate(segments)], axis=0)
    return Batch(s=cat("s"), h=cat("h"), task=cat("task"), a_norm=cat("a_norm"), logp=cat("logp"), exp=cat("exp"),
                 r=cat("r"), terminated=cat("terminated"), truncated=cat("truncated"),
                 trunc_idx=tidx.reshape(-1, 2).astype(np.int64), trunc_s=cat("trunc_s"), s_last=cat("s_last"))


def td_lambda_returns(r: np.ndarray, v: np.ndarray, v_next: np.ndarray, end: np.ndarray,
                      gamma: float, lam: float) -> np.ndarray:
    """TD(lambda) returns along time (DeepMimic `rl_util.compute_return`, per env row).

    r, v_next, end: (N, T); v_next[n,k] is the value of the state after step k (fail value,
    bootstrap or V(s_{k+1})); end[n,k] marks the last step of an episode or of the segment,
    after which the recursion restarts. Returns G (N, T)."""
    N, T = r.shape
    G = np.zeros((N, T), dtype=np.float64)
    nxt = np.zeros(N)
    for k in range(T - 1, -1, -1):
        cont = ~end[:, k]
        G[:, k] = r[:, k] + gamma * ((1 - lam) * v_next[:, k] + lam * np.where(cont, nxt, v_next[:, k]))
        nxt = G[:, k]
    return G


def _make_opt(params_groups: list[dict], cfg: OptimizerConfig) -> torch.optim.Optimizer:
    if cfg.kind == "adam":
        return torch.optim.Adam(params_groups, lr=cfg.lr)
    return torch.optim.SGD(params_groups, lr=cfg.lr, momentum=cfg.momentum)



@dataclass
class _Advantages:
    v: np.ndarray  # (N, T) values of the sampled states
    G: np.ndarray  # (N, T) TD(lambda) targets
    G_clip: np.ndarray  # (N*T,) targets the critic regresses on
    adv_n: np.ndarray  # (N*T,) normalised, clipped advantages
    mean: float  # advantage mean / std over the exploratory steps
    std: float


@dataclass
class _BatchTensors:
    s_n: torch.Tensor  # (N*T, n_s) normalised states
    h: torch.Tensor  # (N*T, n_h)
    task: torch.Tensor  # (N*T,) long
    a_n: torch.Tensor  # (N*T, n_a) normalised actions
    old_logp: torch.Tensor  # (N*T,)
    tar_norm: torch.Tensor  # (N*T,) normalised value targets
    exp_idx: torch.Tensor  # (n_exp,) indices of exploratory steps (cpu)

class PPOLearner:
    """Actor, per-task critics, normalisers and optimisers; `update(batch, train_actor)`."""

    def __init__(self, facts: EnvFacts, n_h: int, n_tasks: int, net: NetworkConfig, ppo: PPOConfig, seed: int):
        self.cfg = ppo
        self.net_cfg = net
        self.facts = facts
        self.n_tasks = n_tasks
        self.device = torch.device(ppo.device)
        g = torch.Generator().manual_seed(int(seed))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(2**62, (1,), generator=g)))  # init from the run seed only
            self.actor = Actor(facts.n_s, n_h, facts.n_a, net.actor_hidden, net.actor_init_output_scale)
            self.critics = Critics(facts.n_s, n_tasks, net.critic_hidden)
        self.actor.to(self.device)
        self.critics.to(self.device)
        self.s_norm = Normalizer(facts.n_s, eps=net.state_norm_eps, clip=net.state_norm_clip)
        self.a_norm = Normalizer(facts.n_a, eps=0.0)
        self.a_norm.set_mean_std(facts.a_mean, facts.a_std)
        self.val_norm = Normalizer(1, eps=1e-6)
        val_min, val_max = ppo.reward_min / (1 - ppo.discount), ppo.reward_max / (1 - ppo.discount)
        self.val_min, self.val_max = val_min, val_max
        # DeepMimic: map [val_min, val_max] to [-1, 1]; 'running' starts there and then follows the targets
        self.val_norm.set_mean_std([0.5 * (val_min + val_max)], [0.5 * (val_max - val_min)])
        self.gen = torch.Generator().manual_seed(int(seed) + 1)  # minibatch shuffles
        # actor and critic steps in two threads (bit-identical result); off: on a loaded 2-core machine
        # the GIL-bound small ops made it no faster (issue 38), measure before turning it on
        self.concurrent_update = False
        self._build_optimizers()

    def _build_optimizers(self) -> None:
        a, c = self.cfg.actor_opt, self.cfg.critic_opt
        self.actor_opt = _make_opt(
            [{"params": [p for n, p in self.actor.named_parameters() if n != "w_h"], "lr": a.lr},
             {"params": [self.actor.w_h], "lr": a.lr * self.cfg.h_lr_scale}], a)
        self.critic_opt = _make_opt([{"params": list(self.critics.parameters()), "lr": c.lr}], c)

    # ---- what the workers get -----------------------------------------------------------------
    def policy_params(self, noise: float, rate: float) -> dict:
        s_mean, s_std = self.s_norm.numpy_mean_std()
        a_mean, a_std = self.a_norm.mean.numpy().copy(), self.a_norm.std.numpy().copy()
        return {"layers": self.actor.numpy_layers(), "s_mean": s_mean, "s_std": s_std,
                "s_clip": self.s_norm.clip, "a_mean": a_mean, "a_std": a_std,
                "noise": float(noise), "rate": float(rate)}

    def exploration(self, samples: int) -> tuple[float, float]:
        """(noise, rate) interpolated linearly over exploration.anneal_samples (DeepMimic ExpParams.lerp)."""
        e = self.cfg.exploration
        u = min(max(samples / e.anneal_samples, 0.0), 1.0)
        return e.noise_beg + u * (e.noise_end - e.noise_beg), e.rate_beg + u * (e.rate_end - e.rate_beg)

    # ---- values --------------------------------------------------------------------------------
    def _t(self, x, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    @torch.no_grad()
    def values(self, s: np.ndarray, task: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """V_task(s) in raw value units: s (M, n_s), task (M,) -> (M,)."""
        out = np.zeros(len(s), dtype=np.float64)
        for i in range(0, len(s), chunk):
            x = self.s_norm.normalize(self._t(s[i:i + chunk]))
            v = self.critics(x, self._t(task[i:i + chunk], torch.long))
            out[i:i + chunk] = self.val_norm.unnormalize(v.double().unsqueeze(-1)).squeeze(-1).cpu().numpy()
        return out

    def targets(self, b: Batch) -> tuple[np.ndarray, np.ndarray]:
        """(V (N,T), G (N,T)): current values and TD(lambda) targets of a batch."""
        N, T = b.r.shape
        v = self.values(b.s.reshape(N * T, -1), b.task.reshape(-1)).reshape(N, T)
        v_next = np.zeros((N, T))
        v_next[:, :-1] = v[:, 1:]
        v_next[:, -1] = self.values(b.s_last, b.task[:, -1])
        if len(b.trunc_idx):
            e, k = b.trunc_idx[:, 0], b.trunc_idx[:, 1]
            v_next[e, k] = self.values(b.trunc_s, b.task[e, k])
        v_next[b.terminated] = self.cfg.fail_value
        end = b.terminated | b.truncated
        end[:, -1] = True
        G = td_lambda_returns(b.r.astype(np.float64), v, v_next, end, self.cfg.discount, self.cfg.td_lambda)
        return v, G

    # ---- the update ----------------------------------------------------------------------------
    def _weight_decay(self, params, wd: float) -> torch.Tensor:
        return wd * 0.5 * sum((p**2).sum() for p in params) if wd > 0 else torch.zeros((), device=self.device)

    def update(self, b: Batch, noise: float, train_actor: bool = True) -> dict[str, float]:
        """One PPO iteration on batch b sampled with exploration std `noise` (normalised action
        units, needed for the new log-probabilities); returns losses and diagnostics."""
        cfg = self.cfg
        N, T = b.r.shape
        adv = self._advantages(b)
        x = self._batch_tensors(b, adv.G_clip)
        adv_t = self._t(adv.adv_n)
        n_exp = int(x.exp_idx.numel())
        do_actor = train_actor and n_exp > 0
        mu_old = None
        if cfg.desired_kl is not None and do_actor:
            with torch.no_grad():
                mu_old = self.actor(x.s_n, x.h)  # the policy the batch was sampled with
        a_lo, a_hi = self._action_bounds()

        mb = cfg.minibatch_size
        n_mb = int(math.ceil(N * T / mb))
        perms = []  # (perm_v, perm_e) per epoch, drawn in the order the sequential loop drew them
        valid = torch.arange(N * T)
        for _ in range(cfg.epochs):
            perm_v = valid[torch.randperm(N * T, generator=self.gen)]
            perm_e = x.exp_idx[torch.randperm(n_exp, generator=self.gen)] if n_exp else x.exp_idx
            perms.append((perm_v, perm_e))

        def critic_pass() -> float:
            loss = 0.0
            for perm_v, _ in perms:
                for j in range(n_mb):
                    ci = perm_v[(torch.arange(j * mb, (j + 1) * mb) % (N * T))].to(self.device)
                    loss += self._critic_step(x.s_n[ci], x.task[ci], x.tar_norm[ci])
            return loss

        def actor_pass() -> tuple[dict[str, float], int]:
            acc = {"actor_loss": 0.0, "clip_frac": 0.0, "approx_kl": 0.0, "bound_loss": 0.0}
            steps = 0
            for _, perm_e in perms if do_actor else []:
                for j in range(n_mb):
                    ai = perm_e[(torch.arange(j * mb, (j + 1) * mb) % n_exp)].to(self.device)
                    terms = self._actor_step(x.s_n[ai], x.h[ai], x.a_n[ai], x.old_logp[ai], adv_t[ai], noise, a_lo,
                                             a_hi, None if mu_old is None else mu_old[ai])
                    for k, v in terms.items():
                        acc[k] += v
                    steps += 1
            return acc, steps

        # The actor and the critics share no parameter, optimiser or generator: their step sequences
        # are independent, so with `concurrent_update` (CPU) they run at once in two threads (torch
        # releases the GIL inside its ops): the update can take ~max(actor, critic). The critic thread
        # gets the learner's torch thread count (OpenMP's is per thread): every op then computes
        # exactly what it computed in the interleaved sequential loop, bit for bit.
        if self.concurrent_update and self.device.type == "cpu":
            with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dishctl-critic", initializer=torch.set_num_threads,
                                    initargs=(torch.get_num_threads(),)) as pool:
                critic_future = pool.submit(critic_pass)
                actor_stats, n_actor_steps = actor_pass()
                critic_loss = critic_future.result()
        else:
            critic_loss = critic_pass()
            actor_stats, n_actor_steps = actor_pass()
        stats: dict[str, float] = {"critic_loss": critic_loss / (cfg.epochs * n_mb)}
        for k, v in actor_stats.items():
            stats[k] = v / n_actor_steps if n_actor_steps else float("nan")
        stats["actor_lr"] = self.actor_lr
        stats.update(adv_mean=adv.mean, adv_std=adv.std, n_exp=float(n_exp), actor_trained=float(n_actor_steps > 0),
                     value_mean=float(adv.v.mean()), target_mean=float(adv.G.mean()))
        # DeepMimic updates the state normaliser after the step, from the batch's states, until
        # `normalizer_samples` states were seen (later changes would shift the networks' inputs)
        if float(self.s_norm.count) < cfg.normalizer_samples:
            self.s_norm.update(b.s.reshape(N * T, -1))
        return stats

    def _advantages(self, b: Batch) -> "_Advantages":
        """TD(lambda) targets G and advantages A = G - v (N*T,), normalised over the exploratory
        steps and clipped to +-norm_adv_clip; the value targets clipped to the reward bounds."""
        cfg = self.cfg
        v, G = self.targets(b)
        adv = (G - v).reshape(-1)
        G_clip = np.clip(G, self.val_min, self.val_max).reshape(-1) if cfg.value_norm == "reward_bounds" else G.reshape(-1)
        if cfg.value_norm == "running":
            self.val_norm.update(G_clip[:, None])
        exp = b.exp.reshape(-1).astype(bool)
        adv_exp = adv[np.nonzero(exp)[0]] if exp.any() else np.zeros(0)
        mean = float(adv_exp.mean()) if adv_exp.size else 0.0
        std = float(adv_exp.std()) if adv_exp.size else 1.0
        adv_n = np.clip((adv - mean) / (std + 1e-5), -cfg.norm_adv_clip, cfg.norm_adv_clip)
        return _Advantages(v, G, G_clip, adv_n, mean, std)

    def _batch_tensors(self, b: Batch, G_clip: np.ndarray) -> "_BatchTensors":
        """The batch as flat (N*T, ...) tensors on the learner's device, states normalised with the
        statistics the workers used, value targets normalised."""
        N, T = b.r.shape
        s_n = self.s_norm.normalize(self._t(b.s.reshape(N * T, -1)))
        tar_norm = self.val_norm.normalize(self._t(G_clip, torch.float64).unsqueeze(-1)).squeeze(-1).float()
        exp_idx = torch.nonzero(self._t(b.exp.reshape(-1), torch.bool)).squeeze(-1).cpu()
        return _BatchTensors(s_n, self._t(b.h.reshape(N * T, -1)), self._t(b.task.reshape(-1), torch.long),
                             self._t(b.a_norm.reshape(N * T, -1)), self._t(b.logp.reshape(-1)), tar_norm, exp_idx)

    def _action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The action limits in normalised units (+-1e30 where unbounded)."""
        a_lo = self.a_norm.normalize(self._t(self.facts.a_min, torch.float64)).float()
        a_hi = self.a_norm.normalize(self._t(self.facts.a_max, torch.float64)).float()
        a_lo = torch.where(torch.isfinite(a_lo), a_lo, torch.full_like(a_lo, -1e30))
        a_hi = torch.where(torch.isfinite(a_hi), a_hi, torch.full_like(a_hi, 1e30))
        return a_lo, a_hi

    def _critic_step(self, s_n: torch.Tensor, task: torch.Tensor, target: torch.Tensor) -> float:
        """One SGD step of the task's value net on 0.5 (target - v)^2 (+ weight decay); the loss."""
        v_pred = self.critics(s_n, task)
        c_loss = 0.5 * ((target - v_pred) ** 2).mean()
        c_loss = c_loss + self._weight_decay(self.critics.weight_params(), self.cfg.critic_opt.weight_decay)
        self.critic_opt.zero_grad(set_to_none=True)
        c_loss.backward()
        self.critic_opt.step()
        return float(c_loss.detach())

    def actor_loss(self, mu: torch.Tensor, a_n: torch.Tensor, old_logp: torch.Tensor, A: torch.Tensor, noise: float,
                   a_lo: torch.Tensor, a_hi: torch.Tensor) -> dict[str, torch.Tensor]:
        """The clipped PPO surrogate and its named terms for actions a_n (B, n_a) sampled around mu:
        pg (minus the clipped surrogate), bound (the action-bound penalty), loss (pg + weighted bound
        + weight decay), ratio and logp (B,) of the new policy."""
        cfg = self.cfg
        logp = gaussian_logp(a_n - mu, noise)
        ratio = torch.exp(logp - old_logp)
        pg = -torch.minimum(A * ratio, A * ratio.clamp(1 - cfg.ratio_clip, 1 + cfg.ratio_clip)).mean()
        viol = torch.clamp(mu - a_lo, max=0) ** 2 + torch.clamp(mu - a_hi, min=0) ** 2
        bound = 0.5 * viol.sum(-1).mean()
        loss = pg + cfg.action_bound_weight * bound
        loss = loss + self._weight_decay(self.actor.weight_params(), cfg.actor_opt.weight_decay)
        return {"pg": pg, "bound": bound, "loss": loss, "ratio": ratio, "logp": logp}

    def _actor_step(self, s_n: torch.Tensor, h: torch.Tensor, a_n: torch.Tensor, old_logp: torch.Tensor,
                    A: torch.Tensor, noise: float, a_lo: torch.Tensor, a_hi: torch.Tensor,
                    mu_old: torch.Tensor | None) -> dict[str, float]:
        """One actor step on a minibatch of exploratory steps (with the KL-adaptive step size when
        `desired_kl` is set); its diagnostics."""
        mu = self.actor(s_n, h)
        t = self.actor_loss(mu, a_n, old_logp, A, noise, a_lo, a_hi)
        if mu_old is not None:
            with torch.no_grad():
                kl = float(((mu.detach() - mu_old) ** 2).sum(-1).mean()) / (2 * noise**2)
            self._adapt_actor_lr(kl)
        self.actor_opt.zero_grad(set_to_none=True)
        t["loss"].backward()
        self.actor_opt.step()
        with torch.no_grad():
            ratio, log_r = t["ratio"], t["logp"] - old_logp
            return {"approx_kl": float(((ratio - 1) - log_r).mean()),
                    "clip_frac": float(((ratio - 1).abs() > self.cfg.ratio_clip).float().mean()),
                    "actor_loss": float(t["pg"].detach()), "bound_loss": float(t["bound"].detach())}

    @property
    def actor_lr(self) -> float:
        """The actor's current step (of the non-h weights)."""
        return float(self.actor_opt.param_groups[0]["lr"])

    def _adapt_actor_lr(self, kl: float) -> None:
        target = self.cfg.desired_kl
        if target is None:  # fixed step (only called with desired_kl set: mu_old is None otherwise)
            return
        lo, hi = self.cfg.actor_lr_bounds
        lr = self.actor_lr
        if kl > 2.0 * target:
            lr = max(lo, lr / 1.5)
        elif kl < 0.5 * target:
            lr = min(hi, lr * 1.5)
        else:
            return
        self.actor_opt.param_groups[0]["lr"] = lr
        self.actor_opt.param_groups[1]["lr"] = lr * self.cfg.h_lr_scale

    # ---- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "s_norm": self.s_norm.state_dict(), "a_norm": self.a_norm.state_dict(),
            "val_norm": self.val_norm.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "gen": self.gen.get_state(),
        }

    def load_state_dict(self, d: dict, optimizers: bool = True) -> None:
        self.actor.load_state_dict(d["actor"])
        self.critics.load_state_dict(d["critics"])
        self.s_norm.load_state_dict(d["s_norm"])
        self.a_norm.load_state_dict(d["a_norm"])
        self.val_norm.load_state_dict(d["val_norm"])
        if optimizers:
            self.actor_opt.load_state_dict(d["actor_opt"])
            self.critic_opt.load_state_dict(d["critic_opt"])
            self.gen.set_state(d["gen"])
