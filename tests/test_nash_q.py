"""Tabular Nash-Q: convergence, model-freeness, resume, and the adaptive Q-learning attacker."""

import json

import pytest
import torch

from dosrl.envs import SchedulingGameEnv
from dosrl.errors import ConfigError
from dosrl.evaluate import best_response, evaluate_pair, nash_conv, thresholds
from dosrl.game import make_game
from dosrl.policies import threshold_policy
from dosrl.solvers.exact import solve_stationary
from dosrl.solvers.nash_q import NashQ, NashQSettings, QLearningAttacker

from .test_cli import run_dosrl

SMALL = NashQSettings(steps=4_000_000, batch=20_000, eps_decay_steps=3_000_000, reset_prob=0.1, seed=3)


def train(env, settings):
    learner = NashQ(env, settings)
    while learner.env_steps < settings.steps:
        learner.update()
    return learner


@pytest.fixture(scope="module")
def small_game(paper_system):
    return make_game(paper_system, N=12, lam_a=0.45)


def test_converges_to_exact_equilibrium_on_small_game(small_game):
    exact = solve_stationary(small_game)
    learner = train(SchedulingGameEnv(small_game, seed=1), SMALL)
    x, y = learner.x.numpy(), learner.y.numpy()
    nc = nash_conv(small_game, x, y)["nash_conv"]
    assert nc <= 0.01 * exact.value  # tolerance: NashConv within 1% of the exact value
    assert thresholds(x) == thresholds(exact.controller)
    assert learner.value_estimate == pytest.approx(exact.value, rel=0.02)


def test_discounted_objective_learns_too(small_game):
    s = NashQSettings(**{**SMALL.__dict__, "objective": "discounted", "eta": 0.99})
    g = make_game(small_game.system, N=12, lam_a=0.45, objective="discounted", eta=0.99)
    learner = train(SchedulingGameEnv(g, seed=1), s)
    exact = solve_stationary(g)
    assert learner.value_estimate == pytest.approx(exact.value, rel=0.05)
    assert nash_conv(g, learner.x.numpy(), learner.y.numpy(), eta=0.99)["nash_conv"] <= 0.02 * exact.value


class _BlackBox:
    """An environment reduced to the model-free interface: nothing else is reachable."""

    def __init__(self, env):
        inner = env.transition_sampler()

        class Facade:
            n_states, n_controller, n_attacker = inner.n_states, inner.n_controller, inner.n_attacker
            masks = staticmethod(inner.masks)
            step = staticmethod(inner.step)
            rng_state = staticmethod(inner.rng_state)
            set_rng_state = staticmethod(inner.set_rng_state)

        self._facade = Facade()

    def transition_sampler(self):
        return self._facade


def test_learner_is_built_from_the_environment_alone(small_game):
    s = NashQSettings(**{**SMALL.__dict__, "steps": 400_000})
    a = train(SchedulingGameEnv(small_game, seed=1), s)
    b = train(_BlackBox(SchedulingGameEnv(small_game, seed=1)), s)
    assert torch.equal(a.Q, b.Q)
    # nothing the learner holds reveals the channel
    sampler = SchedulingGameEnv(small_game).transition_sampler()
    public = {k: v for k, v in vars(sampler).items() if not k.startswith("_")}
    assert all(not isinstance(v, torch.Tensor) for v in public.values())


def test_resume_equals_uninterrupted_run(small_game):
    full = NashQSettings(**{**SMALL.__dict__, "steps": 600_000})
    a = train(SchedulingGameEnv(small_game, seed=1), full)
    half = NashQSettings(**{**SMALL.__dict__, "steps": 300_000})
    b = train(SchedulingGameEnv(small_game, seed=1), half)
    state = b.state_dict()
    c = NashQ(SchedulingGameEnv(small_game, seed=99), full)  # a different env seed: restored from state
    c.load_state_dict(state)
    while c.env_steps < full.steps:
        c.update()
    assert torch.equal(a.Q, c.Q) and torch.equal(a.counts, c.counts)


def test_bad_settings_are_refused():
    for kw in (dict(omega=0.4), dict(batch=0), dict(objective="median"), dict(eps_start=1.5), dict(steps=-1)):
        with pytest.raises(ConfigError, match="solver\\."):
            NashQSettings(**kw).validate()


def test_q_learning_attacker_reaches_best_response(small_game):
    x = threshold_policy(small_game.N, 2, 3)
    br, _ = best_response(small_game, x, "attacker")
    s = NashQSettings(steps=3_000_000, batch=20_000, eps_decay_steps=2_000_000, reset_prob=0.1, seed=0)
    learner = QLearningAttacker(SchedulingGameEnv(small_game, seed=2), x, s)
    while learner.env_steps < s.steps:
        learner.update()
    learned = evaluate_pair(small_game, x, learner.policy()).value
    assert learned == pytest.approx(br, rel=0.005)
    assert learned <= br + 1e-9


def test_cli_nash_q_writes_summary_checkpoint_and_tensorboard(tmp_path):
    proc = run_dosrl(tmp_path, "solver=nash_q", "game.N=12", "game.lam_a=0.5", "solver.steps=2000000",
                     "solver.batch=20000", "solver.eps_decay_steps=1500000", "solver.eval_every=500000",
                     "solver.progress=false")
    assert proc.returncode == 0, proc.stderr
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    for key in ("env_steps", "train_s", "exact_value", "value", "nash_conv", "checkpoint"):
        assert key in summary
    assert summary["solver"] == "nash_q" and summary["env_steps"] >= 2_000_000
    assert summary["nash_conv"] <= 0.01 * summary["exact_value"]
    assert list((run / "tb" / "nash_q").glob("events.out.tfevents.*"))
    # resume from the checkpoint with a larger budget; a checkpoint of another game is refused
    proc = run_dosrl(tmp_path, "solver=nash_q", "game.N=12", "game.lam_a=0.5", "solver.steps=2500000",
                     "solver.batch=20000", "solver.eps_decay_steps=1500000", "solver.progress=false",
                     f"solver.resume={summary['checkpoint']}", run="run2")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "run2" / "summary.json").read_text())["env_steps"] == 2_500_000
    proc = run_dosrl(tmp_path, "solver=nash_q", "game.N=12", "game.lam_a=0.6", "solver.progress=false",
                     f"solver.resume={summary['checkpoint']}", run="run3")
    assert proc.returncode == 2 and "another game" in proc.stderr
