"""What a person watches while a learner trains: TensorBoard scalars and labelled figures, and a
progress bar.

Figures (``add_figure``, matplotlib): ``policy/acting_probability`` plots ``P(transmit | tau)`` and
``P(attack | tau)`` of the learned pair against the holding time, with the exact equilibrium's
beside them when the exact reference is on; ``q/stage_values`` shows the learned stage values
``val Q(tau)`` and, as a heatmap with a colour bar, ``Q(tau, i, j)`` over holding times and
joint actions.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["Monitor", "policy_figure", "stage_value_figure"]


def policy_figure(x: np.ndarray, y: np.ndarray, exact: tuple[np.ndarray, np.ndarray] | None = None, step: int = 0):
    """``P(action != 0 | tau)`` of both players against the holding time (learned, and exact)."""
    tau = np.arange(x.shape[0])
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=80)
    ax.step(tau, 1.0 - x[:, 0], where="mid", color="C0", lw=2, label="controller, learned")
    ax.step(tau, 1.0 - y[:, 0], where="mid", color="C3", lw=2, label="attacker, learned")
    if exact is not None:
        ax.step(tau, 1.0 - exact[0][:, 0], where="mid", color="C0", ls="--", lw=1, label="controller, exact")
        ax.step(tau, 1.0 - exact[1][:, 0], where="mid", color="C3", ls="--", lw=1, label="attacker, exact")
    ax.set(xlabel="holding time tau", ylabel="P(transmit | tau), P(attack | tau)", ylim=(-0.03, 1.03),
           title=f"policies at {step:.3g} env steps")
    if x.shape[0] > 200:
        ax.set_xscale("symlog", linthresh=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def stage_value_figure(Q: np.ndarray, V: np.ndarray | None = None, step: int = 0):
    """The learned stage matrices ``Q(tau, i, j)``: a heatmap over holding times and joint actions
    (colour: ``sign(Q) log10(1 + |Q|)``, since costs span orders of magnitude) and ``val Q(tau)``."""
    N, m, n = Q.shape
    flat = Q.reshape(N, m * n)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9.6, 3.6), dpi=80, gridspec_kw={"width_ratios": [1.4, 1]})
    shown = np.sign(flat) * np.log10(1.0 + np.abs(flat))
    im = a0.imshow(shown.T, aspect="auto", origin="lower", interpolation="nearest", cmap="viridis",
                   extent=(-0.5, N - 0.5, -0.5, m * n - 0.5))
    a0.set_yticks(range(m * n), [f"({i},{j})" for i in range(m) for j in range(n)], fontsize=7)
    a0.set(xlabel="holding time tau", ylabel="joint action (controller, attacker)", title="Q(tau, i, j)")
    cb = fig.colorbar(im, ax=a0)
    cb.set_label("sign(Q) log10(1 + |Q|)")
    if V is not None:
        a1.plot(np.arange(N), V, color="k")
        a1.set(xlabel="holding time tau", ylabel="val Q(tau)", title=f"stage values at {step:.3g} steps")
        if np.all(V > 0) and V.max() > 100 * V.min():
            a1.set_yscale("log")
    fig.tight_layout()
    return fig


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
