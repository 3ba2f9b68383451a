"""TorchRL environments: the separated game and the full closed loop."""

from .scheduling import GROUPS, SchedulingGameEnv, SchedulingKernel

__all__ = ["SchedulingGameEnv", "SchedulingKernel", "GROUPS"]

from .closed_loop import ClosedLoopKernel, NetworkedControlEnv  # noqa: E402

__all__ += ["NetworkedControlEnv", "ClosedLoopKernel"]
