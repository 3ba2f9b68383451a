"""Network games (game=network): how far the exact solver scales, and both learners on product
state spaces where it does not, judged by exact NashConv through the best responses.

    python benchmarks/bench_network.py             # everything (about an hour on 2 cores)
    python benchmarks/bench_network.py --exact     # the exact solver's timings only (a minute)
    python benchmarks/bench_network.py --exact --out /tmp/network.json   # ... and the figures as JSON

Prints one table per part; the learners run through the command line (``python -m dosrl``) with
``solver.time_limit`` and their default settings, as a user would run them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository on the path, for benchmarks.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._results import write_json  # noqa: E402
from dosrl.config import build_model  # noqa: E402
from dosrl.solvers.exact import solve_network  # noqa: E402


def plants(K: int) -> str:
    return "game.plants=[" + ",".join(["null"] * K) + "]"


def exact_part() -> dict:
    rows = []
    for K, N, tx in [(1, 50, 1), (2, 50, 1), (2, 100, 1), (3, 20, 1), (3, 30, 1), (3, 30, 2), (4, 12, 2)]:
        _, game = build_model(["game=network", plants(K), f"game.N={N}", f"game.max_tx={tx}"], warn=False)
        t0 = time.perf_counter()
        sol = solve_network(game)
        solve_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        nc = game.nash_conv(sol.controller, sol.attacker)
        rows.append(dict(K=K, N=N, max_tx=tx, states=game.n_states, stage=f"{game.n_controller}x{game.n_attacker}",
                         value=sol.value, solve_s=solve_s, nash_conv=nc["nash_conv"],
                         nash_conv_s=time.perf_counter() - t0, iterations=sol.iterations))
    print("exact solver (strategy iteration, sparse evaluations), NashConv of its pair through both best responses")
    print(f"{'K':>2} {'N':>4} {'tx':>3} {'states':>8} {'stage':>6} {'value':>10} {'solve s':>8} {'NashConv':>9} "
          f"{'BR s':>6}")
    for r in rows:
        print(f"{r['K']:>2} {r['N']:>4} {r['max_tx']:>3} {r['states']:>8,} {r['stage']:>6} {r['value']:>10.2f} "
              f"{r['solve_s']:>8.2f} {r['nash_conv']:>9.2g} {r['nash_conv_s']:>6.1f}")
    return {"exact": rows}


def learn(overrides: list[str], solver: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "dosrl", *overrides, f"solver={solver}", f"solver.time_limit={seconds}",
               "solver.progress=false", f"hydra.run.dir={d}"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            return {"solver": solver, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"}
        s = json.loads((Path(d) / "summary.json").read_text())
    return {"solver": solver, "value": s["value"], "nash_conv": s["nash_conv"], "env_steps": s["env_steps"],
            "train_s": s["train_s"], "wall_s": time.perf_counter() - t0, "exact_value": s.get("exact_value")}


def learner_part(seconds: float) -> dict:
    out = {}
    cases = {"K=3, N=30, max_tx=1": ["game=network", plants(3), "game.N=30"],
             "K=4, N=30, max_tx=2": ["game=network", plants(4), "game.N=30", "game.max_tx=2",
                                     "solver.monitor_exact=false"]}
    for name, ov in cases.items():
        _, game = build_model(ov[:4] if "K=4" in name else ov, warn=False)
        rows = [learn(ov, solver, seconds) for solver in ("minimax_dqn", "nash_q")]
        out[name] = rows
        print(f"\n{name}: {game.n_states:,} states, {game.n_controller}x{game.n_attacker} stage games, "
              f"{seconds:.0f} s of training each")
        print(f"{'learner':>12} {'env steps':>10} {'value':>10} {'NashConv':>10} {'relative':>9}  exact value")
        for r in rows:
            if "error" in r:
                print(f"{r['solver']:>12}  refused: {r['error']}")
                continue
            rel = r["nash_conv"] / abs(r["exact_value"] if r["exact_value"] else r["value"])
            print(f"{r['solver']:>12} {r['env_steps']:>10.3g} {r['value']:>10.2f} {r['nash_conv']:>10.3g} "
                  f"{100 * rel:>8.2f}%  {r['exact_value'] if r['exact_value'] else '- (relative to the pair value)'}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--exact", action="store_true", help="only the exact solver's timings")
    ap.add_argument("--seconds", type=float, default=600.0, help="training seconds per learner")
    ap.add_argument("--out", "--json", dest="out", type=Path, default=None,
                    help="also write the figures as JSON here (default: print only)")
    a = ap.parse_args()
    res = exact_part()
    if not a.exact:
        res.update(learner_part(a.seconds))
    if a.out:
        write_json(a.out, res)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
