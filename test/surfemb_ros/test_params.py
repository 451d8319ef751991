"""surfemb_ros.params: the parameters mirror the core's configs; the doc table is current."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from surfemb_core.pipeline import PipelineConfig
from surfemb_core.pose import EstimatorConfig
from surfemb_ros import params as P

REPO = Path(__file__).resolve().parents[2]


def _as_param(v):
    return [float(x) for x in v] if isinstance(v, tuple) else v


def test_every_estimator_setting_is_a_parameter_with_the_core_default():
    """A new EstimatorConfig field shows up as estimator.<field> with the same default."""
    specs = {s.field: s for s in P.estimator_specs()}
    core = EstimatorConfig()
    assert set(specs) == {f.name for f in fields(EstimatorConfig)}
    for f in fields(EstimatorConfig):
        s = specs[f.name]
        assert s.name == f"estimator.{f.name}"
        assert s.default == _as_param(getattr(core, f.name)), f.name
        assert type(s.default) is type(_as_param(getattr(core, f.name))), f.name
        assert len(s.description) > 10, f.name


def test_every_pipeline_setting_is_a_parameter_with_the_core_default():
    specs = {s.field: s for s in P.pipeline_specs()}
    core = PipelineConfig()
    assert set(specs) == {f.name for f in fields(PipelineConfig)}
    for f in fields(PipelineConfig):
        assert specs[f.name].default == getattr(core, f.name), f.name


def test_defaults_give_the_core_defaults_back():
    pc, ec = P.configs_from_values({})
    assert pc == PipelineConfig() and ec == EstimatorConfig()
    pc, ec = P.configs_from_values({"estimator.gamma": 2, "crop_res": 64})
    assert ec.gamma == 2.0 and isinstance(ec.gamma, float) and pc.crop_res == 64


def test_names_are_unique_and_numbers_have_ranges():
    specs = P.all_specs()
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    for s in specs:
        if isinstance(s.default, (int, float)) and not isinstance(s.default, bool) \
                and s.field in P.ESTIMATOR_RANGES | P.PIPELINE_RANGES:
            lo, hi = s.range[:2]
            assert lo <= s.default <= hi, s.name
    # the ranges named in the table belong to real fields (no stale entries)
    assert set(P.ESTIMATOR_RANGES) <= {f.name for f in fields(EstimatorConfig)}
    assert set(P.PIPELINE_RANGES) <= {f.name for f in fields(PipelineConfig)}


def test_descriptors_carry_ranges_and_read_only():
    pytest.importorskip("rcl_interfaces.msg")
    by = {s.name: s for s in P.all_specs()}
    d = P.descriptor(by["estimator.gamma"])
    assert d.floating_point_range[0].from_value == 1e-3 and d.description
    d = P.descriptor(by["crop_res"])
    assert (d.integer_range[0].from_value, d.integer_range[0].step) == (32, 32)
    assert P.descriptor(by["device"]).read_only
    assert not P.descriptor(by["estimator.n_samples"]).read_only


def test_docs_parameter_table_is_generated_from_the_declarations():
    """docs/node.md's table equals the declarations (after a change: the --update-doc command)."""
    text = (REPO / "docs" / "node.md").read_text()
    block = P.doc_block(text)
    assert block is not None, "docs/node.md lost its generated parameter block"
    assert block == P.markdown_table(), (
        "docs/node.md is out of date: run `python -m surfemb_ros.params --update-doc`")


def test_shipped_params_file_names_declared_parameters():
    import yaml

    doc = yaml.safe_load((REPO / "config" / "surfemb_node.yaml").read_text())
    values = doc["/**/surfemb_node"]["ros__parameters"]
    names = {s.name for s in P.all_specs()}
    assert set(values) <= names, set(values) - names
    assert values["autostart"] is True and values["objects_file"] == ""
    P.configs_from_values(values)  # valid for the core
