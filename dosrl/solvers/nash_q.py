"""Tabular Nash-Q (minimax-Q) for G^N: the paper's model-free reference learner, vectorised.

Both players learn one joint ``Q(s, nu, a)`` from sampled transitions of
:class:`~dosrl.envs.SchedulingGameEnv` alone (through its model-free
:class:`~dosrl.envs.TransitionSampler`: no ``lam``, ``lam_a`` or transition tensors). At every
iteration each of ``batch`` parallel environments plays the stage-game equilibrium of the
current ``Q`` (eq. policy, solved exactly by :mod:`dosrl.matrix_game`), epsilon-mixed with
uniform exploration; the targets of the whole batch are averaged per ``(s, nu, a)`` with
``index_add`` and applied with step sizes ``1 / n^omega`` from the visit counts ``n``.

Objectives (``solver.objective``):

* ``average`` (default) — relative-value (RVI) Nash-Q on the average cost ``J~``:
  ``target = c + V(s') - V(0)``, where ``V(s) = val Q(s)``; ``V(0)`` converges to ``J~``.
* ``discounted`` — the paper's discounted objective (eq. obja_2) with any ``eta``, learned in
  relative form: ``target = c - V(0) + eta V(s')``. Its fixed point is the discounted ``Q``
  shifted by ``V_eta(0) / (2 - eta)``, so the targets stay on the scale of a stage cost and
  ``eta = 1 - 1e-8`` is usable; the normalised value is ``(1 - eta) V_eta(0) = (2 - eta) V(0)``.
* ``discounted_plain`` — the textbook normalised form ``(1 - eta) c + eta V(s')``. Its level
  moves by ``alpha (1 - eta)`` per update, so at ``eta = 1 - 1e-8`` it needs ~``1 / (1 - eta)``
  updates per entry (docs/model.md, trap 5): kept to show why the relative forms are used.

At ``N - 1`` both players are forced (eq. prob_Q): the learner sees it as a state whose action
masks allow one action each, and ``V(N-1) = Q(N-1, forced)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import checks, matrix_game
from .learning import (
    LearnerSettings,
    OnPolicyLevel,
    averaged_update,
    check_table_memory,
    exploring_restarts,
    forced_from_masks,
    linear_epsilon,
    play_step,
    restore_tabular_state,
    sample_actions,
    tabular_state,
)

__all__ = ["NashQSettings", "NashQ", "QLearningAttacker", "OBJECTIVES"]

OBJECTIVES = ("average", "discounted", "discounted_plain")
# Q and the visit counts (float64), and the batched stage solver's working set at every state
TABLE_BYTES_PER_CELL = 8 * 12


@dataclass
class NashQSettings(LearnerSettings):
    """Everything the learner is tuned by, in one place; the defaults are those of
    ``conf/solver/nash_q.yaml`` (a test keeps the two equal)."""

    objective: str = "average"  # average | discounted | discounted_plain
    eta: float = 1.0 - 1e-8  # discount for the discounted objectives
    steps: int = 300_000_000  # env-steps budget (all parallel environments together)
    batch: int = 100_000  # parallel environments
    omega: float = 0.7  # step size 1 / n^omega, in (0.5, 1]
    eps_start: float = 0.2  # exploration: uniform action with this probability ...
    eps_end: float = 0.01  # ... decaying linearly to this ...
    eps_decay_steps: int = 200_000_000  # ... over this many env steps (GLIE)
    reset_prob: float = 0.1  # per-step chance to restart an environment at a uniformly drawn state
    level_fraction: float = 0.0  # share of the batch that measures the average-cost level (average only); 0: off
    seed: int = 0

    def validate(self) -> "NashQSettings":
        checks.choice("solver.objective", self.objective, OBJECTIVES)
        if self.objective != "average":
            self.eta = checks.number("solver.eta", self.eta, 0.0, 1.0, low_open=True, high_open=True)
        for name in ("steps", "batch", "eps_decay_steps"):
            setattr(self, name, checks.integer(f"solver.{name}", getattr(self, name)))
        self.seed = checks.integer("solver.seed", self.seed, 0)
        self.omega = checks.number("solver.omega", self.omega, 0.5, 1.0, low_open=True)
        for name in ("eps_start", "eps_end", "reset_prob"):
            setattr(self, name, checks.number(f"solver.{name}", getattr(self, name), 0.0, 1.0))
        # at least one environment must explore and restart: 1 would leave none
        self.level_fraction = checks.number("solver.level_fraction", self.level_fraction, 0.0, 1.0, high_open=True)
        return self


class NashQ:
    """The learner: built from the environment alone (model-free)."""

    def __init__(self, env, settings: NashQSettings, device="cpu"):
        self.settings = settings.validate()
        self.sampler = env.transition_sampler()
        self.device = torch.device(device)
        N, m, n = self.sampler.n_states, self.sampler.n_controller, self.sampler.n_attacker
        self.shape = (N, m, n)
        check_table_memory("solver=nash_q", N, m, n, TABLE_BYTES_PER_CELL)
        self.forced = forced_from_masks(*self.sampler.masks())
        self.Q = torch.zeros(N * m * n, dtype=torch.float64, device=self.device)
        self.counts = torch.zeros(N * m * n, dtype=torch.float64, device=self.device)
        self.tau = torch.zeros(settings.batch, dtype=torch.int64, device=self.device)
        self.gen = torch.Generator(device=self.device).manual_seed(int(settings.seed))
        # the last environments play the learned pair as it stands and measure its level
        fraction = settings.level_fraction if settings.objective == "average" else 0.0
        self.level = OnPolicyLevel.in_batch(self.tau, fraction, N, self.gen)
        self.env_steps = 0
        self.iteration = 0
        self.refresh()

    # -- policies ------------------------------------------------------------------------------
    def refresh(self, states: torch.Tensor | None = None) -> None:
        """Re-solve the stage games of ``states`` (all of them by default). Only the states a batch
        updated change, and on a product state space (a network game: no forced state) most are
        untouched, so only those are solved again."""
        if states is None or self.forced is not None or 2 * states.numel() > self.shape[0]:
            self.V, self.x, self.y = matrix_game.solve_stage(self.Q.view(self.shape), self.forced)
            return
        V, x, y = matrix_game.solve(self.Q.view(self.shape)[states])
        self.V[states], self.x[states], self.y[states] = V, x, y

    def policy(self) -> tuple[np.ndarray, np.ndarray]:
        """The stage-game equilibria of the current ``Q`` (eq. policy) at every state."""
        return self.x.cpu().numpy().copy(), self.y.cpu().numpy().copy()

    def stage_values(self) -> np.ndarray:
        return self.Q.view(self.shape).cpu().numpy().copy()

    def diagnostics(self) -> dict:
        return {
            "train/value_estimate": self.value_estimate,
            "train/epsilon": self.epsilon(),
            "train/step_size_median": float(self.counts.clamp(min=1.0).pow(-self.settings.omega).median()),
        }

    @property
    def value_estimate(self) -> float:
        """The learner's own estimate of the per-step value (``J~``, or ``(1 - eta) V_eta(0)``)."""
        if self.level.ready:
            return float(self.level.level)
        if self.settings.objective == "discounted":
            return float((2.0 - self.settings.eta) * self.V[0])
        return float(self.V[0])

    def epsilon(self) -> float:
        s = self.settings
        return linear_epsilon(s.eps_start, s.eps_end, s.eps_decay_steps, self.env_steps)

    # -- one vectorised iteration ----------------------------------------------------------------
    def update(self) -> None:
        s = self.settings
        N, m, n = self.shape
        eps = self.level.exploration(self.epsilon())
        tau = self.tau
        tau_next, cost, a_c, a_a = play_step(self.sampler, self.x, self.y, tau, eps, self.gen)
        restarted, restart = exploring_restarts(tau_next, s.reset_prob, N, self.gen)
        self.tau, _ = self.level.advance(cost, tau_next, restarted, restart)
        if self.level.ready:  # the measured level in place of V(0) (average objective)
            target = cost + self.V[tau_next] - self.level.level
        elif s.objective == "average":
            target = cost + self.V[tau_next] - self.V[0]
        elif s.objective == "discounted":
            target = cost + s.eta * self.V[tau_next] - self.V[0]
        else:
            target = (1.0 - s.eta) * cost + s.eta * self.V[tau_next]
        self.Q = averaged_update(self.Q, self.counts, (tau * m + a_c) * n + a_a, target, s.omega)
        self.env_steps += tau.shape[0]
        self.iteration += 1
        self.refresh(torch.unique(tau))
        if self.level.ready:
            # values are relative: shift them so that V(0) is the level (a constant shift of Q keeps
            # every stage equilibrium), which keeps them from drifting with the level's error
            shift = float(self.V[0]) - self.level.level
            self.Q -= shift
            self.V -= shift

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "Q": self.Q.cpu().clone(),
            "counts": self.counts.cpu().clone(),
            "iteration": self.iteration,
            "level": self.level.state_dict(),
            **tabular_state(self),
        }

    def load_state_dict(self, state: dict) -> None:
        restore_tabular_state(self, state, "Nash-Q")
        self.Q = state["Q"].to(self.device, torch.float64)
        self.counts = state["counts"].to(self.device, torch.float64)
        self.iteration = int(state["iteration"])
        self.level.load_state_dict(state["level"])
        self.refresh()


