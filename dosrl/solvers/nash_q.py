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
  updates per entry (NOTES, trap 5): kept to show why the relative forms are used.

At ``N - 1`` both players are forced (eq. prob_Q): the learner sees it as a state whose action
masks allow one action each, and ``V(N-1) = Q(N-1, forced)``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .. import matrix_game
from ..errors import ConfigError

__all__ = ["NashQSettings", "NashQ", "run", "stage_solve", "OBJECTIVES"]

OBJECTIVES = ("average", "discounted", "discounted_plain")


@dataclass
class NashQSettings:
    """Everything the learner is tuned by, in one place (``conf/solver/nash_q.yaml``)."""

    objective: str = "average"  # average | discounted | discounted_plain
    eta: float = 1.0 - 1e-8  # discount for objective=discounted
    steps: int = 400_000_000  # env-steps budget (all parallel environments together)
    batch: int = 100_000  # parallel environments
    omega: float = 0.7  # step size 1 / n^omega, in (0.5, 1]
    eps_start: float = 0.2  # exploration: uniform action with this probability ...
    eps_end: float = 0.01  # ... decaying linearly to this ...
    eps_decay_steps: int = 200_000_000  # ... over this many env steps (GLIE)
    reset_prob: float = 0.0  # per-step chance to restart an environment at a uniformly drawn state
    seed: int = 0

    def validate(self) -> "NashQSettings":
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"solver.objective = {self.objective!r} is not one of {list(OBJECTIVES)}")
        if self.objective != "average" and not 0.0 < self.eta < 1.0:
            raise ConfigError(f"solver.eta = {self.eta} is outside the allowed range (0, 1)")
        for name in ("steps", "batch", "eps_decay_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or int(v) < 1:
                raise ConfigError(f"solver.{name} = {v!r} must be an integer >= 1")
            setattr(self, name, int(v))
        if not 0.5 < self.omega <= 1.0:
            raise ConfigError(f"solver.omega = {self.omega} is outside the allowed range (0.5, 1]")
        for name in ("eps_start", "eps_end", "reset_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"solver.{name} = {getattr(self, name)} is outside the allowed range [0, 1]")
        return self

    @classmethod
    def from_config(cls, scfg, game) -> "NashQSettings":
        names = {f for f in cls.__dataclass_fields__}
        kw = {k: scfg[k] for k in scfg if k in names}
        if "eta" not in kw or kw["eta"] is None:
            kw["eta"] = game.eta
        return cls(**kw).validate()


def stage_solve(Q: torch.Tensor, forced: tuple[int, int] | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Values and equilibrium strategies of every state's stage game (forced pair at ``N - 1``)."""
    V, x, y = matrix_game.solve(Q)
    if forced is not None:
        i, j = forced
        V[-1] = Q[-1, i, j]
        x[-1] = 0.0
        x[-1, i] = 1.0
        y[-1] = 0.0
        y[-1, j] = 1.0
    return V, x, y


def sample_actions(probs: torch.Tensor, tau: torch.Tensor, eps, gen: torch.Generator) -> torch.Tensor:
    """Sample from the per-state strategy ``probs[tau]``; with probability ``eps`` (a number, or
    one per environment) a uniform action."""
    k = probs.shape[1]
    u = torch.rand(2, tau.shape[0], generator=gen, device=tau.device, dtype=torch.float64)
    greedy = (u[0].unsqueeze(-1) > probs.cumsum(-1)[:, :-1][tau]).sum(-1)
    if not torch.is_tensor(eps) and eps <= 0:
        return greedy
    # given u < eps, u / eps is again uniform: one draw gives the coin and the action
    uniform = (u[1] / eps * k).long().clamp_(max=k - 1)
    return torch.where(u[1] < eps, uniform, greedy)


def averaged_update(values: torch.Tensor, counts: torch.Tensor, idx: torch.Tensor, target: torch.Tensor,
                    omega: float) -> torch.Tensor:
    """Apply a batch of targets to a table: per entry, the batch mean with one step that compounds
    the ``k`` sample steps ``1/(n+1)^omega .. 1/(n+k)^omega``; ``counts`` is advanced in place."""
    k = torch.bincount(idx, minlength=values.numel()).to(torch.float64)
    total = torch.zeros_like(values).index_add_(0, idx, target)
    beta = 1.0 - torch.exp(-k * (counts + 0.5 * (k + 1.0)).pow(-omega))
    counts += k
    return torch.where(k > 0, values + beta * (total / k.clamp(min=1.0) - values), values)


def _forced_from_masks(mc: torch.Tensor, ma: torch.Tensor) -> tuple[int, int] | None:
    full_c, full_a = mc.all(-1), ma.all(-1)
    if bool(full_c.all() and full_a.all()):
        return None
    restricted = torch.nonzero(~(full_c & full_a)).flatten().tolist()
    if restricted != [mc.shape[0] - 1] or int(mc[-1].sum()) != 1 or int(ma[-1].sum()) != 1:
        raise ConfigError("Nash-Q supports action masks that force one action per player in the last state only")
    return int(mc[-1].nonzero()), int(ma[-1].nonzero())


class NashQ:
    """The learner: built from the environment alone (model-free)."""

    def __init__(self, env, settings: NashQSettings, device="cpu"):
        self.settings = settings.validate()
        self.sampler = env.transition_sampler()
        self.device = torch.device(device)
        N, m, n = self.sampler.n_states, self.sampler.n_controller, self.sampler.n_attacker
        self.shape = (N, m, n)
        self.forced = _forced_from_masks(*self.sampler.masks())
        self.Q = torch.zeros(N * m * n, dtype=torch.float64, device=self.device)
        self.counts = torch.zeros(N * m * n, dtype=torch.float64, device=self.device)
        self.tau = torch.zeros(settings.batch, dtype=torch.int64, device=self.device)
        self.gen = torch.Generator(device=self.device).manual_seed(int(settings.seed))
        self.env_steps = 0
        self.iteration = 0
        self.refresh()

    # -- policies ------------------------------------------------------------------------------
    def refresh(self) -> None:
        self.V, self.x, self.y = stage_solve(self.Q.view(self.shape), self.forced)

    @property
    def value_estimate(self) -> float:
        """The learner's own estimate of the per-step value (``J~``, or ``(1 - eta) V_eta(0)``)."""
        if self.settings.objective == "discounted":
            return float((2.0 - self.settings.eta) * self.V[0])
        return float(self.V[0])

    def epsilon(self) -> float:
        s = self.settings
        frac = min(1.0, self.env_steps / s.eps_decay_steps)
        return s.eps_start + frac * (s.eps_end - s.eps_start)

    # -- one vectorised iteration ----------------------------------------------------------------
    def update(self) -> None:
        s = self.settings
        N, m, n = self.shape
        eps = self.epsilon()
        tau = self.tau
        a_c = sample_actions(self.x, tau, eps, self.gen)
        a_a = sample_actions(self.y, tau, eps, self.gen)
        tau_next, cost, a_c, a_a = self.sampler.step(tau, a_c, a_a)
        if s.objective == "average":
            target = cost + self.V[tau_next] - self.V[0]
        elif s.objective == "discounted":
            target = cost + s.eta * self.V[tau_next] - self.V[0]
        else:
            target = (1.0 - s.eta) * cost + s.eta * self.V[tau_next]
        self.Q = averaged_update(self.Q, self.counts, (tau * m + a_c) * n + a_a, target, s.omega)
        if s.reset_prob > 0:
            u = torch.rand(tau_next.shape, generator=self.gen, device=self.device, dtype=torch.float64)
            fresh = torch.randint(0, N, tau_next.shape, generator=self.gen, device=self.device)
            tau_next = torch.where(u < s.reset_prob, fresh, tau_next)
        self.tau = tau_next
        self.env_steps += tau.shape[0]
        self.iteration += 1
        self.refresh()

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "Q": self.Q.cpu().clone(),
            "counts": self.counts.cpu().clone(),
            "tau": self.tau.cpu().clone(),
            "env_steps": self.env_steps,
            "iteration": self.iteration,
            "rng": self.gen.get_state(),
            "env_rng": self.sampler.rng_state(),
            "settings": asdict(self.settings),
            "shape": self.shape,
        }

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["shape"]) != self.shape:
            raise ConfigError(f"the Nash-Q state was learned on a game of shape {tuple(state['shape'])}, not {self.shape}")
        self.Q = state["Q"].to(self.device, torch.float64)
        self.counts = state["counts"].to(self.device, torch.float64)
        self.tau = state["tau"].to(self.device)
        self.env_steps = int(state["env_steps"])
        self.iteration = int(state["iteration"])
        self.gen.set_state(state["rng"])
        self.sampler.set_rng_state(state["env_rng"])
        self.refresh()


# ------------------------------------------------------------------------------------------------
# solver=nash_q for python -m dosrl


def run(cfg, game, out_dir):
    """Train Nash-Q on ``game`` (seen only through its environment), log, checkpoint, return."""
    from .monitor import TrainingRun

    settings = NashQSettings.from_config(cfg.solver, game)
    tr = TrainingRun(cfg, game, out_dir, "nash_q", lambda env, dev: NashQ(env, settings, device=dev),
                     settings.steps, eval_every=10_000_000, checkpoint_every=100_000_000)
    learner, mon = tr.learner, tr.mon

    def save():
        tr.save(learner.state_dict(), learner.x.cpu().numpy(), learner.y.cpu().numpy())

    t_train = time.perf_counter()
    while learner.env_steps < settings.steps:
        learner.update()
        if tr.eval_due():
            rate = mon.advance(learner.env_steps)
            Q = learner.Q.view(learner.shape)
            m = mon.evaluate(learner.env_steps, learner.x.cpu().numpy(), learner.y.cpu().numpy(), {
                "train/value_estimate": learner.value_estimate,
                "train/epsilon": learner.epsilon(),
                "train/step_size_median": float(learner.counts.clamp(min=1.0).pow(-settings.omega).median()),
                "train/env_steps_per_s": rate,
            })
            mon.image("q/controller_idle_minus_transmit", (Q[:, 0, :] - Q[:, -1, :]).cpu().numpy().T, learner.env_steps)
            mon.bar.set_postfix(value=f"{learner.value_estimate:.4g}", nash_conv=f"{m['exact/nash_conv']:.3g}")
        if tr.checkpoint_due():
            save()
    train_s = time.perf_counter() - t_train
    save()
    mon.close()
    return tr.result(learner.x.cpu().numpy(), learner.y.cpu().numpy(), train_s, learning_objective=settings.objective)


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
        B = self.tau.shape[0]
        V, greedy = self.values()
        eps = s.eps_start + min(1.0, self.env_steps / s.eps_decay_steps) * (s.eps_end - s.eps_start)
        u = torch.rand(3, B, generator=self.gen, device=self.device, dtype=torch.float64)
        a_c = (u[0].unsqueeze(-1) > self.x.cumsum(-1)[:, :-1][self.tau]).sum(-1)
        a_a = torch.where(u[1] < eps, (u[1] / max(eps, 1e-300) * self.n).long().clamp_(max=self.n - 1), greedy[self.tau])
        tau_next, cost, _, a_a = self.sampler.step(self.tau, a_c, a_a)
        target = cost + V[tau_next] - V[0]
        self.Q = averaged_update(self.Q.view(-1), self.counts, self.tau * self.n + a_a, target, s.omega).view(self.N, self.n)
        if s.reset_prob > 0:
            fresh = torch.randint(0, self.N, (B,), generator=self.gen, device=self.device)
            tau_next = torch.where(u[2] < s.reset_prob, fresh, tau_next)
        self.tau = tau_next
        self.env_steps += B


def adaptive_attacker_run(cfg, system, game, controller: np.ndarray, source: str) -> dict:
    """``eval.attacker=q_learning``: the controller's policy against an attacker that learns."""
    from .. import app
    from ..envs import SchedulingGameEnv
    from ..evaluate import best_response, format_eval, mc_report

    ev_cfg = cfg.eval
    device = str(cfg.get("device", "cpu"))
    qcfg = ev_cfg.get("q_learning") or {}
    settings = NashQSettings(**{k: qcfg[k] for k in qcfg if k in NashQSettings.__dataclass_fields__}).validate()
    env = SchedulingGameEnv(game, device=device, seed=int(ev_cfg.seed) + 7)
    learner = QLearningAttacker(env, controller, settings, device=device)
    t0 = time.perf_counter()
    while learner.env_steps < settings.steps:
        learner.update()
    learn_s = time.perf_counter() - t0
    y = learner.policy()
    out = mc_report(game, controller, y, ev_cfg, source + ", attacker: Q-learning", None, device=device,
                    attacker="q_learning")
    br_value, _ = best_response(game, controller, "attacker", eta=1.0)
    learned_value = out["exact_value"]  # the controller against the attacker's learned policy
    out.update({
        "best_response_value": br_value,
        "attacker_shortfall": (br_value - learned_value) / abs(br_value),
        "q_learning_steps": learner.env_steps,
        "q_learning_s": learn_s,
    })
    app.write_outputs(app.run_dir(), out, "eval.json")
    print(format_eval(out), flush=True)
    print(f"  learned attacker reaches {learned_value:.6g} of the exact best response {br_value:.6g}", flush=True)
    print(f"  eval: {app.run_dir() / 'eval.json'}", flush=True)
    return out
