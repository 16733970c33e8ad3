"""Planning rate of the particle-filter planner (Algorithm 1) on the DISH model, against
pytorch-mppi (the maintained MPPI library) doing the same search on the same dynamics, in the
same run.

    .venv/bin/pip install pytorch-mppi        # benchmark only, not a dishctl dependency
    PYTHONPATH=. .venv/bin/python benchmarks/planner.py [--particles 1024] [--horizon 50]
        [--threads 1] [--seconds 5] [--reward follow|navigate] [--model PATH] [--out results.json]

The model is `dishctl.latent.apiae.DishModel` at the paper's sizes (n_z = 3, 16 linear models,
tanh(128) generative net, 90 vel90 features), randomly initialised unless --model gives a trained
file: the rate does not depend on the weights. Both planners get:
    * the same initial particles z_1 (drawn once from the model's inference),
    * the same dynamics per step: z' = model.step(z, h), (v_fwd, v_left, yaw_rate) =
      model.root_motion(z') (3 of the 90 outputs decoded), planar integration of the root pose,
    * the same reward (trajectory following r_k = -|p_ref_k - p_k|^2, or the bug-trap navigation
      reward), the same temperature 1, noise 1, command bound 1.5, K_plan, N.
Rows:
    pf_rollout   our planner, inference excluded (particles given)      <- compared with mppi
                 (it decodes the root motion through planner.folded_root_motion, built once per
                 plan from the model; mppi can only call the model's root_motion)
    mppi         pytorch_mppi.MPPI.command on the same particles
    *_folded     the same with DishModel.step / root_motion computed the cheap way (FoldedDish),
                 identical values: shows what the model's two methods cost
    pf_full_*    our planner including the DISH inference of z_1 from 10 frames of features
                 (n_infer = 32, the training L, resampled to N; and n_infer = N)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dishctl.latent.apiae import DishModel  # noqa: E402
from dishctl.latent.config import APIAEConfig  # noqa: E402
from dishctl.latent.io import ModelMeta, load_model  # noqa: E402
from dishctl.planning.config import PlannerConfig  # noqa: E402
from dishctl.planning.maps import load_map  # noqa: E402
from dishctl.planning.planner import ParticlePlanner  # noqa: E402
from dishctl.planning.rewards import TrackingReward, navigation_reward  # noqa: E402
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign  # noqa: E402


class GivenParticles(torch.nn.Module):
    """Wraps a model so `initial_state` returns fixed particles (inference excluded from timing)."""

    def __init__(self, model, z0):
        super().__init__()
        self.m, self.z0 = model, z0
        for k in ("kind", "control", "n_u", "n_state", "n_noise", "n_x", "dt"):
            setattr(self, k, getattr(model, k))
        # what the planner's folded root-motion decoder reads (planner.folded_root_motion), so the
        # pf rows plan with the planner's own use of the model, as they do on a DishModel
        self.gen = model.gen
        self.dyn = model.dyn  # and its dynamics (planner.folded_dish_dynamics)
        self.noise_dt = model.noise_dt
        self.cfg = model.cfg  # command_scale, read by the planner's folded step
        for k in ("rm_index", "rm_sign", "x_mean", "x_std"):
            self.__dict__[k] = getattr(model, k)

    def initial_state(self, x_hist, n, generator=None, h_hist=None):
        return self.z0[:n]

    def step(self, state, u, noise=None):
        return self.m.step(state, u, noise)

    def root_motion(self, state):
        return self.m.root_motion(state)


class FoldedDish(GivenParticles):
    """The same functions as DishModel.step / root_motion, computed the cheap way, to show where
    a plan's time goes (row *_folded; checked equal to the model's own to 1e-5 before timing):
    step through LocallyLinear's fused `euler` (DishModel.step uses the outer-product forward),
    root motion with the 3 decoder rows, the feature de-normalisation and the signs folded into one
    (3, 128) matrix applied on the transposed hidden layer (a (3 x 128)(128 x N) product is several
    times faster on CPU than (N x 128)(128 x 3))."""

    def __init__(self, model, z0):
        super().__init__(model, z0)
        idx = model.rm_index
        scale = model.x_std[idx] * model.rm_sign
        self.W1 = model.gen.l1.weight.detach()
        self.b1 = model.gen.l1.bias.detach()[:, None].contiguous()
        self.W2 = (model.gen.l2.weight.detach()[idx] * scale[:, None]).contiguous()
        self.b2 = (model.gen.l2.bias.detach()[idx] * scale + model.x_mean[idx] * model.rm_sign)[:, None].contiguous()

    def step(self, state, u, noise=None):
        v = u * self.m.cfg.command_scale
        if noise is not None:
            v = v + noise / math.sqrt(self.m.noise_dt)
        return self.m.dyn.euler(state, v, self.m.dt)

    def root_motion(self, state):
        hid = torch.addmm(self.b1, self.W1, state.t()).tanh_()  # (128, N)
        return torch.addmm(self.b2, self.W2, hid).t()  # (N, 3)


def make_model(path: str | None) -> DishModel:
    if path:
        m = load_model(path)
        if m.kind != "dish":
            raise SystemExit(f"{path}: a {m.kind!r} model, the benchmark wants 'dish'")
        return m
    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    m = DishModel(APIAEConfig(), meta, seed=0)
    # a plausible walking speed in the decoded root motion, so paths move
    m.x_mean[m.rm_index[0]] = 0.9
    return m.eval()


def interleaved(fns: dict, seconds: float, min_rounds: int = 5) -> dict[str, dict]:
    """Time every function once per round, round after round, and report the median call: on a
    shared machine the load drifts, and interleaving exposes all rows to the same drift."""
    for f in fns.values():
        f()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    t_end = time.perf_counter() + seconds * len(fns)
    while min(len(v) for v in times.values()) < min_rounds or time.perf_counter() < t_end:
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    out = {}
    for k, v in times.items():
        med, cmed = float(np.median(v)), float(np.median(cpu[k]))
        # CPU time of this process: what a call costs on a core of its own (other processes on a
        # shared machine stretch the wall time, not this)
        out[k] = {"plans_per_s": 1.0 / med, "ms_median": 1e3 * med, "ms_p10": 1e3 * float(np.percentile(v, 10)),
                  "ms_p90": 1e3 * float(np.percentile(v, 90)), "cpu_ms_median": 1e3 * cmed,
                  "plans_per_cpu_s": 1.0 / cmed if cmed > 0 else float("inf"), "calls": len(v)}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: on a shared 2-core machine a second thread contends)")
    ap.add_argument("--seconds", type=float, default=5.0, help="timing per row (rows are interleaved)")
    ap.add_argument("--reward", choices=["follow", "navigate"], default="follow")
    ap.add_argument("--model", default=None, help="trained DISH model file (default: random init)")
    ap.add_argument("--no-mppi", action="store_true")
    ap.add_argument("--out", default=None, help="write the results as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    N, K = args.particles, args.horizon

    model = make_model(args.model)
    g = torch.Generator().manual_seed(0)
    x_hist = torch.randn(10, model.n_x, generator=g) * model.x_std + model.x_mean  # (10, 90)
    pose0 = np.zeros(3)
    if args.reward == "follow":
        ref = np.stack([0.9 * np.arange(K + 20) * 0.1, 0.3 * np.sin(np.arange(K + 20) * 0.1)], axis=1)
        reward = TrackingReward(ref, 0.1)
    else:
        spec = load_map("bugtrap")
        reward = navigation_reward(spec)
        pose0 = spec.start.pose
    with torch.no_grad():
        z0 = model.initial_state(x_hist, N, g)  # (N, 3)
    cfg = PlannerConfig(n_particles=N, horizon=K, temperature=1.0, noise_scale=1.0, u_bound=1.5, n_paths_kept=0)
    fns = {}
    pf = ParticlePlanner(GivenParticles(model, z0), cfg, torch.Generator().manual_seed(1))
    fns["pf_rollout"] = lambda: pf.plan(x_hist, pose0, reward)
    folded = FoldedDish(model, z0)
    with torch.no_grad():
        zz, uu = z0[:64], torch.randn(64, 1, generator=g)
        assert torch.allclose(folded.step(zz, uu), model.step(zz, uu), atol=1e-5)
        assert torch.allclose(folded.root_motion(zz), model.root_motion(zz), atol=1e-5)
    pff = ParticlePlanner(folded, cfg, torch.Generator().manual_seed(1))
    fns["pf_rollout_folded"] = lambda: pff.plan(x_hist, pose0, reward)
    for n_inf in (32, N):
        pfi = ParticlePlanner(model, cfg.model_copy(update={"n_infer": n_inf}), torch.Generator().manual_seed(1))
        fns[f"pf_full_infer{n_inf}"] = (lambda p: (lambda: p.plan(x_hist, pose0, reward)))(pfi)

    mppi_info = None
    if not args.no_mppi:
        try:
            import pytorch_mppi
            from pytorch_mppi import MPPI
        except ImportError:
            print("pytorch-mppi is not installed: `.venv/bin/pip install pytorch-mppi` (benchmark only)")
        else:
            n_z, dt = model.n_state, model.dt

            def make_dynamics(mdl):
                def dynamics(state, u, t):  # (N, n_z + 3), (N, 1) -> (N, n_z + 3): the same step as ours
                    z = mdl.step(state[:, :n_z], u)
                    m = mdl.root_motion(z)
                    yaw = state[:, n_z + 2] + m[:, 2] * dt
                    c, s = torch.cos(yaw), torch.sin(yaw)
                    x = state[:, n_z] + (c * m[:, 0] - s * m[:, 1]) * dt
                    y = state[:, n_z + 1] + (s * m[:, 0] + c * m[:, 1]) * dt
                    return torch.cat([z, x[:, None], y[:, None], yaw[:, None]], dim=1)

                return dynamics

            def running_cost(state, u, t):
                return -reward(t + 1, state[:, n_z : n_z + 2], state[:, n_z + 2])

            state0 = torch.cat([z0, torch.as_tensor(pose0, dtype=torch.float32).expand(N, 3)], dim=1)
            for name, mdl in (("mppi", model), ("mppi_folded", folded)):
                mppi = MPPI(
                    make_dynamics(mdl), running_cost, n_z + 3, noise_sigma=torch.eye(1), num_samples=N, horizon=K,
                    lambda_=1.0, u_min=torch.tensor([-1.5]), u_max=torch.tensor([1.5]), step_dependent_dynamics=True,
                )  # fmt: skip

                def mppi_plan(mppi=mppi):
                    with torch.inference_mode():
                        return mppi.command(state0)

                fns[name] = mppi_plan
            try:
                from importlib.metadata import version

                mppi_info = version("pytorch-mppi")
            except Exception:
                mppi_info = getattr(pytorch_mppi, "__version__", "?")
    rows = interleaved(fns, args.seconds)

    out = {
        "model": f"DishModel ({'trained: ' + args.model if args.model else 'random init'}; n_z={model.n_state}, n_x={model.n_x}, "
        f"{model.cfg.n_linear} linear models, tanh({model.cfg.gen_hidden}))",
        "particles": N,
        "horizon": K,
        "reward": args.reward,
        "threads": args.threads,
        "torch": torch.__version__,
        "pytorch_mppi": mppi_info,
        "cpu": platform.processor() or platform.machine(),
        "loadavg_1min": os.getloadavg()[0],
        "rows": rows,
    }
    if "mppi" in rows:
        out["ratio_pf_over_mppi"] = rows["pf_rollout"]["plans_per_s"] / rows["mppi"]["plans_per_s"]
        out["ratio_pf_over_mppi_folded"] = rows["pf_rollout_folded"]["plans_per_s"] / rows["mppi_folded"]["plans_per_s"]
        out["ratio_pf_over_mppi_cpu"] = rows["pf_rollout"]["plans_per_cpu_s"] / rows["mppi"]["plans_per_cpu_s"]
    print(f"{out['model']}\nN = {N} particles x K = {K} steps, reward '{args.reward}', {args.threads} threads, "
          f"torch {torch.__version__}, pytorch-mppi {mppi_info}, load average {out['loadavg_1min']:.2f}")
    for k, v in rows.items():
        print(f"  {k:<20s} {v['plans_per_s']:6.1f} plans/s wall (median {v['ms_median']:6.1f} ms, p10-p90 "
              f"{v['ms_p10']:.1f}-{v['ms_p90']:.1f})   {v['plans_per_cpu_s']:6.1f} plans per CPU-s "
              f"({v['cpu_ms_median']:.1f} ms)   {v['calls']} calls")
    if "ratio_pf_over_mppi" in out:
        print(f"  ratio pf_rollout / mppi = {out['ratio_pf_over_mppi']:.2f} wall, {out['ratio_pf_over_mppi_cpu']:.2f} CPU   "
              f"(folded model: {out['ratio_pf_over_mppi_folded']:.2f} wall)")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
