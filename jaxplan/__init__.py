"""jaxplan: grid-world path planning with DQN and its improvements, fused and compiled in JAX.

``jaxplan.env`` (the environment) and ``jaxplan.planning`` (exact oracles) import nothing
from the learners; the trainer API below is loaded lazily on first use.
"""

from jaxplan import moved

__version__ = "0.2.0"

moved.install()  # modules moved since 0.1.0 still import under their old paths, with a warning

_LAZY = {
    "Config": "jaxplan.config",
    "preset": "jaxplan.presets",
    "HyperParams": "jaxplan.config",
    "make_train": "jaxplan.training.loop",
    "train": "jaxplan.training.driver",
    "TrainResult": "jaxplan.training.state",
    "evaluate": ("jaxplan.training.evaluation", "evaluate_result"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name] if isinstance(_LAZY[name], tuple) else (_LAZY[name], name)
        return getattr(importlib.import_module(module), attr)
    return moved.moved_name(__name__, name)
