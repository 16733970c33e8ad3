"""Open-loop model rollouts (`open_loop`) and the planar root path a root-motion sequence
integrates to (`root_path`, `decoded_root_path`): the plots, the open-loop root error
(`quality`) and the synthetic checks read a model's predictions through these."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from dishctl.latent.base import InternalModel


def root_path(root_motion: np.ndarray, dt: float, pose0: np.ndarray | None = None, after_step: bool = False) -> np.ndarray:
    """Integrate the planar root pose from root motion (T, N, 3) = (v_fwd, v_left, yaw_rate), row k
    for step k -> k+1. Default (instantaneous root motion at frame k): (X, Y) += R(yaw) (v_fwd, v_left)
    dt, then yaw += yaw_rate dt. `after_step` (the step-mean root motion of the '*_step' feature sets,
    row k read at frame k+1): yaw += yaw_rate dt first, then (X, Y) += R(yaw) (v_fwd, v_left) dt, the
    particle planner's order, exact for `dishctl.sim.features.step_root_motion`. Returns (T+1, N, 3)
    (X, Y, yaw)."""
    T, N, _ = root_motion.shape
    pose = np.zeros((T + 1, N, 3)) if pose0 is None else np.repeat(np.asarray(pose0, float)[None], T + 1, 0)
    for k in range(T):
        X, Y, yaw = pose[k, :, 0], pose[k, :, 1], pose[k, :, 2]
        v, vl, w = root_motion[k, :, 0], root_motion[k, :, 1], root_motion[k, :, 2]
        yaw_next = yaw + w * dt
        rot = yaw_next if after_step else yaw
        c, s = np.cos(rot), np.sin(rot)
        pose[k + 1, :, 0] = X + (c * v - s * vl) * dt
        pose[k + 1, :, 1] = Y + (s * v + c * vl) * dt
        pose[k + 1, :, 2] = yaw_next
    return pose


def step_rows(root_motion: np.ndarray, step_motion: bool) -> np.ndarray:
    """The T rows covering steps 0..T-1 of root motion read at frames 0..T (T+1, ...): frames 0..T-1
    for the instantaneous feature sets, frames 1..T (each the mean over the step that ends there)
    for the step sets."""
    return root_motion[1:] if step_motion else root_motion[:-1]


def decoded_root_path(root_motion: np.ndarray, dt: float, step_motion: bool, pose0: np.ndarray | None = None) -> np.ndarray:
    """`root_path` of the root motion read at frames 0..T (T+1, N, 3), each feature set in its own
    order (`step_rows`). Returns (T+1, N, 3)."""
    return root_path(step_rows(root_motion, step_motion), dt, pose0, after_step=step_motion)


@torch.no_grad()
def open_loop(model: InternalModel, x_hist: np.ndarray | Tensor, u_seq: np.ndarray | Tensor, n: int,
              generator: torch.Generator | None = None, noise: bool = True,
              h_hist: np.ndarray | Tensor | None = None) -> Tensor:
    """Open-loop model rollout: n particles from `x_hist` (T, n_x), then one step per control in
    u_seq (S, n_u). Returns the states (S+1, n, n_state)."""
    state = model.initial_state(torch.as_tensor(x_hist, dtype=torch.float32), n, generator,
                                **({"h_hist": torch.as_tensor(h_hist, dtype=torch.float32)} if h_hist is not None else {}))
    u_seq = torch.as_tensor(u_seq, dtype=torch.float32)
    out = [state]
    for k in range(u_seq.shape[0]):
        eps = torch.randn(n, model.n_noise, generator=generator) if (noise and model.n_noise) else None
        state = model.step(state, u_seq[k].expand(n, -1), eps)
        out.append(state)
    return torch.stack(out)
