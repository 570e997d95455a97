"""The experiments: the paper comparison, the ablation, sweeps, generalization and the bench, each a module
with its settings, cells and assembly, sharing ``runner``; run them with ``python -m`` or the
scripts in ``experiments/``."""
