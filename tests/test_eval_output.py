"""Where `python -m dosrl.evaluate` writes eval.json (run directory, beside the checkpoint,
`eval.out`), the refusal of a bad `eval.out`, the verdict, and NashConv as a percentage."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from .test_cli import run_dosrl

NASH_LINE = re.compile(r"NashConv\s+(\S+)\s+\((\S+)% of [^)]*?(\S+)\)")


def run_eval(cwd, run, *args):
    return subprocess.run([sys.executable, "-m", "dosrl.evaluate", *args, f"hydra.run.dir={cwd}/{run}"],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def nash_percent(stdout: str) -> tuple[float, float, float]:
    """(NashConv, its printed percentage, the value it is a percentage of) from a report."""
    (line,) = [ln for ln in stdout.splitlines() if "NashConv" in ln]
    m = NASH_LINE.search(line)
    assert m, line
    return float(m.group(1)), float(m.group(2)), float(m.group(3))


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("solve20")
    proc = run_dosrl(tmp, "game.N=20")
    assert proc.returncode == 0, proc.stderr
    return tmp, proc.stdout, json.loads((tmp / "run" / "summary.json").read_text())


def beside(summary) -> dict | None:
    """The eval.json beside the checkpoint, or None."""
    from pathlib import Path

    path = Path(summary["checkpoint"]).with_name("eval.json")
    return json.loads(path.read_text()) if path.is_file() else None


@pytest.mark.slow
def test_solve_report_prints_nash_conv_as_a_percentage(solved):
    _, stdout, summary = solved
    nc, pct, ref = nash_percent(stdout)
    assert nc == pytest.approx(summary["nash_conv"], rel=1e-2, abs=1e-300)
    assert ref == pytest.approx(summary["value"], rel=1e-5)
    assert pct == pytest.approx(100 * summary["nash_conv"] / abs(summary["value"]), rel=1e-2, abs=1e-300)
    # summary.json holds the percentage the console prints (an exact solve: of its own value)
    assert summary["nash_conv_percent"] == pytest.approx(100 * summary["nash_conv"] / abs(summary["value"]),
                                                         rel=1e-12, abs=1e-300)
    assert summary["nash_conv_percent"] == pytest.approx(pct, rel=1e-2, abs=1e-300)


@pytest.mark.slow
def test_eval_json_beside_the_checkpoint_with_the_verdict(solved):
    tmp, _, summary = solved
    before = beside(summary)
    proc = run_eval(tmp, "ev1", f"checkpoint={summary['checkpoint']}", "eval.T=100000", "eval.method=fused")
    assert proc.returncode == 0, proc.stderr
    here = json.loads((tmp / "ev1" / "eval.json").read_text())
    assert before is None and beside(summary) == here
    assert str(Path(summary["checkpoint"]).with_name("eval.json")) in proc.stdout
    # the verdict, derived here from the estimate, its standard error and the prediction
    z = (here["avg_cost"] - here["predicted_cost"]) / here["stderr"]
    assert here["verdict_z"] == pytest.approx(z)
    assert here["verdict"] == ("agrees" if abs(z) <= 3 else "disagrees")
    assert here["verdict_stderr"] == "batch_means" and here["verdict_reference"] == "predicted_cost"
    assert here["stderr_ratio"] is None  # no predicted standard error without importance sampling
    for key in ("avg_cost", "stderr", "z_score", "nash_conv", "method", "exact_value"):  # the old keys stay
        assert key in here
    (line,) = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith("verdict:")]
    assert ("agrees with the exact prediction" if here["verdict"] == "agrees" else "DISAGREES") in line
    assert f"z = {z:+.2f}" in line and "batch means over 10,000 environments" in line
    # the same evaluation again gives the same file; another one replaces it
    assert run_eval(tmp, "ev2", f"checkpoint={summary['checkpoint']}", "eval.T=100000",
                    "eval.method=fused").returncode == 0
    again = json.loads((tmp / "ev2" / "eval.json").read_text())
    assert beside(summary) == again and again["avg_cost"] == here["avg_cost"]  # same seed
    proc = run_eval(tmp, "ev3", f"checkpoint={summary['checkpoint']}", "eval.T=50000", "eval.method=importance")
    assert proc.returncode == 0, proc.stderr
    imp = json.loads((tmp / "ev3" / "eval.json").read_text())
    assert beside(summary) == imp
    assert imp["method"] == "importance" and imp["verdict_stderr"] == "delta_method"
    assert imp["stderr_ratio"] == pytest.approx(imp["stderr"] / imp["predicted_stderr"])
    assert "s.e. by the delta method" in proc.stdout
    apart = not 0.5 <= imp["stderr_ratio"] <= 2.0
    assert ("note: the measured s.e." in proc.stdout) == apart


@pytest.mark.slow
def test_eval_out_and_nash_conv_percentage(solved):
    tmp, _, summary = solved
    before = beside(summary)
    target = tmp / "results" / "deep" / "pair.json"
    proc = run_eval(tmp, "ev4", "policy=threshold", "policy.controller=3", "policy.attacker=5", "game.N=20",
                    "eval.T=50000", "eval.out=results/deep/pair.json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(target.read_text())
    assert out == json.loads((tmp / "ev4" / "eval.json").read_text())
    assert beside(summary) == before
    nc, pct, ref = nash_percent(proc.stdout)
    assert out["nash_conv"] > 1.0  # thresholds (3, 5) are not the equilibrium (4, 5)
    assert nc == pytest.approx(out["nash_conv"], rel=1e-2)
    assert ref == pytest.approx(out["exact_value"], rel=1e-5)
    assert pct == pytest.approx(100 * out["nash_conv"] / abs(out["exact_value"]), rel=1e-2)
    # eval.json holds that percentage too, beside the absolute nash_conv
    assert out["nash_conv_percent"] == pytest.approx(100 * out["nash_conv"] / abs(out["exact_value"]), rel=1e-12)
    assert out["nash_conv_percent"] == pytest.approx(pct, rel=1e-2) and out["nash_conv_percent"] > 0.01
    # a checkpoint with eval.out: there, and not beside the checkpoint
    proc = run_eval(tmp, "ev5", f"checkpoint={summary['checkpoint']}", "eval.T=20000", "eval.batch=1000",
                    f"eval.out={tmp}/abs.json")
    assert proc.returncode == 0, proc.stderr
    assert (tmp / "abs.json").is_file() and beside(summary) == before


@pytest.mark.slow
def test_bad_eval_out_is_refused(solved):
    tmp, _, summary = solved
    (tmp / "afile").write_text("x")
    listing = sorted(p.name for p in tmp.iterdir())
    before = beside(summary)
    proc = run_eval(tmp, "bad", f"checkpoint={summary['checkpoint']}", "eval.T=20000", "eval.out=afile/eval.json")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "eval.out = 'afile/eval.json'" in lines[0] and "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp.iterdir()) == listing  # no run directory, no eval.out
    assert (tmp / "afile").read_text() == "x" and beside(summary) == before


@pytest.mark.parametrize("value, words", [
    ("afile/a/b/eval.json", "which is a file"), ("adir", "is a directory"), ("newdir/", "is a directory"),
])
def test_eval_out_that_is_no_file_path_is_refused(tmp_path, monkeypatch, value, words):
    from dosrl.cli.evaluate import eval_out
    from dosrl.cli.hydra_config import compose
    from dosrl.errors import ConfigError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    with pytest.raises(ConfigError, match=words) as err:
        eval_out(compose([f"eval.out={value}"], config_name="evaluate"))
    assert f"eval.out = '{value}'" in str(err.value) and "\n" not in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"] and not any((tmp_path / "adir").iterdir())
    assert eval_out(compose(["eval.out=adir/x/eval.json"], config_name="evaluate")) == tmp_path / "adir/x/eval.json"
    assert eval_out(compose([], config_name="evaluate")) is None


def test_learner_report_reads_nash_conv_against_the_exact_value():
    from dosrl.cli.report import value_lines

    s = {"solver": "nash_q", "value": 110.0, "exact_value": 100.0, "learned_estimate": 108.0, "nash_conv": 2.5,
         "closed_loop_cost": 115.0, "lqg_constant": 5.0}
    assert value_lines(s, "tr(SQ)")[-1].split(None, 1)[1] == "2.5  (2.5% of the exact J~ 100)"
    alone = {**s, "exact_value": None}  # no exact reference: this pair's own value
    assert value_lines(alone, "tr(SQ)")[-1].split(None, 1)[1] == "2.5  (2.27% of this pair's J~ 110)"


@pytest.mark.slow
def test_closed_loop_verdict_reads_the_untruncated_prediction(solved):
    tmp, _, summary = solved
    proc = run_eval(tmp, "ev6", f"checkpoint={summary['checkpoint']}", "eval.env=closed_loop", "eval.T=20000",
                    "eval.batch=1000", "eval.method=fused")
    assert proc.returncode == 0, proc.stderr
    out = json.loads((tmp / "ev6" / "eval.json").read_text())
    z = (out["avg_cost"] - out["predicted_cost_untruncated"]) / out["stderr"]
    assert out["verdict_reference"] == "predicted_cost_untruncated" and out["verdict_z"] == pytest.approx(z)
    assert out["verdict"] == ("agrees" if abs(z) <= 3 else "disagrees")
    (line,) = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith("verdict:")]
    assert "uncapped holding times" in line and f"z = {z:+.2f}" in line and "1,000 environments" in line


def test_verdict_rules():
    from dosrl.cli.report import verdict, verdict_lines

    base = {"env": "scheduling", "batch": 100, "avg_cost": 10.0, "predicted_cost": 9.0, "method": "fused",
            "stderr": 0.5, "z_score": 2.0}
    assert verdict(base)["verdict"] == "agrees"
    assert verdict({**base, "z_score": -3.5})["verdict"] == "disagrees"
    assert verdict({**base, "z_score": None, "stderr": math.nan})["verdict"] is None
    assert "verdict: none" in verdict_lines({**base, "z_score": None, "stderr": math.nan})[0]
    imp = {**base, "method": "importance", "predicted_stderr": 0.1}  # measured 5x the predicted
    v = verdict(imp)
    assert v["verdict_stderr"] == "delta_method" and v["stderr_ratio"] == pytest.approx(5.0)
    lines = verdict_lines(imp)
    assert len(lines) == 2 and "5x" in lines[1] and "z = +10.00" in lines[1]  # 2.0 * 0.5 / 0.1
    assert len(verdict_lines({**imp, "predicted_stderr": 0.3})) == 1  # within 2x: no note
    assert len(verdict_lines({**imp, "predicted_stderr": 1.2})) == 2  # measured under half the predicted


@pytest.mark.slow
def test_unwritable_checkpoint_folder_warns_once_and_keeps_the_run_copy(solved, tmp_path, monkeypatch, capsys):
    import warnings
    from pathlib import Path

    import dosrl.cli.evaluate as ev
    from dosrl.cli.hydra_config import compose

    tmp, _, summary = solved
    ckpt_dir = Path(summary["checkpoint"]).parent
    real = ev.write_outputs

    def refuse_beside(out_dir, data, name="summary.json"):
        if Path(out_dir) == ckpt_dir:
            raise PermissionError(13, "Permission denied")
        return real(out_dir, data, name)

    monkeypatch.setattr(ev, "write_outputs", refuse_beside)
    monkeypatch.chdir(tmp_path)  # outside Hydra the run directory is the working directory
    cfg = compose([f"checkpoint={summary['checkpoint']}"], config_name="evaluate")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lines = ev.write_eval(cfg, {"avg_cost": 1.0})
    assert len(caught) == 1 and "beside the checkpoint" in str(caught[0].message)
    assert "\n" not in str(caught[0].message) and str(tmp_path / "eval.json") in str(caught[0].message)
    assert json.loads((tmp_path / "eval.json").read_text()) == {"avg_cost": 1.0}
    assert lines == [f"  eval: {tmp_path / 'eval.json'}"]
