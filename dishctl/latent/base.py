"""The interface every internal model offers the planner (DISH, the baselines, analytic models).

A model lives in its own *state* space (the latent z for DISH/zaz', the features for sas'/shs',
the planar pose for an analytic unicycle). The planner only needs to sample initial particles from
recent observations, step them under a control plus standard-normal noise, and read the root's
planar motion, so this is all the interface asks for.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn


class InternalModel(nn.Module):
    """Abstract internal model.

    Attributes:
        kind: 'dish' | 'sas' | 'shs' | 'zaz' | an analytic name.
        control: 'h' (searches the command) or 'a' (searches the 36-D action).
        n_u: dimension of the searched control.
        n_state: dimension of the model state.
        n_noise: dimension of the standard-normal process noise `dw` taken by `step`.
        n_x: dimension of the raw features the model reads.
        dt: model time step in seconds (0.1 in the paper).
    """

    meta: Any  # dishctl.latent.io.ModelMeta: the feature set and root-motion indices of the data
    kind: str = "abstract"
    control: str = "h"
    n_u: int = 1
    n_state: int = 0
    n_noise: int = 0
    n_x: int = 0
    dt: float = 0.1

    if TYPE_CHECKING:
        # The fitting interface of the learned models (DishModel and the baselines), which the fit
        # loop (`dishctl.latent.train`) and `dishctl.latent.quality` call on an InternalModel. Declared
        # for the type checker only: the planner-only models (e.g. planning.analytic.UnicycleModel)
        # do not have these, and at run time they still do not (getattr(model, "x_std", None) is None).
        x_mean: torch.Tensor  # buffers (n_x,): the training data's feature mean / std
        x_std: torch.Tensor

        def set_normalisation(self, x_mean: torch.Tensor | np.ndarray, x_std: torch.Tensor | np.ndarray,
                              **kw: Any) -> None: ...
        def normalise(self, x: torch.Tensor) -> torch.Tensor: ...
        def loss(self, batch: Any, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]: ...
        def evaluate(self, batch: Any, generator: torch.Generator | None = None) -> dict[str, float]: ...
        def latent(self, batch: Any, generator: torch.Generator | None = None) -> torch.Tensor: ...

    def initial_state(
        self, x_hist: torch.Tensor, n: int, generator: torch.Generator | None = None,
        h_hist: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample `n` particles of the state given raw features `x_hist` (T, n_x) of the last T
        model steps (oldest first). Returns (n, n_state). Optional `h_hist` (T, n_h): the commands
        applied at those steps (models conditioned on h use them; None means h = 0)."""
        raise NotImplementedError

    def step(
        self, state: torch.Tensor, u: torch.Tensor, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One model step of `dt`: state (N, n_state), control u (N, n_u), noise (N, n_noise)
        standard normal or None (deterministic mean step). Returns (N, n_state)."""
        raise NotImplementedError

    def root_motion(self, state: torch.Tensor) -> torch.Tensor:
        """(N, n_state) -> (N, 3): forward velocity [m/s], leftward velocity [m/s], yaw rate
        [rad/s] of the root in its heading frame (left turn = positive yaw rate)."""
        raise NotImplementedError

    def decode(self, state: torch.Tensor) -> torch.Tensor:
        """(N, n_state) -> (N, n_x) raw (de-normalised) feature means."""
        raise NotImplementedError

    def config_dict(self) -> dict[str, Any]:
        """The model's config as plain JSON-able values (saved with its weights)."""
        raise NotImplementedError

    def save(self, path: str | Path) -> None:
        raise NotImplementedError

    @classmethod
    def load(cls, path: str | Path) -> "InternalModel":
        raise NotImplementedError
