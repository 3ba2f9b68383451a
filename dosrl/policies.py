"""Policies for either player as TorchRL modules: tabular mixed, threshold and uniform random.

A tabular policy is an ``[N, k]`` table of action probabilities indexed by the holding time
(``[K, N, k]`` time-varying tables are played by their first step). As a
:class:`tensordict.nn.TensorDictModule` it reads ``("<group>", "tau")`` and writes
``("<group>", "action")``, so it plugs into ``env.rollout`` and TorchRL collectors for either
environment.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from .errors import ConfigError

__all__ = ["TabularSampler", "tabular_module", "threshold_policy", "random_policy", "policy_pair_module"]


class TabularSampler(torch.nn.Module):
    """Samples an action from ``probs[tau]`` by inverse CDF, with its own seeded generator."""

    def __init__(self, probs, seed: int = 0):
        super().__init__()
        probs = torch.as_tensor(np.asarray(probs), dtype=torch.float64)
        if probs.dim() != 2:
            raise ConfigError(f"a tabular policy is an [N, k] table of probabilities, got shape {tuple(probs.shape)}")
        self.register_buffer("cdf", probs.cumsum(-1)[:, :-1].contiguous())
        self.gen = torch.Generator(device="cpu").manual_seed(seed)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        u = torch.rand(tau.shape, generator=self.gen, dtype=torch.float64).to(tau.device)
        return (u.unsqueeze(-1) > self.cdf[tau]).sum(-1)


def tabular_module(probs, group: str, seed: int = 0) -> TensorDictModule:
    """The policy ``probs`` for ``group`` (``"controller"`` or ``"attacker"``) as a module."""
    probs = np.asarray(probs)
    if probs.ndim == 3:
        probs = probs[0]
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
