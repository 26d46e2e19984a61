"""Unsupervised training of deep functional maps with Lightning (ULRSSM-style).

- :class:`PairDataModule`: shape pairs with precomputed, cached operators (``datamodule``).
- :class:`FMapModule`: :class:`~torchfmap.nn.FMapNet` with its optimiser and steps (``module``).
- :func:`fit`, :func:`load_config`: the run behind ``train.py`` (``run``).
"""
from .callbacks import TrainingReport
from .datamodule import PairDataModule, PairDataset, collate_pair
from .module import FMapModule
from .run import apply_overrides, fit, load_config

__all__ = ["PairDataModule", "PairDataset", "collate_pair", "FMapModule", "TrainingReport", "fit", "load_config",
           "apply_overrides"]
