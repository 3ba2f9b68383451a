"""What every learner shares: TensorBoard logging, a progress bar, the exact NashConv of the
current policies (the ground truth judges learners), and checkpoints that resume."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import CheckpointError, check_signature, load_checkpoint, save_checkpoint
from ..evaluate import evaluate_pair, nash_conv, thresholds
from ..game import SchedulingGame

__all__ = ["Monitor", "game_fingerprint", "load_resume_state"]


def game_fingerprint(game: SchedulingGame) -> dict:
    """Everything that defines the game a learner's state belongs to."""
    return {
        "N": game.N,
        "success": game.success.tolist(),
        "cost_controller": game.cost_controller.tolist(),
        "cost_attacker": game.cost_attacker.tolist(),
        "state_cost_0": float(game.state_cost[0]),
        "state_cost_last": float(game.state_cost[-1]),
        "force_last": game.force_last,
    }


def load_resume_state(path, game: SchedulingGame, solver: str) -> dict:
    """The learner state of a checkpoint to resume, refused unless it is this solver's on this game."""
    data = load_checkpoint(path)
    check_signature(data, game, f"checkpoint {path}")
    state = data.get("state") or {}
    if data.get("solver") != solver or "learner" not in state:
        raise CheckpointError(f"checkpoint {path} holds no {solver} training state to resume (solver: {data.get('solver')})")
    saved = state.get("game")
    here = game_fingerprint(game)
    if saved is not None:
        diff = [k for k in here if not np.allclose(np.asarray(saved.get(k), dtype=float), np.asarray(here[k], dtype=float), rtol=1e-9)]
        if diff:
            raise CheckpointError(f"checkpoint {path} was trained on another game (differs in {', '.join(diff)})")
    return state


class Monitor:
    """TensorBoard under ``out_dir/tb/<name>``, a tqdm bar, and exact NashConv on demand."""

    def __init__(self, out_dir: Path, game: SchedulingGame, name: str, total_steps: int, initial_steps: int = 0,
                 progress: bool = True):
        from torchrl.record.loggers import TensorboardLogger
        from tqdm import tqdm

        self.game = game
        self.out_dir = Path(out_dir)
        self.logger = TensorboardLogger(exp_name=name, log_dir=str(self.out_dir / "tb"))
        self.bar = tqdm(total=total_steps, initial=initial_steps, unit="step", unit_scale=True,
                        disable=not progress, dynamic_ncols=True, desc=name)
        self.t0 = time.perf_counter()
        self.last_steps = initial_steps
        self.last_t = self.t0
        self.exact_value = None
        self.history: list[dict] = []

    def scalars(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.logger.log_scalar(k, float(v), step=step)

    def advance(self, step: int, **postfix) -> float:
        """Move the bar to ``step``; returns the env-steps/s since the last call."""
        now = time.perf_counter()
        rate = (step - self.last_steps) / max(now - self.last_t, 1e-9)
        self.bar.update(step - self.last_steps)
        if postfix:
            self.bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()})
        self.last_steps, self.last_t = step, now
        return rate

    def evaluate(self, step: int, x: np.ndarray, y: np.ndarray, extra: dict | None = None) -> dict:
        """Exact NashConv, value, thresholds and rates of the current pair, logged."""
        nc = nash_conv(self.game, x, y, eta=1.0)
        ev = evaluate_pair(self.game, x, y, eta=1.0)
        out = {
            "exact/nash_conv": nc["nash_conv"],
            "exact/value": ev.value,
            "exact/p_transmit": ev.p_transmit,
            "exact/p_attack": ev.p_attack,
            "policy/threshold_controller": thresholds(x),
            "policy/threshold_attacker": thresholds(y),
        }
        if self.exact_value:
            out["exact/nash_conv_relative"] = nc["nash_conv"] / abs(self.exact_value)
        out.update(extra or {})
        self.scalars(step, {k: (np.nan if v is None else v) for k, v in out.items()})
        # the policies as an image: rows = states, columns = P(controller acts), P(attacker acts)
        img = np.stack([1.0 - x[:, 0], 1.0 - y[:, 0]], axis=1).T[None]  # [1, 2, N]
        self.logger.experiment.add_image("policy/acting_probability", torch.as_tensor(np.repeat(img, 8, axis=1)), step)
        self.history.append({"env_steps": step, **out})
        return out

    def image(self, tag: str, matrix: np.ndarray, step: int) -> None:
        m = np.asarray(matrix, dtype=np.float64)
        lo, hi = np.nanmin(m), np.nanmax(m)
        norm = (m - lo) / (hi - lo) if hi > lo else np.zeros_like(m)
        self.logger.experiment.add_image(tag, torch.as_tensor(norm[None]), step)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def close(self) -> None:
        self.bar.close()
        self.logger.experiment.flush()
        self.logger.experiment.close()


