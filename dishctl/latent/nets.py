"""Building blocks shared by DISH and the baselines, written for speed on small CPU matrices.

* `LocallyLinear`: the transition net of DISH (and, with other inputs, of sas'/shs'/zaz'): a softmax
  over `n_linear` linear models of the state gives A(x), b(x), sigma(x), and
  xdot = A(x) x + b(x) + sigma(x) y. The 16 models are evaluated as ONE matmul: with
  phi = [x, 1, y] and gate weights alpha (softmax), xdot = (alpha (x) phi) @ M where M stacks the
  per-model [A^T; b^T; sigma^T] (n_linear * (n_x + 1 + n_y), n_x).
* `GaussianDecoder`: z -> tanh(n_hidden) -> (mean, log-std) of a diagonal Gaussian over features,
  with a fused negative log-likelihood (`nll`) whose backward is written by hand: the likelihood of
  every particle at every step is the hot spot of APIAE training, and a hand-written backward saves
  the dozen autograd nodes and temporaries the composed version would keep per step.
* `BackwardRNN`: the APIAE inference net (8 tanh units run backwards over the window).

Parameters are initialised from an explicit `torch.Generator` (PyTorch's default uniform scheme).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LOG_2PI = math.log(2.0 * math.pi)


def init_linear_(layer: nn.Linear, generator: torch.Generator) -> nn.Linear:
    """PyTorch's default Linear init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), from `generator`."""
    bound = 1.0 / math.sqrt(layer.in_features)
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=generator)
        if layer.bias is not None:
            layer.bias.uniform_(-bound, bound, generator=generator)
    return layer


