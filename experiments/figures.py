"""The two figures of Section 5 from ``sweep.csv`` and ``comparison.csv`` (matplotlib, Agg)."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_csv(path: Path) -> list[dict]:
    with open(path) as fh:
        return [{k: (float(v) if v not in ("", "True", "False") and k != "learned_solver" else v) for k, v in r.items()}
                for r in csv.DictReader(fh)]


def case1(rows: list[dict], path: Path) -> None:
    lam = [r["lam_a"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].semilogy(lam, [r["exact_value"] for r in rows], "k-o", label="exact $\\tilde J$")
    ax[0].semilogy(lam, [r["learned_value"] for r in rows], "C0--s", label="learned (Nash-Q), exact value of its pair")
    mc = [(r["lam_a"], r["mc_cost"], r["mc_stderr"]) for r in rows if r.get("mc_cost") not in (None, "")]
    if mc:
        ax[0].errorbar([m[0] for m in mc], [m[1] for m in mc], yerr=[3 * m[2] for m in mc], fmt="C3x", capsize=3,
                       label="Monte Carlo $T=10^6$ ($\\pm 3$ s.e.)")
    ax[0].set(xlabel="$\\lambda_a$", ylabel="$\\tilde J$", title="(a) average cost")
    ax[0].axvline(0.3056, color="grey", lw=0.8, ls=":")
    ax[0].legend(fontsize=8)
    ax[1].step(lam, [r["exact_thres_c"] for r in rows], "k-", where="mid", label="thres$_c$ exact")
    ax[1].step(lam, [r["exact_thres_a"] for r in rows], "k--", where="mid", label="thres$_a$ exact")
    ax[1].plot(lam, [r["thres_c"] for r in rows], "C0o", label="thres$_c$ learned")
    ax[1].plot(lam, [r["thres_a"] for r in rows], "C1s", mfc="none", label="thres$_a$ learned")
    ax[1].set(xlabel="$\\lambda_a$", ylabel="threshold (holding time)", title="(b) thresholds")
    ax[1].legend(fontsize=8)
    ax[2].plot(lam, [r["exact_p_transmit"] for r in rows], "k-", label="$p_c$ exact")
    ax[2].plot(lam, [r["exact_p_attack"] for r in rows], "k--", label="$p_a$ exact")
    ax[2].plot(lam, [r["p_transmit"] for r in rows], "C0o", label="$p_c$ learned")
    ax[2].plot(lam, [r["p_attack"] for r in rows], "C1s", mfc="none", label="$p_a$ learned")
    ax[2].set(xlabel="$\\lambda_a$", ylabel="probability", title="(c) transmission and attack rates")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def comparison(rows: list[dict], path: Path, thresholds=(1, 3, 6)) -> None:
    lam = [r["lam_a"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogy(lam, [r["nash_q"] for r in rows], "C0-o", lw=2, label="Nash-Q controller")
    for k, t in enumerate(thresholds):
        ax.semilogy(lam, [r[f"thres_{t}"] for r in rows], f"C{k + 1}--s", label=f"thres$_c$ = {t}")
    ax.semilogy(lam, [r["exact_value"] for r in rows], "k:", label="exact game value")
    ax.set(xlabel="$\\lambda_a$", ylabel="$\\tilde J$ against a Q-learning attacker",
           title="Nash-Q against fixed thresholds, attacker adapting by Q-learning")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
