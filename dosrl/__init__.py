"""dosrl: control and scheduling under denial-of-service attacks (Lu & Quevedo), on PyTorch/TorchRL."""

__version__ = "0.1.0"
