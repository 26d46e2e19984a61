#!/usr/bin/env python
"""Train unsupervised deep functional maps.

    python train.py                                   # configs/default.yaml: synthetic bodies, a few minutes on CPU
    python train.py --config configs/faust_r.yaml [--max-steps N] [--resume CKPT|auto] [--out runs/NAME]
                    [--seed S] [--set key=value ...]

Everything lives in :mod:`torchfmap.training.run`; this file only calls it.
"""
import sys
from pathlib import Path

from torchfmap.training.run import main

if __name__ == "__main__":
    sys.exit(main(default_config=Path(__file__).resolve().parent / "configs" / "default.yaml"))
