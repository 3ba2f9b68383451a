"""Policies for either player as TorchRL modules: tabular mixed, threshold and uniform random.

A tabular policy is an ``[N, k]`` table of action probabilities indexed by the holding time.
Time-varying (finite-horizon) tables ``[K, N, k]`` are refused: the environments' observations
carry no step index for every player, and playing the first step only would be a different policy. As a
:class:`tensordict.nn.TensorDictModule` it reads ``("<group>", "tau")`` and writes
``("<group>", "action")``, so it plugs into ``env.rollout`` and TorchRL collectors for either
environment.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from .errors import ConfigError

__all__ = ["inverse_cdf", "cdf_table", "TabularSampler", "tabular_module", "threshold_policy", "random_policy",
           "policy_pair_module"]


def inverse_cdf(cdf: torch.Tensor, idx: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Actions drawn by inverse CDF: ``cdf`` is ``[N, k - 1]`` (each row's cumulative sums
    without the last), ``idx`` the state of each draw and ``u`` its uniform in [0, 1)."""
    if cdf.shape[1] == 1:  # two actions: one comparison
        return (u > cdf[idx, 0]).long()
    return (u.unsqueeze(-1) > cdf[idx]).sum(-1)


def cdf_table(probs: torch.Tensor) -> torch.Tensor:
    """The ``[N, k - 1]`` table :func:`inverse_cdf` reads, from probabilities ``[N, k]``."""
    return probs.cumsum(-1)[:, :-1].contiguous()


class TabularSampler(torch.nn.Module):
    """Samples an action from ``probs[tau]`` by inverse CDF, with its own seeded generator."""

    def __init__(self, probs, seed: int = 0):
        super().__init__()
        probs = torch.as_tensor(np.asarray(probs), dtype=torch.float64)
        if probs.dim() != 2:
            raise ConfigError(f"a tabular policy is an [N, k] table of probabilities, got shape {tuple(probs.shape)}")
        self.register_buffer("cdf", cdf_table(probs))
        self.gen = torch.Generator(device="cpu").manual_seed(seed)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        u = torch.rand(tau.shape, generator=self.gen, dtype=torch.float64).to(tau.device)
        return inverse_cdf(self.cdf, tau, u)


def tabular_module(probs, group: str, seed: int = 0) -> TensorDictModule:
    """The policy ``probs`` for ``group`` (``"controller"`` or ``"attacker"``) as a module."""
    probs = np.asarray(probs)
    if probs.ndim == 3:
        raise ConfigError(f"the {group} policy is time-varying (shape {probs.shape}, a finite-horizon solution): "
                          "tabular modules play stationary [N, k] policies; evaluate it exactly with "
                          "dosrl.evaluate.policy_summary")
    return TensorDictModule(TabularSampler(probs, seed), in_keys=[(group, "tau")], out_keys=[(group, "action")])


def threshold_policy(N: int, n_actions: int, threshold: int, action: int | None = None) -> np.ndarray:
    """Play ``action`` (default: the last, e.g. transmit / attack) from state ``threshold`` on
    and idle (action 0) below it (eq. thres)."""
    if isinstance(threshold, bool) or int(threshold) != threshold or not 0 <= int(threshold) <= N:
        raise ConfigError(f"a threshold must be an integer in [0, N] = [0, {N}], got {threshold!r}")
    action = n_actions - 1 if action is None else int(action)
    table = np.zeros((N, n_actions))
    table[: int(threshold), 0] = 1.0
    table[int(threshold):, action] = 1.0
    return table


def random_policy(N: int, n_actions: int) -> np.ndarray:
    return np.full((N, n_actions), 1.0 / n_actions)


def policy_pair_module(controller, attacker, seed: int = 0) -> TensorDictSequential:
    """Both players' tabular policies as one module for ``env.rollout(policy=...)``."""
    return TensorDictSequential(
        tabular_module(controller, "controller", seed), tabular_module(attacker, "attacker", seed + 1)
    )
