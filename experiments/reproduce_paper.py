"""Reproduce Section 5 of the paper in one command.

    python experiments/reproduce_paper.py [--out results/paper] [--launcher joblib|submitit_local]

1. the Hydra multirun ``+experiment=paper_sweep``: lam_a = 0.30..0.90, each solved exactly and
   by Nash-Q, each checkpoint scored by Monte Carlo with T = 1e6 (jobs in ``OUT/multirun``,
   TensorBoard logs in each Nash-Q job's ``tb/``);
2. ``sweep.csv`` (one row per lam_a) and TensorBoard hparams (``OUT/tb_hparams``);
3. ``comparison.csv``: the Nash-Q controller and thres_c = 1, 3, 6 against a Q-learning attacker;
4. ``case1.png``, ``comparison.png`` and ``table.md``.

Rerunning skips the finished sweep jobs (``skip_existing``) and rewrites the tables and figures.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import aggregate  # noqa: E402
import comparison  # noqa: E402
import figures  # noqa: E402


def table_md(rows: list[dict]) -> str:
    lines = ["| lam_a | exact J~ | learned J~ | NashConv | thres_c | thres_a | p_transmit | p_attack "
             "| MC cost (T=1e6) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mc = f"{r['mc_cost']:.2f} ± {r['mc_stderr']:.2f}" if r.get("mc_cost") is not None else "-"
        flag = " (violates (20))" if not r["bounded"] else ""
        lines.append(
            f"| {r['lam_a']:.2f}{flag} | {r['exact_value']:.2f} | {r['learned_value']:.2f} | {r['nash_conv']:.3g} | "
            f"{r['thres_c']} ({r['exact_thres_c']}) | {r['thres_a']} ({r['exact_thres_a']}) | "
            f"{r['p_transmit']:.3f} | {r['p_attack']:.3f} | {mc} |")
    return "\n".join(lines) + "\n\n(thresholds: learned (exact))\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Reproduce Section 5 of Lu & Quevedo")
    ap.add_argument("--out", type=Path, default=Path("results/paper"))
    ap.add_argument("--launcher", default="joblib", help="Hydra launcher: joblib (default), submitit_local, slurm")
    ap.add_argument("--jobs", type=int, default=2, help="parallel jobs for the joblib launcher")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for the sweep, e.g. ++solver.steps=100000000")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "dosrl", "+experiment=paper_sweep", f"hydra.sweep.dir={out / 'multirun'}",
           f"hydra/launcher={args.launcher}", *args.overrides]
    if args.launcher == "joblib":
        cmd.append(f"hydra.launcher.n_jobs={args.jobs}")
    print("reproduce: " + " ".join(cmd), flush=True)
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL)
    if proc.returncode != 0:
        print(f"reproduce: error: some sweep jobs failed (exit status {proc.returncode}; their messages are above): "
              "nothing is aggregated. Rerun to retry them: finished jobs are skipped", file=sys.stderr)
        return 2
    try:
        jobs, _ = aggregate.collect(out / "multirun")
        rows = aggregate.sweep_table(jobs)
    except aggregate.IncompleteSweep as exc:
        print(f"reproduce: error: {exc}", file=sys.stderr)
        return 2
    aggregate.write_csv(out / "sweep.csv", rows, aggregate.SWEEP_COLUMNS)
    aggregate.write_hparams(out / "tb_hparams", rows)
    print(f"reproduce: sweep of {len(rows)} points done at {time.perf_counter() - t0:.0f} s", flush=True)
    model = [o for o in args.overrides if o.split("=", 1)[0].split(".")[0] in ("system", "game")]
    comp = comparison.comparison_rows(rows, overrides=model)
    aggregate.write_csv(out / "comparison.csv", comp, comparison.COMPARISON_COLUMNS)
    figures.case1(figures.read_csv(out / "sweep.csv"), out / "case1.png")
    figures.comparison(figures.read_csv(out / "comparison.csv"), out / "comparison.png")
    (out / "table.md").write_text(table_md(rows))
    print(table_md(rows))
    print(f"reproduce: wrote {out}/sweep.csv, comparison.csv, case1.png, comparison.png, table.md "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
