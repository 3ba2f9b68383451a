"""``make_env``: either environment from the project's config and command-line style overrides."""

from __future__ import annotations

from ..config import build_model, model_config
from ..errors import ConfigError

ENVS = ("scheduling", "closed_loop")


def make_env(name: str, overrides: list[str] | None = None, batch_size=(), device="cpu", seed: int | None = None,
             **kwargs):
    """Build ``"scheduling"`` (:class:`SchedulingGameEnv`) or ``"closed_loop"``
    (:class:`NetworkedControlEnv`) from ``conf/`` with overrides of the model, e.g.
    ``make_env("closed_loop", ["game.lam_a=0.6", "system=scalar"], batch_size=1024)``."""
    from .closed_loop import NetworkedControlEnv
    from .scheduling import SchedulingGameEnv

    if name not in ENVS:
        raise ConfigError(f"env name {name!r} is not one of {list(ENVS)}")
    _, game = build_model(overrides)
    seed = int(model_config(overrides).get("seed", 0)) if seed is None else seed
    if name == "scheduling":
        return SchedulingGameEnv(game, batch_size=batch_size, device=device, seed=seed, **kwargs)
    horizon = game.horizon if game.objective == "finite" else None
    return NetworkedControlEnv(game, batch_size=batch_size, device=device, seed=seed, horizon=horizon, **kwargs)
