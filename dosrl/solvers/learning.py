"""What the model-free learners share: the :class:`Learner` protocol one training loop drives,
settings read from a plain mapping and checked at the door, exploration schedules, sampling of
mixed strategies, exploring restarts and the batch-averaged stochastic-approximation step.

Nothing here knows the game: learners see the environment only through its
:class:`~dosrl.envs.TransitionSampler` (state and action counts, action masks, sampled steps).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from .. import checks
from ..errors import ConfigError
from ..policies import cdf_table, inverse_cdf

__all__ = [
    "Learner",
    "LearnerSettings",
    "linear_epsilon",
    "sample_actions",
    "play_step",
    "exploring_restarts",
    "averaged_update",
    "forced_from_masks",
    "tabular_state",
    "restore_tabular_state",
    "check_table_memory",
    "OnPolicyLevel",
]


@runtime_checkable
class Learner(Protocol):
    """What the training loop (:mod:`dosrl.cli.training`) needs of a learner."""

    settings: "LearnerSettings"
    env_steps: int  # environment steps taken so far (all parallel environments together)

    def update(self) -> None:
        """One batched step of every environment and the learning that follows it."""

    def policy(self) -> tuple[np.ndarray, np.ndarray]:
        """The pair the learner returns now: ``[N, m]`` and ``[N, n]`` probability tables."""

    @property
    def value_estimate(self) -> float:
        """The learner's own estimate of the per-step value of the game."""

    def stage_values(self) -> np.ndarray:
        """The learned stage matrices ``Q(tau, ., .)`` behind :meth:`policy`, ``[N, m, n]``."""

    def diagnostics(self) -> dict:
        """Scalars worth logging (``name -> float``)."""

    def state_dict(self) -> dict:
        """Everything needed to continue exactly (tensors and plain Python values only)."""

    def load_state_dict(self, state: dict) -> None: ...


@dataclasses.dataclass
class LearnerSettings:
    """Base of the learners' settings: a dataclass of plain values, one field per config key."""

    # Keys that may differ on resume: they change how long a run goes, not what it computes.
    RESUMABLE = ("steps",)

    def validate(self):  # pragma: no cover - every learner overrides it
        return self

    def validate_exploration(self) -> None:
        """The settings every sampling learner has: the epsilon schedule, exploring restarts and
        the seed, and the measured level's share of the environments where the learner has one."""
        self.eps_decay_steps = checks.integer("solver.eps_decay_steps", self.eps_decay_steps)
        for name in ("eps_start", "eps_end", "reset_prob"):
            setattr(self, name, checks.number(f"solver.{name}", getattr(self, name), 0.0, 1.0))
        self.seed = checks.integer("solver.seed", self.seed, 0)
        if hasattr(self, "level_fraction"):
            # at least one environment must explore and restart: 1 would leave none
            self.level_fraction = checks.number("solver.level_fraction", self.level_fraction, 0.0, 1.0,
                                                high_open=True)

    @classmethod
    def from_config(cls, cfg, **fallback):
        """Settings from a mapping (``conf/solver/<name>.yaml``); keys that are not settings of
        this learner (the training loop's own) are ignored, and a ``None`` value takes
        ``fallback[key]`` or the default."""
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: cfg[k] for k in cfg if k in names and cfg[k] is not None}
        for k, v in fallback.items():
            if kw.get(k) is None and v is not None:
                kw[k] = v
        return cls(**kw).validate()

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def resume_conflicts(self, saved: dict) -> list[str]:
        """Settings that differ from ``saved`` (a checkpoint's) and would change the result."""
        here = self.as_dict()
        return [k for k in sorted(here) if k not in self.RESUMABLE and k in saved and saved[k] != here[k]] + [
            k for k in sorted(here) if k not in saved and k not in self.RESUMABLE]


def linear_epsilon(start: float, end: float, decay_steps: int, steps: int) -> float:
    """Exploration rate decaying linearly from ``start`` to ``end`` over ``decay_steps`` (GLIE)."""
    return start + min(1.0, steps / decay_steps) * (end - start)


def sample_actions(probs: torch.Tensor, tau: torch.Tensor, eps, gen: torch.Generator) -> torch.Tensor:
    """Sample from the per-state strategy ``probs[tau]``; with probability ``eps`` (a number, or
    one per environment) a uniform action instead."""
    k = probs.shape[1]
    u = torch.rand(2, tau.shape[0], generator=gen, device=tau.device, dtype=torch.float64)
    greedy = inverse_cdf(cdf_table(probs), tau, u[0])
    if not torch.is_tensor(eps) and eps <= 0:
        return greedy
    # given u < eps, u / eps is again uniform: one draw gives the coin and the action
    uniform = (u[1] / eps * k).long().clamp_(max=k - 1)
    return torch.where(u[1] < eps, uniform, greedy)


