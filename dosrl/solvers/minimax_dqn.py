"""Neural minimax-Q (minimax-DQN) for long truncations of G^N, built from TorchRL parts.

One network maps features of the holding time to the whole ``m x n`` stage matrix
``Q(tau, ., .)``; the stage games of a *target* network at the next state, solved exactly by the
batched matrix-game solver, give the targets (Minimax-DQN, Fan et al. 2020). Parts:
``torchrl.modules.MLP`` in a ``TensorDictModule``, a ``torchrl.data`` replay buffer on
``LazyTensorStorage``, a ``LossModule`` whose target parameters ``SoftUpdate`` tracks, and batched
stepping of :class:`~dosrl.envs.SchedulingGameEnv` through its model-free sampler.

Variants (``solver.variant``):

* ``average`` — differential (RVI) targets ``c + V'(s') - V'(0)``; ``V(0)`` estimates ``J~``;
* ``discounted`` — ``c + eta V'(s') - V'(0)``, the relative form of the discounted objective
  (usable at ``eta = 1 - 1e-8``, see :mod:`dosrl.solvers.nash_q`);
* ``double`` — average-cost targets where the online network picks the stage strategies at
  ``s'`` and the target network scores them (double minimax-Q).

Scale of costs: ``tr(M f^tau(Pbar))`` and with it ``Q`` span orders of magnitude over the
holding times. The network predicts ``(Q - mu(tau)) / sigma(tau)``, where ``mu`` and ``sigma``
are running means and standard deviations of the targets in log-spaced holding-time buckets,
interpolated between buckets: a learned, model-free scale that keeps every state's targets of
order one (a per-state form of PopArt's target normalisation, without its output preservation,
which per-state statistics cannot have).

Status (measured, see ``benchmarks/bench_minimax_dqn.py``): this learner reaches the exact
equilibrium where the attacker is mostly silent (paper game, ``lam_a = 0.6``) but diverges in the
mixing regime (``lam_a = 0.4``), where the targets span ``1e3..1e10`` over ``N = 50``: the
statistics track the targets they normalise, a feedback of gain ~1 that lets the maximiser's
bias compound. Normalising by the observed cost scale instead, a learned average cost ``rho``
(differential Q-learning) and a separate level parameter were tried and were worse. The
large-N targets of its issue are not met.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictParams
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP
from torchrl.objectives import LossModule
from torchrl.objectives.utils import SoftUpdate

from .. import matrix_game
from ..errors import ConfigError
from .nash_q import _forced_from_masks, sample_actions, stage_solve

__all__ = ["DQNSettings", "MinimaxDQN", "MinimaxQLoss", "run", "features"]

VARIANTS = ("average", "discounted", "double")


@dataclass
class DQNSettings:
    """All of minimax-DQN's settings (``conf/solver/minimax_dqn.yaml``)."""

    variant: str = "average"
    eta: float = 1.0 - 1e-8
    steps: int = 20_000_000  # env steps (all parallel environments)
    n_envs: int = 2048
    buffer_size: int = 1_000_000
    batch_size: int = 4096
    updates_per_iter: int = 1
    lr: float = 1e-3
    hidden: int = 128
    depth: int = 3
    fourier: int = 12  # Fourier features of log(1 + tau)
    tau_target: float = 0.01  # SoftUpdate rate of the target network
    eps_start: float = 0.3
    eps_end: float = 0.02
    eps_decay_steps: int = 10_000_000
    reset_prob: float = 0.05
    buckets: int = 48
    stats_rate: float = 0.01
    warmup_steps: int = 100_000
    policy_every: int = 10  # iterations between refreshing the behaviour policy table
    grad_clip: float = 10.0
    seed: int = 0

    def validate(self) -> "DQNSettings":
        if self.variant not in VARIANTS:
            raise ConfigError(f"solver.variant = {self.variant!r} is not one of {list(VARIANTS)}")
        if self.variant == "discounted" and not 0.0 < self.eta < 1.0:
            raise ConfigError(f"solver.eta = {self.eta} is outside the allowed range (0, 1)")
        for name in ("steps", "n_envs", "buffer_size", "batch_size", "updates_per_iter", "hidden", "depth",
                     "fourier", "eps_decay_steps", "buckets", "policy_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or int(v) < 1:
                raise ConfigError(f"solver.{name} = {v!r} must be an integer >= 1")
            setattr(self, name, int(v))
        if self.warmup_steps < 0:
            raise ConfigError(f"solver.warmup_steps = {self.warmup_steps} must be >= 0")
        if not self.lr > 0:
            raise ConfigError(f"solver.lr = {self.lr} must be positive")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"solver.batch_size = {self.batch_size} is larger than solver.buffer_size = {self.buffer_size}")
        for name in ("tau_target", "stats_rate"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"solver.{name} = {getattr(self, name)} is outside the allowed range (0, 1]")
        for name in ("eps_start", "eps_end", "reset_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"solver.{name} = {getattr(self, name)} is outside the allowed range [0, 1]")
        if not self.grad_clip > 0:
            raise ConfigError(f"solver.grad_clip = {self.grad_clip} must be positive")
        return self

    @classmethod
    def from_config(cls, scfg, game) -> "DQNSettings":
        kw = {k: scfg[k] for k in scfg if k in cls.__dataclass_fields__}
        for k in ("lr", "tau_target", "stats_rate", "eta", "eps_start", "eps_end", "reset_prob", "grad_clip"):
            if k in kw and kw[k] is not None:
                kw[k] = float(kw[k])
        if kw.get("eta") is None:
            kw["eta"] = game.eta
        return cls(**kw).validate()


def features(tau: torch.Tensor, N: int, k: int) -> torch.Tensor:
    """``[tau/(N-1), z, cos(pi j z), sin(pi j z)]_{j=1..k}`` with ``z = log(1+tau)/log(N)``:
    fine resolution at small holding times (where thresholds sit), smooth far out."""
    t = tau.to(torch.float32)
    z = torch.log1p(t) / math.log(max(N, 2))
    u = t / max(N - 1, 1)
    j = torch.arange(1, k + 1, dtype=torch.float32, device=tau.device)
    ang = math.pi * z.unsqueeze(-1) * j
    return torch.cat([u.unsqueeze(-1), z.unsqueeze(-1), torch.cos(ang), torch.sin(ang)], dim=-1)


class BucketScale(nn.Module):
    """Running mean and standard deviation of the targets in log-spaced holding-time buckets,
    interpolated between buckets: ``Q = mu(tau) + sigma(tau) * net(tau)``."""

    def __init__(self, N: int, buckets: int, rate: float):
        super().__init__()
        self.N, self.B, self.rate = N, buckets, rate
        self.register_buffer("mean", torch.zeros(buckets, dtype=torch.float64))
        self.register_buffer("sq", torch.ones(buckets, dtype=torch.float64))
        self.register_buffer("seen", torch.zeros(buckets, dtype=torch.float64))

    def _pos(self, tau: torch.Tensor) -> torch.Tensor:
        return torch.log1p(tau.double()) / math.log(self.N) * (self.B - 1)

    def update(self, tau: torch.Tensor, target: torch.Tensor) -> None:
        b = self._pos(tau).round().long().clamp_(0, self.B - 1)
        cnt = torch.bincount(b, minlength=self.B).double()
        s1 = torch.zeros(self.B, dtype=torch.float64, device=tau.device).index_add_(0, b, target)
        s2 = torch.zeros(self.B, dtype=torch.float64, device=tau.device).index_add_(0, b, target * target)
        has = cnt > 0
        # cumulative averages until a bucket has seen 1/rate samples, exponential after
        w = torch.where(has, torch.maximum(cnt / (self.seen + cnt), torch.full_like(cnt, self.rate)), torch.zeros_like(cnt))
        self.mean.copy_(torch.where(has, (1 - w) * self.mean + w * s1 / cnt.clamp(min=1), self.mean))
        self.sq.copy_(torch.where(has, (1 - w) * self.sq + w * s2 / cnt.clamp(min=1), self.sq))
        self.seen += cnt
        if not bool((self.seen > 0).all()):  # unseen buckets borrow from the nearest seen one below
            idx = torch.arange(self.B, device=tau.device)
            last = torch.where(self.seen > 0, idx, torch.zeros_like(idx)).cummax(0).values
            self.mean.copy_(self.mean[last])
            self.sq.copy_(self.sq[last])

    def __call__(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pos = self._pos(tau)
        lo = pos.floor().long().clamp_(0, self.B - 1)
        hi = (lo + 1).clamp_(max=self.B - 1)
        f = (pos - lo.double()).clamp_(0, 1)
        std = (self.sq - self.mean**2).clamp(min=0).sqrt()
        std = torch.maximum(std, 1e-3 * self.mean.abs() + 1e-6)
        return (1 - f) * self.mean[lo] + f * self.mean[hi], (1 - f) * std[lo] + f * std[hi]


class MinimaxQLoss(LossModule):
    """Minimax-Q regression on normalised targets; holds the target network for ``SoftUpdate``."""

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModule, scale: BucketScale, shape, forced, settings: DQNSettings, N: int):
        super().__init__()
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.scale = scale
        self.shape, self.forced, self.settings, self.N = shape, forced, settings, N

    def matrices(self, tau: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Unnormalised ``Q(tau, ., .)`` in float64 from the online (or target) network."""
        m, n = self.shape
        td = TensorDict({"features": features(tau, self.N, self.settings.fourier)}, batch_size=tau.shape)
        params = self.target_value_network_params if target else self.value_network_params
        with params.to_module(self.value_network):
            out = self.value_network(td)["q_normalised"].double().view(*tau.shape, m, n)
        mu, sd = self.scale(tau)
        return mu[..., None, None] + sd[..., None, None] * out

    def stage_value(self, tau: torch.Tensor, online_pick: bool) -> torch.Tensor:
        with torch.no_grad():
            Qt = self.matrices(tau, target=True)
            if online_pick:  # double minimax-Q: strategies from the online net, values from the target
                _, x, y = matrix_game.solve(self.matrices(tau))
                V = (x.unsqueeze(-1) * Qt * y.unsqueeze(-2)).sum((-1, -2))
            else:
                V, _, _ = matrix_game.solve(Qt)
            if self.forced is not None:
                i, j = self.forced
                V = torch.where(tau == self.N - 1, Qt[..., i, j], V)
        return V

    def targets(self, batch: TensorDict) -> torch.Tensor:
        s = self.settings
        tau_next = batch["tau_next"]
        zero = torch.zeros(1, dtype=tau_next.dtype, device=tau_next.device)
        both = self.stage_value(torch.cat([tau_next, zero]), s.variant == "double")
        eta = s.eta if s.variant == "discounted" else 1.0
        return batch["cost"] + eta * both[:-1] - both[-1]

    def forward(self, batch: TensorDict) -> TensorDict:
        m, n = self.shape
        tau = batch["tau"]
        y = self.targets(batch)
        self.scale.update(tau, y)
        mu, sd = self.scale(tau)
        y_n = ((y - mu) / sd).float()
        td = TensorDict({"features": features(tau, self.N, self.settings.fourier)}, batch_size=tau.shape)
        with self.value_network_params.to_module(self.value_network):
            pred = self.value_network(td)["q_normalised"]
        idx = (batch["a_c"] * n + batch["a_a"]).unsqueeze(-1)
        pred_a = pred.gather(-1, idx).squeeze(-1)
        loss = nn.functional.smooth_l1_loss(pred_a, y_n)
        return TensorDict({"loss": loss}, batch_size=[])


class MinimaxDQN:
    """The learner, built from the environment alone (its model-free transition sampler)."""

    def __init__(self, env, settings: DQNSettings, device="cpu"):
        self.settings = s = settings.validate()
        self.sampler = env.transition_sampler()
        self.device = torch.device(device)
        N, m, n = self.sampler.n_states, self.sampler.n_controller, self.sampler.n_attacker
        self.N, self.shape = N, (m, n)
        self.forced = _forced_from_masks(*self.sampler.masks())
        torch.manual_seed(s.seed)
        mlp = MLP(in_features=2 + 2 * s.fourier, out_features=m * n, depth=s.depth, num_cells=s.hidden,
                  activation_class=nn.SiLU, device=self.device)
        self.network = TensorDictModule(mlp, in_keys=["features"], out_keys=["q_normalised"])
        self.scale = BucketScale(N, s.buckets, s.stats_rate).to(self.device)
        self.loss = MinimaxQLoss(self.network, self.scale, self.shape, self.forced, s, N)
        self.updater = SoftUpdate(self.loss, tau=s.tau_target)
        self.optim = torch.optim.Adam(self.loss.value_network_params.values(True, True), lr=s.lr)
        self.gen = torch.Generator(device=self.device).manual_seed(s.seed)
        self.buffer_gen = torch.Generator(device=self.device).manual_seed(s.seed + 1)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(s.buffer_size, device=self.device), batch_size=s.batch_size,
                                   generator=self.buffer_gen)
        self.tau = torch.zeros(s.n_envs, dtype=torch.int64, device=self.device)
        self.env_steps = 0
        self.grad_steps = 0
        self.iteration = 0
        self.last_loss = float("nan")
        self.refresh()

    # -- policies --------------------------------------------------------------------------------
    def tables(self, target: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Stage values and equilibrium strategies at every state ``0..N-1`` (tabular pair)."""
        with torch.no_grad():
            Q = self.loss.matrices(torch.arange(self.N, device=self.device), target=target)
        return stage_solve(Q, self.forced)

    def refresh(self) -> None:
        self.V, self.x, self.y = self.tables()

    @property
    def value_estimate(self) -> float:
        """``V(0)`` of the behaviour tables: ``J~`` (RVI), or ``(2 - eta) V(0)`` for the discounted variant."""
        v = float(self.V[0])
        return (2.0 - self.settings.eta) * v if self.settings.variant == "discounted" else v

    def epsilon(self) -> float:
        s = self.settings
        return s.eps_start + min(1.0, self.env_steps / s.eps_decay_steps) * (s.eps_end - s.eps_start)

    # -- one iteration: every environment steps once, then gradient steps ------------------------
    def update(self) -> None:
        s = self.settings
        if self.iteration % s.policy_every == 0:
            self.refresh()
        eps = self.epsilon()
        tau = self.tau
        a_c, a_a = sample_actions(self.x, tau, eps, self.gen), sample_actions(self.y, tau, eps, self.gen)
        tau_next, cost, a_c, a_a = self.sampler.step(tau, a_c, a_a)
        self.buffer.extend(TensorDict({"tau": tau, "a_c": a_c, "a_a": a_a, "cost": cost, "tau_next": tau_next},
                                      batch_size=tau.shape))
        if s.reset_prob > 0:
            u = torch.rand(tau.shape, generator=self.gen, device=self.device, dtype=torch.float64)
            fresh = torch.randint(0, self.N, tau.shape, generator=self.gen, device=self.device)
            tau_next = torch.where(u < s.reset_prob, fresh, tau_next)
        self.tau = tau_next
        self.env_steps += tau.shape[0]
        self.iteration += 1
        if self.env_steps >= s.warmup_steps and len(self.buffer) >= s.batch_size:
            for _ in range(s.updates_per_iter):
                out = self.loss(self.buffer.sample())
                self.optim.zero_grad()
                out["loss"].backward()
                nn.utils.clip_grad_norm_(self.loss.value_network_params.values(True, True), s.grad_clip)
                self.optim.step()
                self.updater.step()
                self.grad_steps += 1
                self.last_loss = float(out["loss"].detach())

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "loss_module": {k: v.cpu().clone() for k, v in self.loss.state_dict().items()},
            "optimizer": self.optim.state_dict(),
            "tau": self.tau.cpu().clone(),
            "env_steps": self.env_steps,
            "grad_steps": self.grad_steps,
            "iteration": self.iteration,
            "rng": self.gen.get_state(),
            "env_rng": self.sampler.rng_state(),
            "buffer": self.buffer.state_dict(),
            "buffer_rng": self.buffer_gen.get_state(),
            "torch_rng": torch.get_rng_state(),  # the replay buffer's sampler draws from it too
            "behaviour": (self.V.cpu().clone(), self.x.cpu().clone(), self.y.cpu().clone()),
            "settings": asdict(self.settings),
            "shape": (self.N, *self.shape),
        }

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["shape"]) != (self.N, *self.shape):
            raise ConfigError(f"the minimax-DQN state was learned on a game of shape {tuple(state['shape'])}")
        # copy in place: the optimiser holds these very tensors
        own = self.loss.state_dict(keep_vars=True)
        if set(own) != set(state["loss_module"]):
            raise ConfigError("the minimax-DQN checkpoint does not match this network's architecture")
        with torch.no_grad():
            for k, v in state["loss_module"].items():
                own[k].copy_(v)
        self.optim.load_state_dict(state["optimizer"])
        self.tau = state["tau"].to(self.device)
        self.env_steps, self.grad_steps, self.iteration = int(state["env_steps"]), int(state["grad_steps"]), int(state["iteration"])
        self.gen.set_state(state["rng"])
        self.sampler.set_rng_state(state["env_rng"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])
            self.buffer_gen.set_state(state["buffer_rng"])
        if "torch_rng" in state:
            torch.set_rng_state(state["torch_rng"])
        # the behaviour tables as they were (they refresh every policy_every iterations)
        self.V, self.x, self.y = (t.to(self.device) for t in state["behaviour"])


