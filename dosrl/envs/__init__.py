"""TorchRL environments: the separated game and the full closed loop."""

from .scheduling import GROUPS, NetworkKernel, SchedulingGameEnv, SchedulingKernel, TransitionSampler, make_kernel

__all__ = ["SchedulingGameEnv", "SchedulingKernel", "NetworkKernel", "make_kernel", "TransitionSampler", "GROUPS"]

from .closed_loop import ClosedLoopKernel, NetworkedControlEnv, NetworkLoopKernel, PlantLoop  # noqa: E402

__all__ += ["NetworkedControlEnv", "ClosedLoopKernel", "NetworkLoopKernel", "PlantLoop"]
