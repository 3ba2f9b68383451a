"""Threads on a busy machine: the README's Nash-Q command, on an idle machine and with one core
held by a busy loop, with every default (``threads=auto``: one thread per job) and with torch's
own default (``threads=null``: one thread per core).

Each case runs ``python -m dosrl solver=nash_q game.lam_a=0.5`` as a user types it and times the
whole command (start-up included), and reads the run's own ``train_s`` and ``env_steps_per_s``.
The busy core is a plain Python loop at normal priority (another user's job); ``--nice`` runs the
command at nice 19 beside it, as a low-priority job on a shared machine would.

    python benchmarks/bench_threads.py                  # 4 runs, about 2-3 min on 2 cores
    python benchmarks/bench_threads.py --nice           # + the same two at nice 19, beside the loop
    python benchmarks/bench_threads.py --out benchmarks/results/threads.json

Target (docs/results/threads.md): with every default, at most 2x slower with one core held than
idle, and the README's time true. Run it on an otherwise quiet machine (the load is recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a file: python benchmarks/bench_threads.py
from benchmarks._results import RESULTS, write_json  # noqa: E402

COMMAND = [sys.executable, "-m", "dosrl", "solver=nash_q", "game.lam_a=0.5", "solver.progress=false"]
BUSY = "while True: pass"


def run_once(threads: str | None, busy: bool, nice: bool, folder: Path) -> dict:
    run = folder / f"run-{threads}-{busy}-{nice}-{time.monotonic_ns()}"
    cmd = [*COMMAND, f"hydra.run.dir={run}"] + ([] if threads is None else [f"threads={threads}"])
    if nice:
        cmd = ["nice", "-n", "19", *cmd]
    loop = subprocess.Popen([sys.executable, "-c", BUSY]) if busy else None
    try:
        time.sleep(0.5 if busy else 0.0)
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        wall = time.perf_counter() - t
    finally:
        if loop is not None:
            loop.kill()
            loop.wait()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    s = json.loads((run / "summary.json").read_text())
    return {"threads": threads or "auto (default)", "busy_core": busy, "nice": nice, "wall_s": wall,
            "train_s": s["train_s"], "env_steps_per_s": s["env_steps_per_s"], "nash_conv_percent": s.get(
                "nash_conv_percent")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nice", action="store_true", help="also run at nice 19 beside the busy loop")
    ap.add_argument("--out", default=str(RESULTS / "threads.json"))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    cases = [(None, False, False), ("null", False, False), (None, True, False), ("null", True, False)]
    if args.nice:
        cases += [(None, True, True), ("null", True, True)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for threads, busy, nice in cases:
            rows.append(run_once(threads, busy, nice, Path(tmp)))
            r = rows[-1]
            print(f"threads {r['threads']:<15} busy core {str(busy):<5} nice {str(nice):<5} "
                  f"wall {r['wall_s']:6.1f} s  train {r['train_s']:6.1f} s  {r['env_steps_per_s']:.3g} steps/s  "
                  f"NashConv {r['nash_conv_percent']:.3g}%", flush=True)
    idle = {r["threads"]: r for r in rows if not r["busy_core"]}
    ratios = {}
    for r in rows:
        if r["busy_core"]:
            key = f"{r['threads']}{', nice 19' if r['nice'] else ''}"
            ratios[key] = r["wall_s"] / idle[r["threads"]]["wall_s"]
            print(f"with one core held ({key}): {ratios[key]:.2f}x the idle wall time", flush=True)
    write_json(args.out, {"command": " ".join(COMMAND[1:]), "load_before": load, "rows": rows,
                          "slowdown_with_one_core_held": ratios})
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