# ------------------------------------------------------------------------------------------------
# The paper's baseline: an attacker adapting by standard (single-agent) Q-learning


class QLearningAttacker:
    """RVI Q-learning of the attacker's best reply to a *fixed* controller policy, model-free.

    ``Qa(s, a) <- Qa + alpha (c + Va(s') - Va(0) - Qa)`` with ``Va(s) = max_a Qa(s, a)``;
    epsilon-greedy with exploring restarts, as in :class:`NashQ`."""

    def __init__(self, env, controller: np.ndarray, settings: NashQSettings, device="cpu"):
        self.settings = settings.validate()
        self.sampler = env.transition_sampler()
        self.device = torch.device(device)
        N, n = self.sampler.n_states, self.sampler.n_attacker
        self.N, self.n = N, n
        self.x = torch.as_tensor(np.asarray(controller), dtype=torch.float64, device=self.device)
        _, ma = self.sampler.masks()
        self.mask = ma
        self.Q = torch.zeros(N, n, dtype=torch.float64, device=self.device)
        self.counts = torch.zeros(N * n, dtype=torch.float64, device=self.device)
        self.tau = torch.zeros(settings.batch, dtype=torch.int64, device=self.device)
        self.gen = torch.Generator(device=self.device).manual_seed(int(settings.seed))
        self.env_steps = 0

    def values(self) -> tuple[torch.Tensor, torch.Tensor]:
        masked = torch.where(self.mask, self.Q, -torch.inf)
        return masked.max(-1)

    def policy(self) -> np.ndarray:
        _, a = self.values()
        return np.eye(self.n)[a.cpu().numpy()]

    def update(self) -> None:
        s = self.settings
        V, greedy = self.values()
        eps = linear_epsilon(s.eps_start, s.eps_end, s.eps_decay_steps, self.env_steps)
        a_c = sample_actions(self.x, self.tau, 0.0, self.gen)
        greedy_table = torch.nn.functional.one_hot(greedy, self.n).to(torch.float64)
        a_a = sample_actions(greedy_table, self.tau, eps, self.gen)
        tau_next, cost, _, a_a = self.sampler.step(self.tau, a_c, a_a)
        target = cost + V[tau_next] - V[0]
        self.Q = averaged_update(self.Q.view(-1), self.counts, self.tau * self.n + a_a, target, s.omega).view(self.N, self.n)
        self.env_steps += self.tau.shape[0]
        self.tau, _ = exploring_restarts(tau_next, s.reset_prob, self.N, self.gen)
