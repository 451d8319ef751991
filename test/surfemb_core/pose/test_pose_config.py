"""EstimatorConfig: SPEC defaults and validation."""

import dataclasses

import pytest

from surfemb_core.errors import ConfigError
from surfemb_core.pose import EstimatorConfig


def test_defaults_follow_spec():
    c = EstimatorConfig()
    assert c.gamma == 1.5 and c.n_samples == 10_000 and c.max_scored == 1_000
    assert c.downsample == 3 and c.mask_max_pool == 3 and c.min_span == 0.1
    assert c.depth_range == (20.0, 0.5) and c.prune_facing and c.refine


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        EstimatorConfig().gamma = 2.0


@pytest.mark.parametrize(
    "kw",
    [
        {"gamma": 0.0},
        {"gamma": -1.0},
        {"gamma": float("nan")},
        {"gamma": "1.5"},
        {"n_samples": 0},
        {"n_samples": 10.5},
        {"max_scored": 0},
        {"downsample": 0},
        {"mask_max_pool": 2},
        {"min_span": 1.5},
        {"depth_range": (0.5, 20.0)},
        {"depth_range": (20.0,)},
        {"refine": 1},
        {"refine_max_iter": -1},
        {"depth_keep": 0.0},
        {"min_mask_prob": 1.0},
        {"refine_select": "best"},
        {"refine_select": 1},
        {"refine_top_k": 0},
        {"hypothesis_keys": -1},
        {"prior_n_samples": 0},
        {"batch_workers": 0},
    ],
)
def test_invalid_values_raise(kw):
    with pytest.raises(ConfigError):
        EstimatorConfig(**kw)


def test_fast_is_valid():
    f = EstimatorConfig.fast()
    assert f.n_samples < EstimatorConfig().n_samples


def test_authors_configuration():
    a = EstimatorConfig.authors()
    assert a.score_all and a.refine_top_k == 1 and a.hypothesis_keys == 0
    assert not a.span_of_mask and not a.small_object_window
    assert (a.gamma, a.n_samples, a.max_scored) == (1.5, 10_000, 1_000)
    assert EstimatorConfig.authors(n_samples=10).n_samples == 10


def test_one_thread_by_default():
    assert EstimatorConfig().num_threads == 1
