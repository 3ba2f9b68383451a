"""What a person watches while a learner trains: TensorBoard scalars and labelled figures
(:mod:`.figures`, through ``add_figure``), and a progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["Monitor"]


class Monitor:
    """TensorBoard under ``out_dir/tb/<name>`` and a tqdm bar that prints once per update."""

    def __init__(self, out_dir: Path, name: str, total_steps: int, initial_steps: int = 0, progress: bool = True):
        from torchrl.record.loggers import TensorboardLogger
        from tqdm import tqdm

        self.out_dir = Path(out_dir)
        self.logger = TensorboardLogger(exp_name=name, log_dir=str(self.out_dir / "tb"))
        self.bar = tqdm(total=total_steps, initial=initial_steps, unit="step", unit_scale=True,
                        disable=not progress, dynamic_ncols=True, desc=name)
        self.last_steps = initial_steps
        self.last_t = time.perf_counter()

    def scalars(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.logger.log_scalar(k, float(v), step=step)

    def figure(self, tag: str, fig, step: int) -> None:
        self.logger.experiment.add_figure(tag, fig, global_step=step, close=True)

    def advance(self, step: int, **postfix) -> float:
        """Move the bar to ``step`` (one refresh); returns the env-steps/s since the last call."""
        now = time.perf_counter()
        rate = (step - self.last_steps) / max(now - self.last_t, 1e-9)
        if postfix:
            self.bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()},
                                 refresh=False)
        self.bar.update(step - self.last_steps)
        self.last_steps, self.last_t = step, now
        return rate

    def close(self) -> None:
        self.bar.close()
        self.logger.experiment.flush()
        self.logger.experiment.close()
