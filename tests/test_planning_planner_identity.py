"""The optimised particle filter (lineages gathered once, folded root-motion decoder) gives the
same plans, bit for bit, as the filter it replaced, whose code is kept below as the reference."""

import math

import numpy as np
import pytest
import torch

from dishctl.latent.apiae import DishModel
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta
from dishctl.planning.analytic import UnicycleModel
from dishctl.planning.config import PlannerConfig
from dishctl.planning.maps import load_map
from dishctl.planning.planner import ParticlePlanner, Plan, folded_dish_dynamics, folded_root_motion, systematic_resample
from dishctl.planning.rewards import TrackingReward, navigation_reward
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign

torch.set_num_threads(1)


def reference_one_pass(self, z, pose, reward, u_nom, hold: int) -> Plan:
    """ParticlePlanner._one_pass as it was before the lineage / folded-decoder optimisation
    (commit 63bc625), kept verbatim as the reference the optimised filter must reproduce."""
    cfg, K, N, dt, dev, g = self.cfg, self.cfg.horizon, self.cfg.n_particles, self.dt, self.device, self.generator
    model = self.model

    # Histories, allocated once: the resampling reorders whole rows.
    U = torch.empty(N, K, self.n_u, device=dev)  # (N, K, n_u) controls applied
    P = torch.empty(N, K + 1, 3, device=dev)  # (N, K+1, 3) planar pose (X, Y, yaw)
    P[:, 0] = torch.as_tensor(np.asarray(pose, dtype=np.float32), device=dev)
    xy = P[:, 0, :2].clone()  # (N, 2)
    yaw = P[:, 0, 2].clone()  # (N,)
    logw = torch.full((N,), -math.log(N), device=dev)
    ret = torch.zeros(N, device=dev)  # sum_k r_k per particle history
    ess_min, n_res = 1.0, 0
    clamp = cfg.u_bound is not None and model.control == "h"
    lo, hi = (-cfg.u_bound, cfg.u_bound) if clamp else (None, None)

    # cos(yaw + off) = (cos, sin, -sin, cos): the heading rotation in one kernel
    rot_off = torch.tensor([0.0, -0.5 * math.pi, 0.5 * math.pi, 0.0], device=dev)
    inv_T = 1.0 / cfg.temperature
    for k in range(K):
        if k % hold == 0:
            w = torch.randn(N, self.n_u, generator=g, device=dev).mul_(self._u_scale)  # (N, n_u)
        u = torch.add(w, u_nom[k])
        if clamp:
            u.clamp_(lo, hi)
        dw = torch.randn(N, model.n_noise, generator=g, device=dev) if (cfg.model_noise and model.n_noise) else None
        z = model.step(z, u, dw)
        m = model.root_motion(z)  # (N, 3): v_fwd, v_left, yaw_rate
        yaw = torch.add(yaw, m[:, 2], alpha=dt)
        rot = torch.cos(yaw[:, None] + rot_off)  # (N, 4) = (c, s, -s, c)
        d = rot[:, :2] * m[:, 0:1]
        d.addcmul_(rot[:, 2:], m[:, 1:2])  # R(yaw) (v_fwd, v_left)
        xy = torch.add(xy, d, alpha=dt)
        U[:, k] = u
        P[:, k + 1, :2] = xy
        P[:, k + 1, 2] = yaw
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
            U[:, : k + 1] = U[idx, : k + 1]
            P[:, : k + 2] = P[idx, : k + 2]
            logw = torch.full((N,), -math.log(N), device=dev)
            n_res += 1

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


def dish_model() -> DishModel:
    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    m = DishModel(APIAEConfig(), meta, seed=3)
    with torch.no_grad():
        m.x_mean[m.rm_index[0]] = 0.9
        m.x_mean[m.rm_index[2]] = 0.2  # turning a little: the paths bend
        m.x_std.uniform_(0.5, 2.0, generator=torch.Generator().manual_seed(4))
        # h moves z strongly (sigma = 0.01 at init would leave every particle alike: no resampling)
        m.dyn.M[:, m.n_z + 1:, :].normal_(0.0, 2.0, generator=torch.Generator().manual_seed(5))
    return m.eval()


def plans(model, cfg, reward, pose, nominal, hold, seed=11):
    """The same call through the optimised and the reference filter, from the same generator state."""
    out = []
    for one_pass in (None, reference_one_pass):
        p = ParticlePlanner(model, cfg, torch.Generator().manual_seed(seed))
        if one_pass is not None:
            p._one_pass = one_pass.__get__(p)
        g = torch.Generator().manual_seed(seed + 1)
        x_hist = torch.randn(6, model.n_x, generator=g) * 0.3 + getattr(model, "x_mean", 0.0)
        out.append(p.plan(x_hist, pose, reward, nominal, hold))
    return out


