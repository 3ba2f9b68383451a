"""Figures a person reads (matplotlib, Agg): the training monitor's, and the equilibrium's levels.

* :func:`policy_figure` — ``P(transmit | tau)`` and ``P(attack | tau)`` of a pair against the
  holding time up to a bit past where it last changes, the exact equilibrium's beside a learned one
  (TensorBoard ``policy/acting_probability``, sized by :data:`CARD` for TensorBoard's card);
* :func:`stage_value_figure` — the learned ``Q(tau, i, j)`` as a heatmap with a colour bar, and
  ``val Q(tau)`` on a log axis beside the exact relative values (TensorBoard ``q/stage_values``);
* :func:`levels_figure` — for games of more than two levels: the mean transmission and jamming
  level (the power, in an SINR game) the pair plays at each holding time (``levels.png``);
* :func:`network_figure` — a two-plant network game's pair over the ``(tau_1, tau_2)`` grid:
  which sensor is polled and which link is jammed (``network.png``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["CARD", "policy_figure", "stage_value_figure", "levels_figure", "network_figure", "save_figure"]


CARD = {"figsize": (4.8, 3.0), "dpi": 133}  # 640 x 400 px: a TensorBoard card shows it readable as it is


def _zoom(*policies: np.ndarray) -> float | None:
    """The right end of the holding times worth showing: a bit past the last one at which any of
    the policies' ``P(action != 0)`` changes; None when none changes."""
    last = [int(np.flatnonzero(moves)[-1]) + 1 for p in policies
            if (moves := np.abs(np.diff(1.0 - p[:, 0])) > 1e-3).any()]
    if not last:
        return None
    return min(policies[0].shape[0] - 0.5, 1.25 * max(last) + 3.5)


def policy_figure(x: np.ndarray, y: np.ndarray, exact: tuple[np.ndarray, np.ndarray] | None = None, step: int = 0):
    """``P(action != 0 | tau)`` of both players against the holding time (learned, and exact),
    up to a bit past the last holding time at which either pair changes its play."""
    tau = np.arange(x.shape[0])
    fig, ax = plt.subplots(**CARD)
    if exact is not None:  # wide pale bands under the learned lines: both show where they agree
        ax.step(tau, 1.0 - exact[0][:, 0], where="mid", color="C0", lw=7, alpha=0.25, label="controller, exact")
        ax.step(tau, 1.0 - exact[1][:, 0], where="mid", color="C3", lw=7, alpha=0.25, label="attacker, exact")
    ax.step(tau, 1.0 - x[:, 0], where="mid", color="C0", lw=1.8, label="controller, learned")
    ax.step(tau, 1.0 - y[:, 0], where="mid", color="C3", lw=1.8, ls="--", label="attacker, learned")
    ax.set(xlabel="holding time tau", ylabel="P(transmit), P(attack)", ylim=(-0.03, 1.03),
           title=f"policies at {step:.3g} env steps")
    end = _zoom(x, y, *(exact or ()))
    if end is not None:
        ax.set_xlim(-0.5, end)
    elif x.shape[0] > 200:
        ax.set_xscale("symlog", linthresh=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def stage_value_figure(Q: np.ndarray, V: np.ndarray | None = None, step: int = 0, exact: np.ndarray | None = None):
    """The learned stage matrices ``Q(tau, i, j)``: a heatmap over holding times and joint actions
    (colour: ``sign(Q) log10(1 + |Q|)``, since costs span orders of magnitude) and ``val Q(tau)``
    on a symmetric log axis, with the exact relative values ``exact`` (defined up to a constant)
    shifted to meet it at ``tau = 0``."""
    N, m, n = Q.shape
    flat = Q.reshape(N, m * n)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(6.4, 3.2), dpi=100, gridspec_kw={"width_ratios": [1.3, 1]})
    shown = np.sign(flat) * np.log10(1.0 + np.abs(flat))
    im = a0.imshow(shown.T, aspect="auto", origin="lower", interpolation="nearest", cmap="viridis",
                   extent=(-0.5, N - 0.5, -0.5, m * n - 0.5))
    a0.set_yticks(range(m * n), [f"({i},{j})" for i in range(m) for j in range(n)], fontsize=7)
    a0.set(xlabel="holding time tau", ylabel="joint action (c, a)", title=f"Q(tau, i, j), {step:.3g} steps")
    cb = fig.colorbar(im, ax=a0)
    cb.set_label("sign(Q) log10(1 + |Q|)", fontsize=8)
    if V is not None:
        a1.plot(np.arange(N), V, color="C0", lw=2, label="learned")
        curves = [V]
        if exact is not None and exact.shape == V.shape:
            ref = exact - exact[0] + V[0]
            a1.plot(np.arange(N), ref, color="k", ls="--", lw=1.2, label="exact (meets at 0)")
            curves.append(ref)
            a1.legend(fontsize=7, loc="upper left")
        # costs grow by orders of magnitude with tau, and relative values may be 0 or negative:
        # linear below the smallest magnitude that is not round-off
        mag = np.abs(np.concatenate(curves))
        mag = mag[mag > 1e-9 * mag.max()] if mag.max() > 0 else np.ones(1)
        a1.set_yscale("symlog", linthresh=float(mag.min()))
        a1.set(xlabel="holding time tau", title="val Q(tau)")
    fig.tight_layout()
    return fig