def positive_int(scfg, key: str, default: int) -> int:
    v = scfg.get(key, default)
    if isinstance(v, bool) or int(v) != v or int(v) < 1:
        from ..errors import ConfigError

        raise ConfigError(f"solver.{key} = {v!r} must be an integer >= 1")
    return int(v)


class TrainingRun:
    """The harness both learners share: the environment, resuming, the exact reference,
    the monitor and the evaluation / checkpoint schedule (in env steps)."""

    def __init__(self, cfg, game: SchedulingGame, out_dir: Path, solver: str, build, total_steps: int,
                 eval_every: int, checkpoint_every: int):
        from ..app import resolved_config, task_overrides
        from ..envs import SchedulingGameEnv
        from ..errors import ConfigError
        from .exact import solve as exact_solve

        scfg = cfg.solver
        self.solver, self.game = solver, game
        self.every = positive_int(scfg, "eval_every", eval_every)
        self.ckpt_every = positive_int(scfg, "checkpoint_every", checkpoint_every)
        device = str(cfg.get("device", "cpu"))
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"device = {device!r} but no CUDA device is available (use device=cpu)")
        self.learner = build(SchedulingGameEnv(game, device=device, seed=int(cfg.seed) + 1), device)
        if scfg.get("resume"):
            self.learner.load_state_dict(load_resume_state(scfg.resume, game, solver)["learner"])
        self.exact = exact_solve(game)
        self.mon = Monitor(out_dir, game, solver, total_steps, self.learner.env_steps,
                           progress=bool(scfg.get("progress", True)))
        self.mon.exact_value = self.exact.value
        self.ckpt_path = Path(out_dir) / str(cfg.get("checkpoint_name", "policy.pt"))
        self.config, self.overrides = resolved_config(cfg), task_overrides()
        steps = self.start_steps = self.learner.env_steps
        self.next_eval = (steps // self.every + 1) * self.every
        self.next_ckpt = (steps // self.ckpt_every + 1) * self.ckpt_every
        self.total_steps = total_steps

    def eval_due(self) -> bool:
        steps = self.learner.env_steps
        if steps >= self.next_eval or steps >= self.total_steps:
            self.next_eval += self.every
            return True
        return False

    def checkpoint_due(self) -> bool:
        if self.learner.env_steps >= self.next_ckpt:
            self.next_ckpt += self.ckpt_every
            return True
        return False

    def result(self, x: np.ndarray, y: np.ndarray, train_s: float, **specific):
        """The learned pair as a ``Solution`` and the summary fields every learner reports."""
        from .exact import Solution

        learner = self.learner
        sol = Solution(objective="average", value=learner.value_estimate, controller=x, attacker=y, solve_s=train_s)
        extra = {
            "env_steps": learner.env_steps,
            "train_s": train_s,
            "env_steps_per_s": (learner.env_steps - self.start_steps) / max(train_s, 1e-9),  # this run's own
            "exact_value": self.exact.value,
            "learned_estimate": learner.value_estimate,
            **specific,
            "history": self.mon.history[-20:],
            "_checkpoint_written": True,
        }
        return sol, extra

    def save(self, learner_state: dict, x: np.ndarray, y: np.ndarray) -> None:
        save_checkpoint(self.ckpt_path, solver=self.solver, signature=self.game.signature(), controller=x, attacker=y,
                        value=self.learner.value_estimate, objective="average", config=self.config,
                        state={"learner": learner_state, "game": game_fingerprint(self.game)}, overrides=self.overrides)
