"""`python -m dosrl.evaluate` as docs/evaluation.md runs it."""

import json
import subprocess
import sys

import pytest

from .test_cli import run_dosrl


def run_eval(tmp_path, *args):
    return subprocess.run(
        [sys.executable, "-m", "dosrl.evaluate", *args, f"hydra.run.dir={tmp_path}/eval"],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("solve")
    proc = run_dosrl(tmp, "game.lam_a=0.6")
    assert proc.returncode == 0, proc.stderr
    return json.loads((tmp / "run" / "summary.json").read_text())["checkpoint"]


EVAL_KEYS = {"avg_cost", "stderr", "p_transmit", "p_attack", "predicted_cost", "nash_conv", "steps", "steps_per_s"}


@pytest.mark.slow
def test_checkpoint_closed_loop_agrees_with_prediction(tmp_path, checkpoint):
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.env=closed_loop", "eval.T=1000000")
    assert proc.returncode == 0, proc.stderr
    out = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert EVAL_KEYS <= set(out)
    assert out["steps"] >= 10**6 and out["steps_per_s"] > 0
    assert abs(out["avg_cost"] - out["predicted_cost"]) < 3 * out["stderr"]
    assert abs(out["nash_conv"]) < 1e-8


@pytest.mark.slow
def test_checkpoint_keeps_its_game_and_takes_overrides(tmp_path, checkpoint):
    # made at lam_a = 0.6; evaluated there by default, elsewhere when asked
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.T=100000")
    first = json.loads((tmp_path / "eval" / "eval.json").read_text())
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.T=100000", "game.lam_a=0.45")
    assert proc.returncode == 0, proc.stderr
    second = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert second["predicted_cost"] > first["predicted_cost"]
    assert second["nash_conv"] > 1.0  # the lam_a = 0.6 policy is exploitable at lam_a = 0.45


@pytest.mark.slow
def test_threshold_pair_and_best_response(tmp_path):
    proc = run_eval(tmp_path, "policy=threshold", "policy.controller=3", "policy.attacker=5", "game.lam_a=0.6",
                    "eval.T=200000")
    assert proc.returncode == 0, proc.stderr
    pair = json.loads((tmp_path / "eval" / "eval.json").read_text())
    proc = run_eval(tmp_path, "policy=threshold", "policy.controller=3", "game.lam_a=0.6",
                    "eval.attacker=best_response", "eval.T=200000")
    assert proc.returncode == 0, proc.stderr
    br = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert pair["method"] == br["method"] == "fused"
    assert br["predicted_cost"] >= pair["predicted_cost"]
    assert br["nash_conv"] is None


class Foreign:
    """Unpickling this needs code: a data-only loader must refuse it."""


def _bad_files(tmp_path, checkpoint):
    import torch

    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    raw = open(checkpoint, "rb").read()
    (tmp_path / "truncated.pt").write_bytes(raw[: len(raw) // 2])
    torch.save({"format": "dosrl-policy", "version": 2, "payload": Foreign()}, tmp_path / "foreign.pt")
    data = torch.load(checkpoint, weights_only=True)
    torch.save({**data, "version": 1}, tmp_path / "old.pt")
    tampered = {**data, "config": {**data["config"], "game": {**data["config"]["game"], "c_s": 1000.0}}}
    torch.save(tampered, tmp_path / "tampered.pt")


@pytest.mark.parametrize("case, words", [
    ("missing", "does not exist"), ("foreign", "corrupt or not a dosrl checkpoint"),
    ("tampered", "another game: cost_controller (set by game.c_s"),
    ("other_N", "game.N = 50 in the checkpoint, 40 here"),
    ("nothing", "nothing to evaluate"), ("bad_env", "eval.env"), ("bad_tilt", "eval.tilt = 1.5 is outside"),
])
@pytest.mark.slow
def test_bad_checkpoints_and_settings(tmp_path, checkpoint, case, words):
    _bad_files(tmp_path, checkpoint)
    args = {
        "missing": [f"checkpoint={tmp_path}/nope.pt"],
        "foreign": [f"checkpoint={tmp_path}/foreign.pt"],
        "tampered": [f"checkpoint={tmp_path}/tampered.pt"],
        "other_N": [f"checkpoint={checkpoint}", "game.N=40"],
        "nothing": [],
        "bad_env": [f"checkpoint={checkpoint}", "eval.env=cartpole"],
        "bad_tilt": [f"checkpoint={checkpoint}", "eval.method=importance", "eval.tilt=1.5"],
    }[case]
    proc = run_eval(tmp_path, *args)
    assert proc.returncode == 2
    assert "dosrl: error:" in proc.stderr and words in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("case, words", [
    ("bad", "corrupt or not a dosrl checkpoint"), ("truncated", "corrupt or not a dosrl checkpoint"),
    ("foreign", "corrupt or not a dosrl checkpoint"), ("old", "format version 1"),
    ("tampered", "another game: cost_controller (set by game.c_s"), ("multilevel", "n_controller"),
])
@pytest.mark.slow
def test_checkpoints_are_data_of_one_game(tmp_path, checkpoint, case, words):
    from dosrl.checkpoint import CheckpointError, load_checkpoint
    from dosrl.cli.evaluate import model_of_checkpoint
    from dosrl.cli.hydra_config import compose

    _bad_files(tmp_path, checkpoint)
    path = checkpoint if case == "multilevel" else tmp_path / f"{case}.pt"
    with pytest.raises(CheckpointError, match=words.replace("(", r"\(").replace(")", r"\)")):
        data = load_checkpoint(path)
        if case == "multilevel":  # the game a command line moves it to must fit its policies
            from dosrl.checkpoint import check_signature
            from dosrl.cli.hydra_config import build

            check_signature(data, build(compose(["game=multilevel"]))[1], f"checkpoint {path}")
        model_of_checkpoint(data, compose([], config_name="evaluate"), str(path))
    # the untouched checkpoint rebuilds its own game, fingerprint and all
    _, game = model_of_checkpoint(load_checkpoint(checkpoint), compose([], config_name="evaluate"), checkpoint)
    assert game.success[-1, -1] == 0.6


@pytest.mark.slow
def test_the_method_that_ran_is_recorded(paper_system):
    import warnings

    from dosrl.game import make_game
    from dosrl.montecarlo import monte_carlo
    from dosrl.policies import threshold_policy
    from dosrl.system import make_system

    x, y = threshold_policy(50, 2, 3), threshold_policy(50, 2, 5)
    game = make_game(paper_system, N=50, lam_a=0.6)
    assert monte_carlo(game, x, y, T=20_000, batch=1000).method == "fused"
    # the fused closed loop has steady gains: a transient filter (system.P0) runs the kernels, and says so
    s = paper_system
    transient = make_game(make_system(s.A, s.B, s.C, s.Q, s.R, s.W, s.U, P0=[[10, 0], [0, 10]]), N=50, lam_a=0.6)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = monte_carlo(transient, x, y, env="closed_loop", T=20_000, batch=1000)
    assert res.method == "kernel" and any("eval.method=kernel" in str(w.message) for w in caught)


@pytest.mark.slow
def test_threads_apply_to_a_checkpoint(tmp_path, checkpoint):
    # a checkpoint's game is rebuilt from its stored config, not by build(): threads= must still hold
    code = ("import sys, torch; torch.set_num_threads(2); from dosrl.cli.evaluate import main; "
            f"sys.argv = ['dosrl.evaluate', 'checkpoint={checkpoint}', 'threads=1', 'eval.T=10000', "
            f"'hydra.run.dir={tmp_path}/eval']; main(); print('threads', torch.get_num_threads())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "threads 1" in proc.stdout
