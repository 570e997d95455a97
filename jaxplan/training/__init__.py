"""Training: the fused loop (``loop``), its named pytrees (``state``), map sources, keys and the
seed axis (``lanes``), the XLA options (``xla``), the one driver (``driver.train``: one program,
or chunks with checkpoints and loggers), checkpoints, loggers, devices and the multi-process
runner.

Renamed in 0.2.0, the old names still resolving with a ``DeprecationWarning`` (``jaxplan.moved``):
``evaluate`` -> ``evaluate_seeds``, ``evaluate_maps`` -> ``evaluate_params_on_maps``,
``evaluate_on_maps`` -> ``score_seeds_on_maps``."""

from jaxplan import moved
from jaxplan.training import programs
from jaxplan.training.driver import check_fits, train
from jaxplan.training.evaluation import evaluate_result, evaluate_seeds, score_seeds_on_maps
from jaxplan.training.lanes import batch_inputs, seed_keys
from jaxplan.training.loggers import Chunk, CSVLogger, ProgressLogger, TensorBoardLogger
from jaxplan.training.loop import (
    act,
    evaluate_params_on_maps,
    evaluate_state,
    init,
    learn,
    make_train,
    q_values,
    row,
    row_noise,
    run,
    train_one,
)
from jaxplan.training.outcome import SolvedStop, diverged_rows, solved_rows
from jaxplan.training.programs import program
from jaxplan.training.state import CycleNoise, Metrics, StepInfo, TrainResult, TrainState

__all__ = [
    "CSVLogger",
    "Chunk",
    "CycleNoise",
    "Metrics",
    "ProgressLogger",
    "SolvedStop",
    "StepInfo",
    "TensorBoardLogger",
    "TrainResult",
    "TrainState",
    "act",
    "batch_inputs",
    "check_fits",
    "diverged_rows",
    "evaluate_params_on_maps",
    "evaluate_result",
    "evaluate_seeds",
    "evaluate_state",
    "init",
    "learn",
    "make_train",
    "program",
    "programs",
    "q_values",
    "row",
    "row_noise",
    "run",
    "score_seeds_on_maps",
    "seed_keys",
    "solved_rows",
    "train",
    "train_one",
]


def __getattr__(name: str):
    """The names renamed in 0.2.0 (above), with a ``DeprecationWarning`` naming the new one."""
    return moved.moved_name(__name__, name)
