"""TorchRL components for data-efficient interactive imitation learning (DevDAgger)."""

__version__ = "0.1.0"
