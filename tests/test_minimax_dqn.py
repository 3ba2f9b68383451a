"""Minimax-DQN: short training on a small game, the target computation, checkpoints, settings."""

import json

import pytest
import torch

from dosrl.envs import SchedulingGameEnv
from dosrl.errors import ConfigError
from dosrl.evaluate import nash_conv
from dosrl.game import make_game
from dosrl.solvers.minimax_dqn import DQNSettings, MinimaxDQN

from .test_cli import run_dosrl

SMALL = dict(steps=1_000_000, eps_decay_steps=700_000, n_envs=1024, batch_size=2048, buffer_size=200_000, seed=0)


@pytest.fixture(scope="module")
def easy_game(paper_system):
    return make_game(paper_system, N=12, lam_a=0.6)


def train(env, settings):
    learner = MinimaxDQN(env, settings)
    while learner.env_steps < settings.steps:
        learner.update()
    return learner


def test_short_training_reaches_the_equilibrium_of_an_easy_game(easy_game):
    learner = train(SchedulingGameEnv(easy_game, seed=1), DQNSettings(**SMALL))
    _, x, y = learner.tables()
    nc = nash_conv(easy_game, x.numpy(), y.numpy())["nash_conv"]
    assert nc <= 0.01 * 486.96  # stated: NashConv within 1% of the exact value (486.96)


def test_stage_matrix_and_targets_on_a_hand_made_batch(easy_game):
    learner = MinimaxDQN(SchedulingGameEnv(easy_game), DQNSettings(**SMALL))
    loss = learner.loss
    bias = torch.tensor([3.0, 1.0, 2.0, 5.0])  # the matrix [[3, 1], [2, 5]]: mixed, value 13/5
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.zero_()
        for p in loss.target_value_network_params.values(True, True):
            p.zero_()
        last_bias = [k for k in loss.target_value_network_params.keys(True, True) if k[-1] == "bias"][-1]
        loss.target_value_network_params.set(last_bias, bias.clone())
    B = loss.scale.B
    loss.scale.mean.copy_(torch.arange(B, dtype=torch.float64) * 10.0)  # mu = 10 * bucket position
    loss.scale.sq.copy_(loss.scale.mean**2 + 1.0)  # sigma = 1
    loss.scale.seen.fill_(1.0)
    tau_next = torch.tensor([1, 5, 11, 0])
    mu = lambda t: float(loss.scale(torch.tensor([t]))[0][0])  # noqa: E731
    Q = loss.matrices(torch.tensor([5]), target=True)[0]
    torch.testing.assert_close(Q, mu(5) + bias.double().view(2, 2))
    batch = {"tau_next": tau_next, "cost": torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)}
    from tensordict import TensorDict

    y = loss.targets(TensorDict(batch, batch_size=[4]))
    value = 13.0 / 5.0  # the mixed value of [[3, 1], [2, 5]] with rows minimising
    forced = 5.0  # at N-1 both are forced to (1, 1)
    V = lambda t: mu(t) + (forced if t == easy_game.N - 1 else value)  # noqa: E731
    expected = [c + V(t) - V(0) for c, t in zip([1.0, 2.0, 3.0, 4.0], tau_next.tolist())]
    torch.testing.assert_close(y, torch.tensor(expected, dtype=torch.float64))


def test_checkpoint_round_trip_and_resume(easy_game):
    s_full = DQNSettings(**{**SMALL, "steps": 300_000, "warmup_steps": 50_000})
    a = train(SchedulingGameEnv(easy_game, seed=1), s_full)
    s_half = DQNSettings(**{**SMALL, "steps": 150_000, "warmup_steps": 50_000})
    b = train(SchedulingGameEnv(easy_game, seed=1), s_half)
    c = MinimaxDQN(SchedulingGameEnv(easy_game, seed=5), s_full)
    c.load_state_dict(b.state_dict())
    while c.env_steps < s_full.steps:
        c.update()
    for (k, va), vc in zip(a.loss.state_dict().items(), c.loss.state_dict().values()):
        torch.testing.assert_close(va, vc, msg=k)


@pytest.mark.parametrize("kw, field", [
    (dict(lr=0.0), "solver.lr"), (dict(lr=-1e-3), "solver.lr"),
    (dict(batch_size=10_000, buffer_size=5_000), "solver.batch_size"),
    (dict(variant="triple"), "solver.variant"), (dict(n_envs=0), "solver.n_envs"),
])
def test_bad_settings_are_refused(kw, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        DQNSettings(**kw).validate()


def test_cli_minimax_dqn_runs_and_evaluates(tmp_path):
    proc = run_dosrl(tmp_path, "solver=minimax_dqn", "game.N=12", "game.lam_a=0.6", "solver.steps=300000",
                     "solver.n_envs=1024", "solver.batch_size=2048", "solver.buffer_size=100000",
                     "solver.eval_every=150000", "solver.progress=false")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    for key in ("env_steps", "grad_steps", "train_s", "exact_value", "nash_conv", "grad_steps_per_s"):
        assert key in summary
    assert len(summary["policy"]["controller"]) == 12
    assert list((tmp_path / "run" / "tb" / "minimax_dqn").glob("events.out.tfevents.*"))
    proc = run_dosrl(tmp_path, "solver=minimax_dqn", "solver.lr=-1", run="bad")
    assert proc.returncode == 2 and "solver.lr" in proc.stderr and "Traceback" not in proc.stderr
    from .test_evaluate_cli import run_eval

    proc = run_eval(tmp_path, f"checkpoint={summary['checkpoint']}", "eval.T=100000")
    assert proc.returncode == 0, proc.stderr[-2000:]
