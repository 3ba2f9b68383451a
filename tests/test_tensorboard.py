"""What a training run leaves in TensorBoard, read back from a real run's event file: the tags, the
points that wall time adds, the images and their size, the exact value's reference line and the hparams;
and the progress bar that moves between evaluations."""

import itertools
import json
import time

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2
from tensorboard.plugins.hparams import plugin_data_pb2

from dosrl.errors import ConfigError

from .test_cli import run_dosrl

GAME = ["game.N=12", "game.lam_a=0.5"]
QUICK = ["solver=nash_q", "solver.algorithm=online", "solver.batch=20000", "solver.eps_decay_steps=1500000"]


@pytest.mark.slow
def test_a_short_run_writes_points_by_wall_time_images_reference_and_hparams(tmp_path):
    # eval_every (env steps) far beyond the run, and an update of 20,000 env steps takes longer than
    # eval_every_s = 1 ms: every update is followed by a point that wall time brings
    proc = run_dosrl(tmp_path, *QUICK, *GAME, "solver.steps=2000000", "solver.eval_every=1e12",
                     "solver.eval_every_s=0.001", "solver.progress=false")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert [h["env_steps"] for h in summary["history"]] == [2_000_000]  # the steps' schedule: only the final
    acc = EventAccumulator(str(tmp_path / "run" / "tb" / "nash_q"),
                           size_guidance={"scalars": 0, "images": 0, "tensors": 0}).Reload()
    tags = acc.Tags()
    assert {"exact/nash_conv", "exact/nash_conv_relative", "exact/value", "exact/value_reference",
            "train/env_steps_per_s"} <= set(tags["scalars"])
    assert {"policy/acting_probability", "q/stage_values"} <= set(tags["images"])

    points = acc.Scalars("exact/nash_conv")
    steps = [p.step for p in points]
    # a point after the first update, the final one, and wall-time points between, spaced so that
    # evaluations take at most EVAL_SHARE of the run (docs/training.md, "Budgets")
    assert steps[0] == 20_000 and steps[-1] == 2_000_000 and len(steps) >= 3
    assert steps == sorted(set(steps)) and all(s % 20_000 == 0 for s in steps)
    # images at evaluations (the first and the final always; the others as far as drawing them
    # takes at most a tenth of the run), of the size of TensorBoard's card (about 640 x 400)
    images = acc.Images("policy/acting_probability")
    shown = [i.step for i in images]
    assert shown == sorted(set(shown)) and set(shown) <= set(steps) and {steps[0], steps[-1]} <= set(shown)
    assert [i.step for i in acc.Images("q/stage_values")] == shown
    assert 560 <= images[-1].width <= 720 and 340 <= images[-1].height <= 460
    # the final point is the summary's (whose NashConv make_summary computes apart from the monitor)
    assert points[-1].value == pytest.approx(summary["nash_conv"], rel=1e-6, abs=1e-9)  # float32
    assert acc.Scalars("exact/nash_conv_relative")[-1].value == pytest.approx(
        summary["nash_conv"] / summary["exact_value"], rel=1e-6, abs=1e-9)

    # the reference line: the exact value at every point, on one chart with exact/value
    reference = acc.Scalars("exact/value_reference")
    assert [r.step for r in reference] == [p.step for p in acc.Scalars("exact/value")]
    assert all(r.value == pytest.approx(summary["exact_value"], rel=1e-6) for r in reference)
    layout = layout_pb2.Layout.FromString(acc.Tensors("custom_scalars__config__")[0].tensor_proto.string_val[0])
    charts = [c.multiline.tag for cat in layout.category for c in cat.chart]
    assert [r"^exact/value$", r"^exact/value_reference$"] in [list(c) for c in charts]

    # hparams in the run's own event file: the solver, the keys set on the command line, and the
    # final NashConv (absolute and relative) as the metrics
    content = acc.PluginTagToContent("hparams")
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    assert {m.name.tag for m in experiment.metric_infos} == {"exact/nash_conv", "exact/nash_conv_relative",
                                                            "exact/nash_conv_percent"}
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["solver"].string_value == "nash_q"
    assert start.hparams["game.lam_a"].number_value == 0.5
    assert start.hparams["solver.eval_every_s"].number_value == 0.001
    assert start.hparams["solver.algorithm"].string_value == "online" and "solver.progress" not in start.hparams