def levels_figure(x: np.ndarray, y: np.ndarray, powers=None, stationary: np.ndarray | None = None, title: str = ""):
    """Mean level of each player against the holding time: ``sum_i level_i x[tau, i]`` where
    ``level`` is the action's power (``powers = (tx_power, jam_power)``) or its index."""
    N = x.shape[0]
    lc = np.asarray(powers[0]) if powers is not None else np.arange(x.shape[1])
    la = np.asarray(powers[1]) if powers is not None else np.arange(y.shape[1])
    tau = np.arange(N)
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=100)
    ax.step(tau, x @ lc, where="mid", color="C0", lw=2, label="sensor: mean transmission " +
            ("power" if powers is not None else "level"))
    ax.step(tau, y @ la, where="mid", color="C3", lw=2, label="jammer: mean jamming " +
            ("power" if powers is not None else "level"))
    ax.set(xlabel="holding time tau (steps since the last packet)",
           ylabel="power" if powers is not None else "level (action index)", title=title)
    if stationary is not None:
        deep = np.flatnonzero(np.cumsum(stationary) > 1.0 - 1e-4)
        ax.set_xlim(-0.5, min(N - 0.5, (deep[0] if deep.size else N) + 5.5))
        ax2 = ax.twinx()
        ax2.bar(tau, stationary, color="grey", alpha=0.25, width=0.8, label="P(tau), stationary")
        ax2.set_ylabel("stationary probability of tau", color="grey")
        ax2.set_ylim(0, max(float(stationary.max()) * 3.0, 1e-12))
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    return fig


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG atomically (a temporary name, then renamed) and close it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def network_figure(x: np.ndarray, y: np.ndarray, transmits: np.ndarray, jams: np.ndarray, N: int,
                   stationary: np.ndarray | None = None, title: str = ""):
    """``P(sensor k polled | tau_1, tau_2)`` and ``P(link k jammed | tau_1, tau_2)`` of a K = 2 pair,
    one panel each (rows: tau_1, columns: tau_2; states in row-major order); the stationary
    law's 99.9% region outlined where given."""
    poll = (x @ transmits).reshape(N, N, 2)
    jam = (y @ jams).reshape(N, N, 2)
    fig, axes = plt.subplots(2, 2, figsize=(8.4, 7.2), dpi=80, sharex=True, sharey=True)
    panels = [(poll[..., 0], "P(sensor 1 polled)"), (poll[..., 1], "P(sensor 2 polled)"),
              (jam[..., 0], "P(link 1 jammed)"), (jam[..., 1], "P(link 2 jammed)")]
    for ax, (img, name) in zip(axes.flat, panels):
        im = ax.imshow(img, origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", interpolation="nearest")
        if stationary is not None:
            mu = stationary.reshape(N, N)
            order = np.sort(mu.ravel())[::-1]
            level = order[min(np.searchsorted(np.cumsum(order), 0.999), order.size - 1)]
            ax.contour(mu >= level, levels=[0.5], colors="w", linewidths=0.8)
        ax.set_title(name, fontsize=10)
    for ax in axes[1]:
        ax.set_xlabel("tau_2 (holding time of plant 2)")
    for ax in axes[:, 0]:
        ax.set_ylabel("tau_1 (holding time of plant 1)")
    fig.colorbar(im, ax=axes, shrink=0.8, label="probability")
    fig.suptitle(title + ("  (white: 99.9% of the stationary mass)" if stationary is not None else ""), fontsize=10)
    return fig

