"""dosrl: control and scheduling under denial-of-service attacks (Lu & Quevedo), on PyTorch/TorchRL."""

__version__ = "0.1.0"

__all__ = ["make_env"]


def make_env(name, overrides=None, batch_size=(), device="cpu", **kwargs):
    """Build ``"scheduling"`` or ``"closed_loop"`` from the Hydra config (see :mod:`dosrl.envs.factory`)."""
    from .envs.factory import make_env as _make_env

    return _make_env(name, overrides, batch_size=batch_size, device=device, **kwargs)
