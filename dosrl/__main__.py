"""``python -m dosrl``: solve the configured game and write ``summary.json`` and a checkpoint.

    python -m dosrl                                   # exact equilibrium of the paper's game
    python -m dosrl game.lam_a=0.55 system.A='[[1.1,0.4],[0,0.9]]'
    python -m dosrl -m game.lam_a=0.3,0.4,0.5         # a Hydra multirun sweep
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from . import app
from .checkpoint import save_checkpoint

log = logging.getLogger("dosrl")


@app.guarded
def solve_command(cfg: DictConfig) -> dict:
    system, game = app.build(cfg)
    out = app.run_dir()
    solver = str(cfg.solver.name)
    fingerprint = app.config_hash(cfg)
    if cfg.get("skip_existing") and app.finished(out, fingerprint):
        print(f"dosrl: {out} already holds this run's results (config {fingerprint}): skipped", flush=True)
        return {"skipped": True}
    sol, extra = app.solver_function(solver)(cfg, game, out)
    ckpt = out / str(cfg.get("checkpoint_name", "policy.pt"))
    if not extra.pop("_checkpoint_written", False):  # learners write their own (with training state)
        save_checkpoint(
            ckpt,
            solver=solver,
            signature=game.signature(),
            controller=sol.controller,
            attacker=sol.attacker,
            value=sol.value,
            objective=game.objective,
            config=app.resolved_config(cfg),
            overrides=app.task_overrides(),
        )
    summary = app.make_summary(cfg, system, game, solver, sol.controller, sol.attacker, sol.solve_s, ckpt, extra)
    if cfg.get("post_eval"):  # score the saved policy by Monte Carlo, as python -m dosrl.evaluate would
        from .evaluate import mc_report

        x, y = (sol.controller[0], sol.attacker[0]) if sol.controller.ndim == 3 else (sol.controller, sol.attacker)
        rep = mc_report(game, x, y, cfg.post_eval, f"checkpoint {ckpt}", summary["nash_conv"], str(cfg.get("device", "cpu")))
        app.write_outputs(out, rep, "eval.json")
        summary["mc_cost"], summary["mc_stderr"] = rep["avg_cost"], rep["stderr"]
    summary["config_hash"] = fingerprint
    summary["complete"] = True
    app.write_outputs(out, summary)  # written last: its presence marks a finished job
    print(app.format_report(summary, game), flush=True)
    print(f"  summary: {out / 'summary.json'}", flush=True)
    return {k: v for k, v in summary.items() if not k.startswith("_") and k != "policy"}


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def _hydra_main(cfg: DictConfig):
    return solve_command(cfg)


def main() -> None:
    _hydra_main()


if __name__ == "__main__":
    main()