def play_step(sampler, x: torch.Tensor, y: torch.Tensor, tau: torch.Tensor, eps, gen: torch.Generator):
    """Both players sample from their per-state strategies (epsilon-uniform), and every
    environment steps once: ``(tau_next, cost, played a_c, played a_a)``."""
    a_c = sample_actions(x, tau, eps, gen)
    a_a = sample_actions(y, tau, eps, gen)
    return sampler.step(tau, a_c, a_a)


def exploring_restarts(tau_next: torch.Tensor, prob: float, n_states: int,
                       gen: torch.Generator, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Restart each environment with probability ``prob`` at a uniformly drawn state (so that the
    rarely visited deep holding times are learned too), or at one drawn from ``weights`` (one
    non-negative number per state). Returns ``(next states, restarted)``."""
    if prob <= 0:
        return tau_next, torch.zeros_like(tau_next, dtype=torch.bool)
    u = torch.rand(tau_next.shape, generator=gen, device=tau_next.device, dtype=torch.float64)
    if weights is None:
        fresh = torch.randint(0, n_states, tau_next.shape, generator=gen, device=tau_next.device)
    else:
        fresh = torch.multinomial(weights, tau_next.numel(), replacement=True, generator=gen).view(tau_next.shape)
    restart = u < prob
    return torch.where(restart, fresh, tau_next), restart


def averaged_update(values: torch.Tensor, counts: torch.Tensor, idx: torch.Tensor, target: torch.Tensor,
                    omega: float) -> torch.Tensor:
    """Apply a batch of targets to a table: per entry, the batch mean with one step that compounds
    the ``k`` sample steps ``1/(n+1)^omega .. 1/(n+k)^omega``; ``counts`` is advanced in place."""
    k = torch.bincount(idx, minlength=values.numel()).to(torch.float64)
    total = torch.zeros_like(values).index_add_(0, idx, target)
    beta = 1.0 - torch.exp(-k * (counts + 0.5 * (k + 1.0)).pow(-omega))
    counts += k
    return torch.where(k > 0, values + beta * (total / k.clamp(min=1.0) - values), values)


class OnPolicyLevel:
    """The average cost ``J`` of the pair being learned, measured on environments that play it
    as it stands (no exploration, no restarts): the level of the average-cost targets.

    Relative value iteration takes its level from ``V(0)``, which is right only once values have
    propagated around the whole renewal cycle; at holding times in the hundreds that takes far
    longer than a run, and a level that is off by a few percent moves every threshold. Here the
    level is the renewal-reward ratio of the cycles these environments complete (from one
    arrival at holding time 0 to the next): total cost over total length, each sum weighted
    exponentially with a horizon of ``cycles`` observed mean return times (so it adapts to the
    game's cycles, and forgets the pair's past), trusted once twice that horizon has passed.
    Whole cycles make it unbiased however the environments are phased (a time average over
    environments in step would oscillate with their cycle); the first, partial cycle of each
    environment is not counted. Everything comes from observed costs and arrivals."""

    def __init__(self, n_envs: int, device="cpu", cycles: float = 4.0, min_horizon: float = 100.0):
        self.cycles, self.min_horizon = float(cycles), float(min_horizon)
        self.cycle_cost = torch.zeros(n_envs, dtype=torch.float64, device=device)
        self.cycle_len = torch.zeros(n_envs, dtype=torch.float64, device=device)
        self.started = torch.zeros(n_envs, dtype=torch.bool, device=device)  # has arrived at 0 once
        self.weighted = [0.0, 0.0, 0.0]  # completed cycles' cost, length and count, weighted
        self.iterations = 0
        self.horizon = self.min_horizon

    @classmethod
    def in_batch(cls, tau: torch.Tensor, fraction: float, n_states: int, gen: torch.Generator) -> "OnPolicyLevel":
        """The level measured by the last ``int(fraction * batch)`` environments of ``tau``
        (whose holding times are staggered over ``0..n_states-1`` in place); ``explores`` marks
        the others, which explore and restart as before."""
        B = tau.shape[0]
        level = cls(int(B * fraction), tau.device)
        level.explores = torch.arange(B, device=tau.device) < B - level.n_envs
        tau[~level.explores] = torch.randint(0, n_states, (level.n_envs,), generator=gen, device=tau.device)
        return level

    @property
    def n_envs(self) -> int:
        return self.cycle_cost.shape[0]

    def exploration(self, eps):
        """The batch's exploration rates with the level environments' set to 0."""
        return torch.where(self.explores, eps, 0.0) if self.n_envs else eps

    def advance(self, cost: torch.Tensor, tau_next: torch.Tensor, restarted: torch.Tensor,
                restart: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Observe the level environments' step, and undo their exploring restarts: the batch's
        next holding times and restart flags."""
        if not self.n_envs:
            return restarted, restart
        self.observe(cost[~self.explores], tau_next[~self.explores])
        return torch.where(self.explores, restarted, tau_next), restart & self.explores

    @property
    def return_time(self) -> float:
        """Observed mean length of a cycle, from arrival to arrival at holding time 0."""
        _, length, count = self.weighted
        return length / count if count > 0 else math.inf

    @property
    def level(self) -> float | None:
        cost, length, _ = self.weighted
        return cost / length if length > 0 else None

    @property
    def ready(self) -> bool:
        return self.iterations > 2 * self.horizon and self.weighted[2] >= 10.0

    def observe(self, cost: torch.Tensor, tau_next: torch.Tensor) -> None:
        """One step of the level environments: their costs and next holding times."""
        self.cycle_cost += cost
        self.cycle_len += 1.0
        arrived = tau_next == 0
        done = arrived & self.started
        keep = 1.0 - 1.0 / self.horizon
        step = (float(self.cycle_cost[done].sum()), float(self.cycle_len[done].sum()), float(done.sum()))
        self.weighted = [keep * w + v for w, v in zip(self.weighted, step)]
        self.cycle_cost[arrived] = 0.0
        self.cycle_len[arrived] = 0.0
        self.started |= arrived
        self.iterations += 1
        ret = self.return_time
        self.horizon = max(self.min_horizon, self.cycles * ret) if math.isfinite(ret) else self.min_horizon

    def state_dict(self) -> dict:
        return {"weighted": list(self.weighted), "iterations": self.iterations, "horizon": self.horizon,
                "cycle_cost": self.cycle_cost.cpu().clone(), "cycle_len": self.cycle_len.cpu().clone(),
                "started": self.started.cpu().clone()}

    def load_state_dict(self, state: dict) -> None:
        self.weighted = [float(v) for v in state["weighted"]]
        self.iterations, self.horizon = int(state["iterations"]), float(state["horizon"])
        dev = self.cycle_cost.device
        self.cycle_cost, self.cycle_len = state["cycle_cost"].to(dev), state["cycle_len"].to(dev)
        self.started = state["started"].to(dev)


def forced_from_masks(mc: torch.Tensor, ma: torch.Tensor) -> tuple[int, int] | None:
    """The forced pair at the last state read off the action masks the players observe, or None."""
    if mc.stride(0) == 0 and ma.stride(0) == 0:  # one row for every state (a product space's view)
        if bool(mc[0].all() and ma[0].all()):
            return None
    full_c, full_a = mc.all(-1), ma.all(-1)
    if bool(full_c.all() and full_a.all()):
        return None
    restricted = torch.nonzero(~(full_c & full_a)).flatten().tolist()
    if restricted != [mc.shape[0] - 1] or int(mc[-1].sum()) != 1 or int(ma[-1].sum()) != 1:
        raise ConfigError("the learners support action masks that force one action per player in the last state only")
    return int(mc[-1].nonzero()), int(ma[-1].nonzero())


def tabular_state(learner) -> dict:
    """The checkpoint entries every tabular learner shares: where its environments are, how far
    it has come, both generators, its settings and the game's shape."""
    return {"tau": learner.tau.cpu().clone(), "env_steps": learner.env_steps, "rng": learner.gen.get_state(),
            "env_rng": learner.sampler.rng_state(), "settings": learner.settings.as_dict(),
            "shape": tuple(learner.shape)}


def restore_tabular_state(learner, state: dict, name: str) -> None:
    """Restore :func:`tabular_state`'s entries, refusing a state learned on another game shape."""
    if tuple(state["shape"]) != learner.shape:
        raise ValueError(f"the {name} state was learned on a game of shape {tuple(state['shape'])}, "
                         f"not {learner.shape}")
    learner.tau = state["tau"].to(learner.device)
    learner.env_steps = int(state["env_steps"])
    learner.gen.set_state(state["rng"])
    learner.sampler.set_rng_state(state["env_rng"])


def memory_bytes() -> int:
    """This machine's physical memory."""
    return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))


def check_table_memory(name: str, n_states: int, m: int, n: int, bytes_per_cell: int) -> None:
    """Refuse, with one line giving the size, tables of ``n_states x m x n`` cells that would take
    more than half of this machine's memory (a product state space: ``N^K`` grows fast)."""
    need, have = n_states * m * n * bytes_per_cell, memory_bytes()
    if need > have // 2:
        raise ConfigError(f"{name}: its tables over {n_states:,} states x {m} x {n} actions ({n_states * m * n:,} cells) "
                          f"need about {need / 2**30:.1f} GiB, more than half of this machine's {have / 2**30:.1f} GiB; "
                          "use solver=minimax_dqn, which stores no table")

