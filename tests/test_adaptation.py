"""Test-time adaptation: the stopping rule, the kept weights, and the matcher's choice."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap.adaptation import adapt, map_score
from torchfmap.data.synthetic import articulated_body
from torchfmap.features import network_side
from torchfmap.prepared import PreparedShape
from torchfmap.training.module import FMapModule


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    model = FMapModule(k_eig=24, width=16, n_blocks=2, out_channels=32, k=12, n_soft=200).eval()
    shapes = [PreparedShape(articulated_body(resolution=1, seed=s, name=f"b{s}"), cache=False) for s in (3, 4)]
    x, y = (network_side(s, "xyz", 0, 24, dtype=torch.float32) for s in shapes)
    return model, x, y


def test_adapt_keeps_the_best_scoring_weights_and_leaves_the_model_alone(pair):
    model, x, y = pair
    map_score(model, x, y)  # DiffusionNet clamps its diffusion times in place on its first forward
    before = {k: v.clone() for k, v in model.state_dict().items()}
    res = adapt(model, x, y, steps=8, lr=1e-2, patience=8)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert len(res.history) == res.steps + 1 and res.history[0] == pytest.approx(res.score_before)
    assert res.score_after == pytest.approx(min(res.history)) and res.score_after <= res.score_before
    assert res.history[res.best_step] == pytest.approx(res.score_after)
    if res.improved:
        assert res.net is not model and res.best_step > 0
        assert map_score(res.net, x, y) == pytest.approx(res.score_after, rel=1e-5)
    else:
        assert res.net is model and res.best_step == 0


def test_adapt_stops_when_the_score_stops_improving(pair):
    model, x, y = pair
    res = adapt(model, x, y, steps=50, lr=0.0, patience=3)  # lr 0: the weights, hence the score, never change
    assert not res.improved and res.net is model and res.steps == 3
    assert np.allclose(res.history, res.history[0])
    with pytest.raises(ValueError, match="steps >= 1"):
        adapt(model, x, y, steps=0)


def test_match_keeps_the_map_that_scores_best(pair):
    from torchfmap.matching import match_with_model

    model, _, _ = pair
    src = articulated_body(resolution=1, seed=3, name="src")
    tgt = articulated_body(resolution=1, seed=4, name="tgt")
    res = match_with_model(src, tgt, model, finetune_steps=6, finetune_lr=1e-2, k_final=30)
    assert res.method in ("model", "adapted")
    if res.scores:  # adaptation gave a candidate: the kept one is the lower score
        assert set(res.scores) == {"model", "adapted"}
        assert (res.method == "adapted") == (res.scores["adapted"] < res.scores["model"])
