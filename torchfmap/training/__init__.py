"""Unsupervised training of deep functional maps with Lightning (ULRSSM-style).

- :class:`PairDataModule`: shape pairs with precomputed, cached operators (``datamodule``).
- :class:`FMapModule`: feature network + regularised functional maps + unsupervised losses (``module``).
- :func:`fit`, :func:`load_config`: the run behind ``train.py`` (``run``).
"""
from .callbacks import TrainingReport
from .datamodule import PairDataModule, PairDataset, collate_pair, input_channels, input_features, wks_features
from .module import FMapModule, build_network
from .run import apply_overrides, fit, load_config

__all__ = [
    "PairDataModule", "PairDataset", "collate_pair", "input_channels", "input_features", "wks_features",
    "FMapModule", "build_network", "TrainingReport", "fit", "load_config", "apply_overrides",
]