def run(cfg, game, out_dir):
    """``solver=minimax_dqn`` for ``python -m dosrl``."""
    from .monitor import TrainingRun

    settings = DQNSettings.from_config(cfg.solver, game)
    tr = TrainingRun(cfg, game, out_dir, "minimax_dqn", lambda env, dev: MinimaxDQN(env, settings, device=dev),
                     settings.steps, eval_every=1_000_000, checkpoint_every=10_000_000)
    learner, mon = tr.learner, tr.mon
    include_buffer = bool(cfg.solver.get("checkpoint_buffer", True))

    def save():
        st = learner.state_dict()  # before any refresh: the behaviour tables resume as they were
        if not include_buffer:
            st.pop("buffer")
        _, x, y = learner.tables()  # the checkpoint's policy: the current network's stage equilibria
        tr.save(st, x.cpu().numpy(), y.cpu().numpy())

    t0 = time.perf_counter()
    g0 = learner.grad_steps
    while learner.env_steps < settings.steps:
        learner.update()
        if tr.eval_due():
            rate = mon.advance(learner.env_steps)
            _, xe, ye = learner.tables()
            m = mon.evaluate(learner.env_steps, xe.cpu().numpy(), ye.cpu().numpy(), {
                "train/loss": learner.last_loss,
                "train/value_estimate": learner.value_estimate,
                "train/epsilon": learner.epsilon(),
                "train/env_steps_per_s": rate,
                "train/grad_steps_per_s": (learner.grad_steps - g0) / max(time.perf_counter() - t0, 1e-9),
            })
            mon.bar.set_postfix(loss=f"{learner.last_loss:.3g}", value=f"{learner.value_estimate:.4g}",
                                nash_conv=f"{m['exact/nash_conv']:.3g}")
        if tr.checkpoint_due():
            save()
    train_s = time.perf_counter() - t0
    save()
    mon.close()
    _, x, y = learner.tables()
    return tr.result(x.cpu().numpy(), y.cpu().numpy(), train_s, grad_steps=learner.grad_steps,
                     grad_steps_per_s=(learner.grad_steps - g0) / max(train_s, 1e-9), variant=settings.variant)
