"""What a person watches while a learner trains: TensorBoard scalars, labelled figures
(:mod:`.figures`, through ``add_figure``), the run's hyperparameters and a progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["Monitor"]


class Monitor:
    """TensorBoard under ``out_dir/tb/<name>`` and a tqdm bar that prints once per :meth:`advance`."""

    def __init__(self, out_dir: Path, name: str, total_steps: int, initial_steps: int = 0, progress: bool = True):
        from torchrl.record.loggers import TensorboardLogger
        from tqdm import tqdm

        self.out_dir = Path(out_dir)
        self.logger = TensorboardLogger(exp_name=name, log_dir=str(self.out_dir / "tb"))
        # mininterval 0, miniters 1: every advance is drawn (the caller paces them)
        self.bar = tqdm(total=total_steps, initial=initial_steps, unit="step", unit_scale=True,
                        disable=not progress, dynamic_ncols=True, desc=name, mininterval=0.0, miniters=1)
        self.bar_steps = self.rate_steps = initial_steps
        self.bar_t = self.rate_t = time.perf_counter()

    @property
    def writer(self):
        """The run's ``torch.utils.tensorboard.SummaryWriter``."""
        return self.logger.experiment

    def scalars(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.logger.log_scalar(k, float(v), step=step)

    def figure(self, tag: str, fig, step: int) -> None:
        self.writer.add_figure(tag, fig, global_step=step, close=True)

    def value_chart(self) -> None:
        """TensorBoard's Custom Scalars: ``exact/value`` and its reference line
        ``exact/value_reference`` (the exact equilibrium's value) on one chart; the gap between
        them, absolute and relative, on charts of their own (on the first, both lines sit at the
        value's scale, 550.4 and 550.4, and the gap cannot be read); NashConv in percent."""
        self.writer.add_custom_scalars({"exact": {
            "value of the learned pair, and the equilibrium's": ["Multiline", [r"^exact/value$",
                                                                              r"^exact/value_reference$"]],
            "|value - equilibrium's value|": ["Multiline", [r"^exact/value_gap$"]],
            "|value - equilibrium's value| / |equilibrium's value|": ["Multiline", [r"^exact/value_gap_relative$"]],
            "NashConv, % of the equilibrium's value": ["Multiline", [r"^exact/nash_conv_percent$"]],
        }})

    def hparams(self, hparams: dict, metrics: dict) -> None:
        """The run's hyperparameters (TensorBoard's HParams view) with ``metrics``: tags of scalars
        this run logs, whose last values the view shows. Written into the run's own event file,
        so that one run and a sweep of runs read alike."""
        from torch.utils.tensorboard.summary import hparams as hparams_summary

        for summary in hparams_summary(hparams, metrics):
            self.writer.file_writer.add_summary(summary)

    def rate(self, step: int) -> float:
        """The env steps per second since the previous call."""
        now = time.perf_counter()
        rate = (step - self.rate_steps) / max(now - self.rate_t, 1e-9)
        self.rate_steps, self.rate_t = step, now
        return rate

    def advance(self, step: int, **postfix) -> None:
        """Move the bar to ``step`` (one refresh), showing ``postfix``."""
        if postfix:
            self.bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()},
                                 refresh=False)
        self.bar.update(step - self.bar_steps)
        self.bar_steps, self.bar_t = step, time.perf_counter()

    def close(self) -> None:
        self.bar.close()
        self.writer.flush()
        self.writer.close()