class LocallyLinear(nn.Module):
    """xdot = A(x) x + b(x) + sigma(x) y with [A, b, sigma](x) = sum_m softmax(W x + c)_m [A_m, b_m, sigma_m].

    This is the authors' DynNet (Dense(16, softmax) followed by a bias-free Dense onto the entries of
    A, b, sigma): the bias-free output layer *is* the stack of 16 linear models. Initialised to
    A_m = init_A I, b_m = 0, sigma_m = init_sigma (every entry), the fixed point of the authors'
    "short regression" onto A = -I, b = 0, sigma = 0.01, reached here exactly.
    """

    def __init__(self, n_x: int, n_y: int, n_linear: int, init_A: float, init_sigma: float,
                 generator: torch.Generator):
        super().__init__()
        self.n_x, self.n_y, self.n_linear = n_x, n_y, n_linear
        self.n_phi = n_x + 1 + n_y
        self.gate = init_linear_(nn.Linear(n_x, n_linear), generator)
        M = torch.zeros(n_linear, self.n_phi, n_x)  # (M, P, n_x): rows [A^T; b^T; sigma^T]
        M[:, :n_x, :] = init_A * torch.eye(n_x)
        M[:, n_x + 1:, :] = init_sigma
        self.M = nn.Parameter(M)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """x (..., n_x), y (..., n_y) -> xdot (..., n_x)."""
        alpha = torch.softmax(self.gate(x), dim=-1)  # (..., M)
        phi = torch.cat([x, torch.ones_like(x[..., :1]), y], dim=-1)  # (..., P)
        outer = (alpha.unsqueeze(-1) * phi.unsqueeze(-2)).flatten(-2)  # (..., M*P)
        return outer @ self.M.reshape(-1, self.n_x)

    def euler(self, x: Tensor, y: Tensor, dt: float) -> Tensor:
        """x + dt * f(x, y) for x (..., n_x), y (..., n_y), with the fused forward/backward."""
        if self.n_x > self.n_linear:  # large state (sas', shs'): the outer-product form is cheaper
            return x + dt * self(x, y)
        shape = x.shape
        args = (x.reshape(-1, self.n_x), y.reshape(-1, self.n_y), self.gate.weight, self.gate.bias,
                self.M.view(self.n_linear, -1), float(dt))
        if torch.is_grad_enabled():
            out = _LocallyLinearStep.apply(*args)
        else:  # planning / inference: the same kernels without the autograd.Function machinery
            out = _locally_linear_step(*args)[0]
        return out.view(shape)

    def coefficients(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A (..., n_x, n_x), b (..., n_x), sigma (..., n_x, n_y) at states x (..., n_x)."""
        alpha = torch.softmax(self.gate(x), dim=-1)
        coef = (alpha @ self.M.reshape(self.n_linear, -1)).unflatten(-1, (self.n_phi, self.n_x))
        A = coef[..., : self.n_x, :].transpose(-1, -2)
        b = coef[..., self.n_x, :]
        sigma = coef[..., self.n_x + 1:, :].transpose(-1, -2)
        return A, b, sigma


class _GaussianNLL(torch.autograd.Function):
    """-log N(x | mu(z), diag(exp(2 ls(z)))) summed over features, for particles z (B, L, n_z)
    and one observation per window x (B, n_x). Forward and backward in a handful of kernels.

    The mean and log-std halves of the output layer are separate contiguous matmuls, and every
    elementwise pass runs on contiguous memory (on CPU strided passes, and comparisons producing
    bool masks, are several times slower). The log-std is floored at `ls_min` (clamp, zero
    gradient below it), so a feature the model explains exactly (e.g. a constant one) cannot drive
    the likelihood to infinity.

    Row-sparse backward: the upstream gradient of particle n is (up to the adaptation terms) its
    normalised importance weight, and in a particle filter most weights are exponentially small
    (on the reference rollouts ~86% of the rows are below 1e-12 of the largest). Rows with
    |g_n| <= row_tol * max |g| are left out of the backward matmuls; what they would add is at
    most row_tol times the largest row's contribution each, so for row_tol = 1e-12 the gradients
    agree with the dense backward (row_tol = 0) far below fp32 round-off (tested to 1e-5 relative).
    """

    @staticmethod
    def forward(ctx: Any, z: Tensor, x: Tensor, W1: Tensor, b1: Tensor, W2: Tensor, b2: Tensor, ls_min: float,
                row_tol: float = 0.0, weight: Tensor | None = None) -> Tensor:
        B, L, n_z = z.shape
        n_x = x.shape[-1]
        N = B * L
        z2 = z.reshape(N, n_z)
        hid = torch.addmm(b1, z2, W1.t()).tanh_()  # (N, H)
        e = torch.addmm(b2[:n_x], hid, W2[:n_x].t())  # mu, then e = mu - x in place
        ls = torch.addmm(b2[n_x:], hid, W2[n_x:].t()).clamp_min_(ls_min)
        e.view(B, L, n_x).sub_(x.unsqueeze(1))
        g_mu = torch.mul(ls, -2.0).exp_().mul_(e)  # d nll / d mu = (mu - x) / var
        eq = torch.mul(e, g_mu)  # (mu - x)^2 / var
        if weight is None:
            nll = ls.sum(-1).add_(eq.sum(-1), alpha=0.5).add_(0.5 * n_x * LOG_2PI).view(B, L)
        else:  # feature j's term counted weight[j] times
            nll = (ls @ weight).add_(eq @ weight, alpha=0.5).add_(0.5 * float(weight.sum()) * LOG_2PI).view(B, L)
        ctx.ls_min, ctx.row_tol = ls_min, row_tol
        ctx.save_for_backward(z2, hid, g_mu, eq, ls, W1, W2, weight)
        return nll

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:
        z2, hid, g_mu, eq, ls, W1, W2, weight = ctx.saved_tensors
        N, n_x = g_mu.shape
        gcol = g.reshape(N, 1)
        rows = None
        if ctx.row_tol > 0:
            ga = gcol.abs().view(-1)
            keep = ga > ctx.row_tol * ga.max()
            n_keep = int(keep.sum())
            if n_keep < 0.9 * N:  # gathering pays only when enough rows drop out
                rows = keep.nonzero().view(-1)
                z2, hid, g_mu, eq, ls, gcol = (t.index_select(0, rows) for t in (z2, hid, g_mu, eq, ls, gcol))
        # d nll / d ls = 1 - (mu - x)^2 / var where the log-std is above its floor, else 0
        free = ls.gt(ctx.ls_min).to(ls.dtype)
        G_mu, G_ls = g_mu * gcol, free.sub_(eq * free).mul_(gcol)  # (M, n_x) each, M kept rows
        if weight is not None:
            G_mu.mul_(weight)
            G_ls.mul_(weight)
        dW2 = torch.cat([G_mu.t() @ hid, G_ls.t() @ hid], dim=0)  # (2 n_x, H)
        db2 = torch.cat([G_mu.sum(0), G_ls.sum(0)])
        dhid = (G_mu @ W2[:n_x]).addmm_(G_ls, W2[n_x:])  # (M, H)
        dpre = torch.ops.aten.tanh_backward(dhid, hid)  # dhid * (1 - hid^2)
        dW1 = dpre.t() @ z2
        db1 = dpre.sum(0)
        dz = None
        if ctx.needs_input_grad[0]:
            dz_rows = dpre @ W1  # (M, n_z)
            if rows is not None:
                dz_rows = torch.zeros(N, W1.shape[1], dtype=g.dtype, device=g.device).index_copy_(0, rows, dz_rows)
            dz = dz_rows.view(g.shape[0], g.shape[1], -1)
        return dz, None, dW1, db1, dW2, db2, None, None, None


def _locally_linear_step(z: Tensor, v: Tensor, Wg: Tensor, cg: Tensor, Mv: Tensor,
                         dt: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The forward of `_LocallyLinearStep`: (z', alpha, phi, C)."""
    N, n_z = z.shape
    alpha = torch.softmax(torch.addmm(cg, z, Wg.t()), dim=-1)  # (N, n_m)
    C = (alpha @ Mv).view(N, -1, n_z)  # (N, P, n_z)
    phi = torch.cat([z, torch.ones(N, 1, dtype=z.dtype, device=z.device), v], dim=1)  # (N, P)
    z_new = torch.bmm(phi.unsqueeze(1), C).view(N, n_z).mul_(dt).add_(z)
    return z_new, alpha, phi, C


class _LocallyLinearStep(torch.autograd.Function):
    """z' = z + dt * sum_p phi_p C_p(z), the Euler step of `LocallyLinear`, fused, for a small state.

    C(z) = softmax(Wg z + cg) @ Mv are the per-particle coefficients [A^T; b^T; sigma^T]
    (N, P, n_z) and phi = [z, 1, v] (N, P). For n_z < n_linear this is cheaper than the outer
    product form (N x P x n_z instead of N x n_linear x P elements per step).
    z (N, n_z), v (N, n_v), Wg (n_m, n_z), cg (n_m), Mv (n_m, P * n_z) with P = n_z + 1 + n_v.
    """

    @staticmethod
    def forward(ctx: Any, z: Tensor, v: Tensor, Wg: Tensor, cg: Tensor, Mv: Tensor, dt: float) -> Tensor:
        z_new, alpha, phi, C = _locally_linear_step(z, v, Wg, cg, Mv, dt)
        ctx.dt = dt
        ctx.save_for_backward(z, alpha, phi, C, Wg, Mv)
        return z_new

    @staticmethod
    def backward(ctx: Any, gz: Tensor) -> tuple[Tensor | None, ...]:
        z, alpha, phi, C, Wg, Mv = ctx.saved_tensors
        dt = ctx.dt
        N, n_z = z.shape
        gzd = gz * dt
        g_C = (phi.unsqueeze(2) * gzd.unsqueeze(1)).view(N, -1)  # (N, P * n_z)
        g_phi = torch.bmm(C, gzd.unsqueeze(2)).view(N, -1)  # (N, P)
        dMv = alpha.t() @ g_C
        g_alpha = g_C @ Mv.t()  # (N, n_m)
        g_logit = alpha * (g_alpha - (g_alpha * alpha).sum(1, keepdim=True))  # softmax backward
        dWg = g_logit.t() @ z
        dcg = g_logit.sum(0)
        dz = torch.addmm(gz + g_phi[:, :n_z], g_logit, Wg)
        dv = g_phi[:, n_z + 1:]
        return dz, dv, dWg, dcg, dMv, None


class GaussianDecoder(nn.Module):
    """Generative net p(x | z) = N(mu(z), diag(sigma(z)^2)), z -> tanh(n_hidden) -> (mu, log sigma)."""

    def __init__(self, n_z: int, n_x: int, n_hidden: int, log_std_min: float, generator: torch.Generator):
        super().__init__()
        self.n_z, self.n_x, self.log_std_min = n_z, n_x, float(log_std_min)
        self.l1 = init_linear_(nn.Linear(n_z, n_hidden), generator)
        self.l2 = init_linear_(nn.Linear(n_hidden, 2 * n_x), generator)
        self.feature_weight: Tensor | None
        self.register_buffer("feature_weight", None, persistent=False)

    def set_feature_weight(self, weight: Tensor) -> None:
        """Per-feature weights (n_x,) of the log-likelihood's terms (unset: every feature 1, the
        paper's likelihood). Derived from the config, so not part of the state dict."""
        w = torch.as_tensor(weight).to(self.l1.weight).reshape(-1)
        if w.shape[0] != self.n_x or not bool((w > 0).all()):
            raise ValueError(f"feature weights must be {self.n_x} positive numbers")
        self.feature_weight = w

    def forward(self, z: Tensor, detach_params: bool = False) -> tuple[Tensor, Tensor]:
        """z (..., n_z) -> mean (..., n_x), log-std (..., n_x) (autograd; any leading shape).
        `detach_params` evaluates with constant weights (gradients reach z only)."""
        W1: Tensor  # Parameters, or their detached (plain Tensor) views
        b1: Tensor
        W2: Tensor
        b2: Tensor
        W1, b1, W2, b2 = self.l1.weight, self.l1.bias, self.l2.weight, self.l2.bias
        if detach_params:
            W1, b1, W2, b2 = W1.detach(), b1.detach(), W2.detach(), b2.detach()
        out = F.linear(torch.tanh(F.linear(z, W1, b1)), W2, b2)
        mu, ls = out.split(self.n_x, dim=-1)
        return mu, ls.clamp_min(self.log_std_min)

    def mean(self, z: Tensor, index: Tensor | None = None) -> Tensor:
        """Decoded mean (..., n_x), or only the outputs `index` (..., len(index)) (cheap)."""
        hid = torch.tanh(self.l1(z))
        if index is None:
            return F.linear(hid, self.l2.weight[: self.n_x], self.l2.bias[: self.n_x])
        return F.linear(hid, self.l2.weight[index], self.l2.bias[index])

    def nll(self, z: Tensor, x: Tensor, row_tol: float = 0.0) -> Tensor:
        """Fused -log p(x | z): z (B, L, n_z), x (B, n_x) -> (B, L). `row_tol` > 0: row-sparse
        backward (see `_GaussianNLL`)."""
        return _GaussianNLL.apply(z.contiguous(), x, self.l1.weight, self.l1.bias, self.l2.weight,
                                  self.l2.bias, self.log_std_min, float(row_tol), self.feature_weight)

    def nll_reference(self, z: Tensor, x: Tensor) -> Tensor:
        """The same quantity composed from autograd ops (used to check the fused version)."""
        mu, ls = self(z)
        r = (x.unsqueeze(1) - mu) * torch.exp(-ls)
        terms = 0.5 * r * r + ls + 0.5 * LOG_2PI
        w = self.feature_weight
        return terms.sum(-1) if w is None else terms @ w


class BackwardRNN(nn.Module):
    """APIAE inference net: a tanh RNN run from the last frame to the first.

    h_t = tanh(W x_t + U h_{t+1} + c) summarises x_{t:T}. q0 = N(mu(h_1), diag(exp(logvar(h_1))))
    and the feed-forward controls u_t = V [h_{t+1}, h_t] + d for t = 1..T-1 (authors' layout).
    """

    def __init__(self, n_x: int, n_hidden: int, n_z: int, n_u: int, generator: torch.Generator):
        super().__init__()
        self.inp = init_linear_(nn.Linear(n_x, n_hidden), generator)
        self.rec = init_linear_(nn.Linear(n_hidden, n_hidden, bias=False), generator)
        self.mu0 = init_linear_(nn.Linear(n_hidden, n_z), generator)
        self.logvar0 = init_linear_(nn.Linear(n_hidden, n_z), generator)
        self.uff = init_linear_(nn.Linear(2 * n_hidden, n_u), generator)

    def forward(self, xn: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """xn (B, T, n_x) normalised -> mu0 (B, n_z), var0 (B, n_z), uff (B, T-1, n_u)."""
        B, T, _ = xn.shape
        pre = self.inp(xn)  # (B, T, H): the input projection of all steps in one matmul
        hs: list[Tensor] = [pre[:, 0]] * T
        hk = torch.tanh(pre[:, T - 1])
        hs[T - 1] = hk
        for t in range(T - 2, -1, -1):
            hk = torch.tanh(pre[:, t] + self.rec(hk))
            hs[t] = hk
        H = torch.stack(hs, dim=1)  # (B, T, H)
        mu0 = self.mu0(H[:, 0])
        var0 = torch.exp(self.logvar0(H[:, 0])) + 1e-9
        uff = self.uff(torch.cat([H[:, 1:], H[:, :-1]], dim=-1))  # (B, T-1, n_u)
        return mu0, var0, uff
