"""jaxplan: grid-world path planning with DQN and its improvements, fused and compiled in JAX.

``jaxplan.env`` (the environment) and ``jaxplan.planning`` (exact oracles) import nothing
from the learners; the trainer API below is loaded lazily on first use.
"""

__version__ = "0.1.0"

_LAZY = {
    "Config": "jaxplan.agents.config",
    "preset": "jaxplan.agents.config",
    "make_train": "jaxplan.trainer",
    "train": "jaxplan.trainer",
    "TrainResult": "jaxplan.trainer",
    "evaluate": "jaxplan.trainer",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxplan' has no attribute {name!r}")