def test_the_bar_moves_between_evaluations_and_eval_every_s_is_checked(tmp_path, monkeypatch):
    from dosrl.cli import monitor, training
    from dosrl.cli.hydra_config import build, compose

    moves = []
    advance = monitor.Monitor.advance

    def record(self, step, **postfix):
        moves.append((time.perf_counter(), step, postfix))
        advance(self, step, **postfix)

    monkeypatch.setattr(monitor.Monitor, "advance", record)
    # no evaluation during the run (neither by steps nor by time): the bar moves all the same
    cfg = compose([*QUICK, *GAME, "solver.steps=null", "solver.time_limit=3.5", "solver.eval_every=1e12",
                   "solver.eval_every_s=1e9", "solver.progress=false"])
    _, game = build(cfg)
    _, extra = training.train(cfg, game, tmp_path / "run", "nash_q")
    assert len(extra["history"]) == 1
    times, steps = [m[0] for m in moves[:-1]], [m[1] for m in moves[:-1]]  # the last: the final evaluation's
    assert len(times) >= extra["train_s"] / 2.0 - 1 and max(b - a for a, b in itertools.pairwise(times)) <= 2.0
    # a time-limited run judges its initial pair first (TensorBoard's point at step 0; docs/training.md)
    assert steps[0] == 0 and "%)" in moves[0][2]["nash_conv"] and steps == sorted(steps) and steps[1] > 0
    assert "%)" in moves[-1][2]["nash_conv"]

    for bad in (0, -1.0):
        cfg = compose([*QUICK, *GAME, f"solver.eval_every_s={bad}"])
        with pytest.raises(ConfigError, match=r"^solver\.eval_every_s = .*\(0, inf\]$"):
            training.train(cfg, game, tmp_path / "refused", "nash_q")
    assert not (tmp_path / "refused").exists()


@pytest.mark.slow  # a learner run (torchrl's import alone takes seconds)
def test_the_value_gap_and_nash_conv_percent_have_scalars_and_charts(tmp_path):
    # early Nash-Q points, far from the equilibrium: gaps well above float32's resolution
    proc = run_dosrl(tmp_path, *QUICK, *GAME, "solver.steps=80000", "solver.eval_every=20000",
                     "solver.progress=false", "threads=1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    acc = EventAccumulator(str(tmp_path / "run" / "tb" / "nash_q"),
                           size_guidance={"scalars": 0, "tensors": 0}).Reload()

    def series(tag):
        return {p.step: p.value for p in acc.Scalars(tag)}

    value, reference, nc = series("exact/value"), series("exact/value_reference"), series("exact/nash_conv")
    gap, relative = series("exact/value_gap"), series("exact/value_gap_relative")
    percent = series("exact/nash_conv_percent")
    assert set(gap) == set(relative) == set(percent) == set(value) and len(value) >= 4
    for step in value:  # float32 scalars: the gap of two values near 550 keeps about 4 digits
        assert gap[step] == pytest.approx(abs(value[step] - reference[step]), rel=1e-3, abs=1e-3)
        assert relative[step] == pytest.approx(gap[step] / abs(reference[step]), rel=1e-5)
        assert percent[step] == pytest.approx(100 * nc[step] / abs(reference[step]), rel=1e-5)
    # the final point against the summary, whose values make_summary computes apart from the monitor
    last = max(value)
    assert gap[last] == pytest.approx(abs(summary["value"] - summary["exact_value"]), rel=1e-3, abs=1e-3)
    assert summary["nash_conv_percent"] == pytest.approx(100 * summary["nash_conv"] / abs(summary["exact_value"]))
    assert summary["history"][-1]["exact/nash_conv_percent"] == pytest.approx(summary["nash_conv_percent"], rel=1e-9)
    layout = layout_pb2.Layout.FromString(acc.Tensors("custom_scalars__config__")[0].tensor_proto.string_val[0])
    charts = [list(c.multiline.tag) for cat in layout.category for c in cat.chart]
    assert [r"^exact/value_gap$"] in charts and [r"^exact/value_gap_relative$"] in charts
    assert [r"^exact/nash_conv_percent$"] in charts
    assert [r"^exact/value$", r"^exact/value_reference$"] in charts  # the existing chart stays