def assert_same(a: Plan, b: Plan):
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.path, b.path)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert a.expected_return == b.expected_return and a.ess_min == b.ess_min and a.n_resample == b.n_resample


REF = np.stack([0.9 * np.arange(80) * 0.1, 0.5 * np.sin(np.arange(80) * 0.1)], axis=1)


@pytest.mark.parametrize("over,hold", [
    ({}, 1),
    ({}, 10),
    ({"resample": False}, 1),
    ({"u_bound": 1.5, "n_paths_kept": 8}, 10),
    ({"iterations": 2, "model_noise": True, "temperature": 3.0, "ess_threshold": 0.95}, 5),
    ({"n_particles": 128, "n_infer": 16, "horizon": 20, "ess_threshold": 0.95}, 10),
])
def test_optimised_filter_reproduces_the_reference_on_dish(over, hold):
    cfg = PlannerConfig(**{"n_particles": 256, "horizon": 30, **over})
    nominal = 0.3 * np.sin(np.arange(cfg.horizon))[:, None].astype(np.float32)
    a, b = plans(dish_model(), cfg, TrackingReward(REF, 0.1), np.array([0.2, -0.1, 0.3]), nominal, hold)
    assert a.n_resample > 0 or not cfg.resample  # the lineage path is exercised
    assert_same(a, b)


def test_optimised_filter_reproduces_the_reference_on_navigation_with_another_model():
    spec = load_map("bugtrap")
    cfg = PlannerConfig(n_particles=200, horizon=40, temperature=10.0, u_bound=1.0, n_paths_kept=4)
    a, b = plans(UnicycleModel(), cfg, navigation_reward(spec), np.asarray(spec.start.pose), None, 4)
    assert_same(a, b)


def test_folded_root_motion_is_the_models_own():
    m = dish_model()
    z = torch.randn(300, m.n_state, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        assert torch.equal(folded_root_motion(m)(z), m.root_motion(z))
    u = UnicycleModel()
    assert folded_root_motion(u) == u.root_motion  # models of another structure keep their own


def test_inference_passes_of_the_planner_set_the_dish_inference_R():
    """planner.infer_passes = R of the z_1 inference: the model's own R gives the default plan bit
    for bit; another R draws z_1 from a different posterior (and costs R passes)."""
    m = dish_model()
    cfg = PlannerConfig(n_particles=128, n_infer=32, horizon=20)
    g = torch.Generator().manual_seed(2)
    x_hist = torch.randn(6, m.n_x, generator=g) * 0.3 + m.x_mean

    def z1(c: PlannerConfig) -> torch.Tensor:
        return ParticlePlanner(m, c, torch.Generator().manual_seed(7))._initial_particles(x_hist, None)

    assert torch.equal(z1(cfg), z1(cfg.model_copy(update={"infer_passes": m.cfg.R})))
    calls = []
    orig = m.elbo_normalised
    m.elbo_normalised = lambda *a, **k: calls.append(k.get("R")) or orig(*a, **k)  # type: ignore[method-assign]
    one = z1(cfg.model_copy(update={"infer_passes": 1}))
    assert calls == [1] and one.shape == (128, m.n_z) and not torch.equal(one, z1(cfg))
    # a model with no iterative inference ignores the option
    u = UnicycleModel()
    ParticlePlanner(u, PlannerConfig(n_particles=8, horizon=5, infer_passes=1))._initial_particles(
        torch.zeros(3, u.n_x), None)


def test_augmented_dish_dynamics_are_the_models_own():
    """The planner's fast path for DISH (state [z, 1], biases inside the GEMMs) is taken for a
    DishModel, so the plans above went through it, and it reproduces step and root_motion bit for bit,
    with and without the model's own noise; other models get None (their own methods)."""
    m = dish_model()
    g = torch.Generator().manual_seed(2)
    z = torch.randn(500, m.n_state, generator=g)
    u = torch.randn(500, m.n_u, generator=g)
    dw = torch.randn(500, m.n_noise, generator=g)
    za = torch.cat([z, torch.ones(500, 1)], 1)
    with torch.inference_mode():
        fast = folded_dish_dynamics(m)
        assert fast is not None
        step, root_motion = fast
        for noise in (None, dw):
            out = step(za, u, noise)
            assert torch.equal(out[:, :-1], m.step(z, u, noise)) and bool((out[:, -1] == 1).all())
        assert torch.equal(root_motion(za), m.root_motion(z))
        assert folded_dish_dynamics(UnicycleModel()) is None
