"""Read a multirun directory of ``python -m dosrl`` jobs into one table (and TensorBoard hparams).

    python experiments/aggregate.py multirun/paper_sweep --out results/paper

Every job directory with a ``.hydra`` folder is a job. A job is complete when its
``summary.json`` says ``complete: true`` (written last, atomically) and, if it was asked to
score its policy (``post_eval``), its ``eval.json`` exists. Incomplete jobs (an interrupted run)
are reported and never aggregated silently: :func:`collect` raises unless ``allow_incomplete``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

SWEEP_COLUMNS = [
    "lam_a", "exact_value", "learned_value", "nash_conv", "thres_c", "thres_a", "p_transmit", "p_attack",
    "mc_cost", "mc_stderr", "exact_thres_c", "exact_thres_a", "exact_p_transmit", "exact_p_attack",
    "bounded", "learned_solver", "env_steps", "train_s",
]


class IncompleteSweep(RuntimeError):
    pass


def job_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in Path(root).rglob(".hydra") if p.is_dir())


def read_job(d: Path) -> dict | None:
    """The job's summary (with its eval), or None when the job did not finish."""
    try:
        summary = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not summary.get("complete"):
        return None
    if "mc_cost" in summary and not (d / "eval.json").is_file():
        return None
    summary["_dir"] = str(d)
    return summary


def collect(root: Path, allow_incomplete: bool = False) -> tuple[list[dict], list[Path]]:
    jobs, missing = [], []
    for d in job_dirs(root):
        s = read_job(d)
        (jobs if s is not None else missing).append(s if s is not None else d)
    if missing and not allow_incomplete:
        raise IncompleteSweep("incomplete job(s), not aggregated: " + ", ".join(str(m) for m in missing)
                              + " (rerun the sweep: finished jobs are skipped)")
    return jobs, missing


def sweep_table(jobs: list[dict], learned: str = "nash_q") -> list[dict]:
    """One row per ``lam_a``: the exact solution beside the learned one.

    Every ``lam_a`` needs both jobs: a missing one makes the sweep incomplete (never filled in
    from the other solver's results)."""
    by = {}
    for s in jobs:
        by.setdefault(round(float(s["lam_a"]), 6), {})[s["solver"]] = s
    missing = {name: [lam for lam in sorted(by) if name not in by[lam]] for name in ("exact", learned)}
    if any(missing.values()):
        parts = [f"no {name} job for lam_a = {', '.join(f'{v:g}' for v in lams)}"
                 for name, lams in missing.items() if lams]
        raise IncompleteSweep("incomplete sweep: " + "; ".join(parts) + " (rerun the sweep: finished jobs are skipped)")
    rows = []
    for lam in sorted(by):
        ex, src = by[lam]["exact"], by[lam][learned]
        rows.append({
            "lam_a": lam,
            "exact_value": ex["value"],
            "learned_value": src["value"],
            "nash_conv": src["nash_conv"],
            "thres_c": src["thresholds"]["controller"],
            "thres_a": src["thresholds"]["attacker"],
            "p_transmit": src["p_transmit"],
            "p_attack": src["p_attack"],
            "mc_cost": src.get("mc_cost"),
            "mc_stderr": src.get("mc_stderr"),
            "exact_thres_c": ex["thresholds"]["controller"],
            "exact_thres_a": ex["thresholds"]["attacker"],
            "exact_p_transmit": ex["p_transmit"],
            "exact_p_attack": ex["p_attack"],
            "bounded": ex["bounded"],
            "learned_solver": src["solver"],
            "env_steps": src.get("env_steps"),
            "train_s": src.get("train_s"),
            "_checkpoint": src.get("checkpoint"),
            "_exact_checkpoint": ex.get("checkpoint"),
        })
    return rows


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    tmp.replace(path)


def write_hparams(tb_dir: Path, rows: list[dict]) -> None:
    """TensorBoard's hparams view: one run per ``lam_a`` with its metrics."""
    from torch.utils.tensorboard import SummaryWriter

    for r in rows:
        with SummaryWriter(log_dir=str(tb_dir / f"lam_a={r['lam_a']:.2f}")) as w:
            metrics = {f"hparam/{k}": float(r[k]) for k in
                       ("exact_value", "learned_value", "nash_conv", "p_transmit", "p_attack", "mc_cost")
                       if r.get(k) is not None}
            for k in ("thres_c", "thres_a"):
                if r.get(k) is not None:
                    metrics[f"hparam/{k}"] = float(r[k])
            w.add_hparams({"lam_a": float(r["lam_a"]), "solver": r["learned_solver"]}, metrics, run_name=".")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("results/paper"))
    ap.add_argument("--learned", default="nash_q", help="solver whose jobs are the learned column")
    ap.add_argument("--allow-incomplete", action="store_true")
    args = ap.parse_args(argv)
    try:
        jobs, missing = collect(args.sweep_dir, args.allow_incomplete)
    except IncompleteSweep as exc:
        print(f"aggregate: error: {exc}", file=sys.stderr)
        return 2
    for m in missing:
        print(f"aggregate: warning: skipped incomplete job {m}", file=sys.stderr)
    try:
        rows = sweep_table(jobs, args.learned)
    except IncompleteSweep as exc:
        print(f"aggregate: error: {exc}", file=sys.stderr)
        return 2
    write_csv(args.out / "sweep.csv", rows, SWEEP_COLUMNS)
    write_hparams(args.out / "tb_hparams", rows)
    print(f"aggregate: {len(rows)} points -> {args.out / 'sweep.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
