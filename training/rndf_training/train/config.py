"""The settings that decide a training run (saved into its checkpoint and state)."""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path

from rndf.layout import RNDF_HEAD_WIDTHS
from rndf.networks import NetworkConfig

__all__ = ["TrainConfig", "default_model_id"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run. Saved into the checkpoint."""

    arch: str = "rndf"  # rndf | multihead | njsdf
    k: int = 64  # RNDF feature size
    # RNDF heads: the passed feature's width, then the tail's hidden widths (the paper's 64, 32,
    # 16, 8; narrower heads for small chains such as the Allegro's fingers)
    head_widths: tuple[int, ...] = RNDF_HEAD_WIDTHS
    epochs: int = 100  # upper bound; early stopping may end sooner
    # batch, peak rate and clipping: both 2.0.0 bundled models' recipe (K=64 1.30 mm close in 150
    # epochs, K=128 1.10). The 1.x stages' 4,096 at 2e-3 unclipped was stable but far too slow;
    # 1,024 at 5e-3 unclipped spiked until the validation error was lost for tens of epochs;
    # clipped, K=64 spiked twice in 150 epochs and K=128 16 times, recovering each time
    # (docs/models/README.md, "Batch size and learning rate")
    batch_size: int = 1024  # (q, p) samples per step
    lr: float = 5e-3  # peak learning rate (Adam), cosine-decayed to lr * final_lr_ratio
    final_lr_ratio: float = 0.01
    warmup_steps: int = 500  # linear warm-up from 0
    weight_decay: float = 0.0
    clip_grad_norm: float = 0.5  # rescale a step's gradient to at most this global L2 norm; 0 = off
    close_weight: float = 1.0  # loss weight of outputs with |d| <= 100 mm (others 1); 1 = plain RMSE
    link_weights: tuple[float, ...] = ()  # per-link factor on the loss weights; () = all 1
    # sampling: the (q, p) samples within 100 mm of any of these links (indices) appear
    # oversample_factor times in each epoch's pool, the others once; () = uniform sampling
    oversample_links: tuple[int, ...] = ()
    oversample_factor: int = 1
    epoch_samples: int = 0  # samples per epoch; 0 = the whole training split
    val_fraction: float = 0.02  # of configurations, held out for validation
    val_max_samples: int = 400_000  # cap on validation samples per evaluation
    patience: int = 15  # early stop after this many epochs without a better validation RMSE
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int = 0  # torch CPU threads; 0 = torch's default
    max_minutes: float = 0.0  # stop (resumably) after this much training time in all runs; 0 = no limit
    run_minutes: float = 0.0  # stop (resumably) after this much training time in this run; 0 = no limit
    compile: bool = False  # torch.compile the training forward (about 1.3x on CPU here)
    # RNDF on the CPU: loss and gradients by the C kernel (rndf_training.native_step); "auto"
    # where it builds, "on" fails where it does not, "off" is torch's autograd
    native: str = "auto"
    model_id: str = ""  # default: default_model_id(), from the run directory's name
    model_version: str = "1.0.0"

    def __post_init__(self) -> None:  # any sequence of numbers -> a tuple of floats, comparable on resume
        object.__setattr__(self, "link_weights", tuple(float(w) for w in self.link_weights))
        object.__setattr__(self, "oversample_links", tuple(int(i) for i in self.oversample_links))
        object.__setattr__(self, "head_widths", tuple(int(w) for w in self.head_widths))

    def network_config(self, n_joints: int, n_links: int) -> NetworkConfig:
        return NetworkConfig(arch=self.arch, n_joints=n_joints, n_links=n_links, k=self.k,
                             head_widths=self.head_widths)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def default_model_id(robot_name: str, config: TrainConfig, out: str | os.PathLike) -> str:
    """The model id of a run trained without ``--model-id``: ``{robot}-{arch}[-k{K}]-{run}``,
    run being the name of its directory ``out`` (characters other than letters, digits, ".",
    "_" and "-" made "-"); the run's name alone where it starts with that prefix already.

    Never the bare ``{robot}-{arch}[-k{K}]`` of the bundled models, so that a model trained by
    the README's commands does not clash with them in a model directory.
    """
    prefix = f"{robot_name}-{config.arch}" + (f"-k{config.k}" if config.arch == "rndf" else "")
    run = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(os.path.abspath(out)).name).strip("-.") or "run"
    return run if run.startswith(prefix + "-") else f"{prefix}-{run}"
