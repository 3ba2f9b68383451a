"""`python -m dosrl.evaluate` as the README runs it."""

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


def test_checkpoint_closed_loop_agrees_with_prediction(tmp_path, checkpoint):
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.env=closed_loop", "eval.T=1000000")
    assert proc.returncode == 0, proc.stderr
    out = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert EVAL_KEYS <= set(out)
    assert out["steps"] >= 10**6 and out["steps_per_s"] > 0
    assert abs(out["avg_cost"] - out["predicted_cost"]) < 3 * out["stderr"]
    assert abs(out["nash_conv"]) < 1e-8


def test_checkpoint_keeps_its_game_and_takes_overrides(tmp_path, checkpoint):
    # made at lam_a = 0.6; evaluated there by default, elsewhere when asked
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.T=100000")
    first = json.loads((tmp_path / "eval" / "eval.json").read_text())
    proc = run_eval(tmp_path, f"checkpoint={checkpoint}", "eval.T=100000", "game.lam_a=0.45")
    assert proc.returncode == 0, proc.stderr
    second = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert second["predicted_cost"] > first["predicted_cost"]
    assert second["nash_conv"] > 1.0  # the lam_a = 0.6 policy is exploitable at lam_a = 0.45


def test_threshold_pair_and_best_response(tmp_path):
    proc = run_eval(tmp_path, "policy=threshold", "policy.controller=3", "policy.attacker=5", "game.lam_a=0.6", "eval.T=200000")
    assert proc.returncode == 0, proc.stderr
    pair = json.loads((tmp_path / "eval" / "eval.json").read_text())
    proc = run_eval(tmp_path, "policy=threshold", "policy.controller=3", "game.lam_a=0.6", "eval.attacker=best_response", "eval.T=200000")
    assert proc.returncode == 0, proc.stderr
    br = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert br["predicted_cost"] >= pair["predicted_cost"]
    assert br["nash_conv"] is None


@pytest.mark.parametrize("case", ["missing", "corrupt", "other_N", "other_actions", "nothing", "bad_env"])
def test_bad_checkpoints_and_settings(tmp_path, checkpoint, case):
    args = {
        "missing": [f"checkpoint={tmp_path}/nope.pt"],
        "corrupt": [f"checkpoint={tmp_path}/bad.pt"],
        "other_N": [f"checkpoint={checkpoint}", "game.N=40"],
        "other_actions": [f"checkpoint={checkpoint}", "game=multilevel"],
        "nothing": [],
        "bad_env": [f"checkpoint={checkpoint}", "eval.env=cartpole"],
    }[case]
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    proc = run_eval(tmp_path, *args)
    assert proc.returncode == 2
    assert "dosrl: error:" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "eval").exists()
