"""Training: the fused loop (``loop``), its named pytrees (``state``), map sources, the one
driver (``driver.train``: pads and shards seeds, chunks, checkpoints, logs, evaluates),
checkpoints, loggers, devices and the multi-process runner."""

from jaxplan.training import programs
from jaxplan.training.driver import train
from jaxplan.training.evaluation import evaluate, evaluate_on_maps, evaluate_result
from jaxplan.training.loggers import Chunk, CSVLogger, ProgressLogger, TensorBoardLogger
from jaxplan.training.loop import (
    act,
    batch_inputs,
    evaluate_maps,
    init,
    learn,
    make_train,
    q_values,
    row,
    row_noise,
    run,
    seed_keys,
    train_one,
)
from jaxplan.training.programs import program
from jaxplan.training.state import CycleNoise, Metrics, StepInfo, TrainResult, TrainState

__all__ = [
    "CSVLogger",
    "Chunk",
    "CycleNoise",
    "Metrics",
    "ProgressLogger",
    "StepInfo",
    "TensorBoardLogger",
    "TrainResult",
    "TrainState",
    "act",
    "batch_inputs",
    "evaluate",
    "evaluate_maps",
    "evaluate_on_maps",
    "evaluate_result",
    "init",
    "learn",
    "make_train",
    "program",
    "programs",
    "q_values",
    "row",
    "row_noise",
    "run",
    "seed_keys",
    "train",
    "train_one",
]
