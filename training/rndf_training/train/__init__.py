"""Training loop: RNDF or a baseline on a ground-truth dataset, RMSE loss.

    rndf-train fit --data data/iiwa-train --arch rndf --k 64 --out runs/iiwa-rndf-k64

The loss is the paper's RMSE over every (sample, link) output. ``--close-weight W`` makes it
a weighted RMSE, sqrt(sum w e^2 / sum w), with w = W for the outputs whose true distance is
within 100 mm (the "close" points of the paper's table) and 1 for the others: most of a
link's outputs are far from it (about 80 % here), so the plain RMSE spends most of its
gradient where the errors are smallest. The validation RMSE in the log stays unweighted;
the best checkpoint is chosen by the weighted one (the objective, ``val_objective_mm``).
``--link-weights W0,...,W(L-1)`` multiplies each link's outputs' weights by its own factor
(all 1 by default), to spend the shared backbone's capacity where a link's error is largest:
Adam scales each parameter's step by its own gradient's size, so the factor changes only the
parameters shared between links (the backbone and the feature passed on along the chain).

Validation runs every epoch on configurations held out from training (so the
validation q were never seen); the best model by validation RMSE is kept as
``OUT/best.safetensors`` (a full checkpoint), the full training state as
``OUT/state.pt`` (model, optimiser, schedule, RNG, history) after every epoch, so
``--resume`` continues exactly where an interrupted run stopped. ``OUT/log.csv``
holds one row per epoch (and TensorBoard logs go to ``OUT/tb`` when installed).

Modules, one job each: :mod:`~rndf_training.train.config` (the run's settings),
:mod:`~rndf_training.train.device`, :mod:`~rndf_training.train.data` (the splits and the sampling
pool), :mod:`~rndf_training.train.loss` (loss weights, validation RMSE),
:mod:`~rndf_training.train.optimisation` (Adam, the schedule, the C kernel's gradients),
:mod:`~rndf_training.train.state` (``state.pt``, ``--resume``), :mod:`~rndf_training.train.log`
(``log.csv``, TensorBoard) and :mod:`~rndf_training.train.loop` (:func:`fit`).
"""

from __future__ import annotations

from rndf_training.train.config import TrainConfig
from rndf_training.train.data import TrainingData, sampling_pool
from rndf_training.train.device import describe_hardware, select_device
from rndf_training.train.loop import fit
from rndf_training.train.loss import evaluate_rmse, link_weight_tensor, loss_weights

__all__ = [
    "TrainConfig",
    "TrainingData",
    "describe_hardware",
    "evaluate_rmse",
    "fit",
    "link_weight_tensor",
    "loss_weights",
    "sampling_pool",
    "select_device",
]
