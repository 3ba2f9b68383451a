"""TorchRL environments: the separated game and the full closed loop."""

from .scheduling import GROUPS, SchedulingGameEnv, SchedulingKernel, TransitionSampler

__all__ = ["SchedulingGameEnv", "SchedulingKernel", "TransitionSampler", "GROUPS"]

from .closed_loop import ClosedLoopKernel, NetworkedControlEnv  # noqa: E402

__all__ += ["NetworkedControlEnv", "ClosedLoopKernel"]
