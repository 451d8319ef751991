"""The Python examples of README.md and docs/python_api.md run, so they cannot rot.

The README's "Python API" snippet runs as written, on the shipped image
``surfemb_core/assets/images/synth_000000.png`` with the embedded demo checkpoint, except for
the sizes below (fewer surface samples and hypotheses: the same code paths, a fraction of the
time). The blocks of docs/python_api.md are fragments of one session: they run in order in the
README snippet's namespace, with the few inputs a user brings (a second crop, a generator, the
next frame) made from the same image.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

#: (pattern, replacement): cheaper sizes, same calls
CHEAPER = [
    (r"\b75_000\b", "3_000"),
    (r"EstimatorConfig\(\)",
     "EstimatorConfig(n_samples=400, max_scored=80, refine_max_iter=5, refine_top_k=1)"),
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def python_blocks(path: Path, section: str | None = None) -> list[str]:
    """The ```python blocks of a Markdown file (of one ``## section`` when given)."""
    text = path.read_text(encoding="utf-8")
    if section is not None:
        start = text.index(f"## {section}\n")
        end = text.find("\n## ", start + 1)
        text = text[start:end if end > 0 else None]
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def _cheaper(code: str, used: set) -> str:
    for i, (pat, rep) in enumerate(CHEAPER):
        code, n = re.subn(pat, rep, code)
        if n:
            used.add(i)
    return code


@pytest.fixture(scope="module")
def readme_namespace():
    pytest.importorskip("torch")
    blocks = python_blocks(ROOT / "README.md", "Python API")
    assert len(blocks) == 1
    used: set = set()
    ns: dict = {"__name__": "readme_example"}
    cwd = os.getcwd()
    os.chdir(ROOT)  # the snippet's paths are relative to the repository root
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            exec(compile(_cheaper(blocks[0], used), "README.md:Python API", "exec"), ns)
    finally:
        os.chdir(cwd)
    ns["_printed"] = printed.getvalue()
    assert used == set(range(len(CHEAPER))), "a substitution no longer matches the README"
    return ns


def test_readme_snippet_runs_on_the_shipped_image(readme_namespace):
    from surfemb_core.pose import PoseEstimate

    ns = readme_namespace
    assert ns["rgb"].shape == (240, 320, 3) and ns["rgb"].dtype == np.uint8
    assert isinstance(ns["est"], PoseEstimate)
    assert ns["out"].queries.shape[1:3] == (224, 224)
    assert ns["_printed"].strip()                           # it printed the pose or why not


def test_python_api_examples_run(readme_namespace):
    import torch

    from surfemb_core.geometry.crop import inference_crop, warp_crop
    from surfemb_core.models.inference import infer_queries
    from surfemb_core.pose import CropObservation

    ns = dict(readme_namespace)
    meta, rgb, K, model, obj = ns["meta"], ns["rgb"], ns["K"], ns["model"], ns["obj"]
    # what a user brings to the fragments: the first crop's outputs, a second crop, a generator,
    # the next frame (the same image again)
    second = next(i for i in meta["instances"][1:] if i["obj_id"] == obj.obj_id)
    crop2 = inference_crop(second["box_xyxy"], K, res=224)
    out2 = infer_queries(model, warp_crop(rgb, crop2)[None], [obj.obj_id], tta=False)
    obs2 = CropObservation(mask_logits=out2.mask_logits[0], queries=out2.queries[0],
                           K_crop=crop2.K_crop)
    ns.update(mask_logits=ns["out"].mask_logits[0], queries=ns["out"].queries[0],
              obs1=ns["obs"], obs2=obs2, surface1=ns["surface"], surface2=ns["surface"],
              generator=torch.Generator().manual_seed(1), obs_next=ns["obs"],
              observations=[ns["obs"], obs2], surfaces=[ns["surface"], ns["surface"]])
    blocks = python_blocks(ROOT / "docs" / "python_api.md")
    assert len(blocks) >= 4
    used: set = set()
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        for i, code in enumerate(blocks):
            exec(compile(_cheaper(code, used), f"docs/python_api.md:block{i}", "exec"), ns)
    finally:
        os.chdir(cwd)
    assert len(ns["results"]) == 2
    assert ns["cov"].shape == (6, 6) and np.all(np.isfinite(ns["cov"]))
    assert ns["crop"].obs is not None                       # the synthetic oracle crop


@pytest.mark.parametrize("module", ["surfemb_core.io", "surfemb_core.geometry.rotations"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def _doc_value(v) -> str:
    """A default as the settings table of docs/python_api.md writes it."""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "(" + ", ".join(_doc_value(x) for x in v) + ")"
    if isinstance(v, float) and v.is_integer() and abs(v) >= 10:
        return f"{int(v):,}"
    if isinstance(v, int):
        return f"{v:,}"
    return repr(v)


def test_python_api_settings_table_matches_the_config():
    """Every EstimatorConfig field is in the settings table of docs/python_api.md, with the
    code's default (a changed default, or a new field, fails here until the table follows)."""
    import dataclasses
    import re

    from surfemb_core.pose import EstimatorConfig

    text = (ROOT / "docs" / "python_api.md").read_text()
    table = text.split("## Settings (`EstimatorConfig`", 1)[1].split("\n## ", 1)[0]
    documented = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        names = re.findall(r"`(\w+)`", cells[0])
        values = [v.strip().strip("`") for v in cells[1].split(" / ")]
        assert len(names) == len(values), line
        documented.update(zip(names, values))
    cfg = EstimatorConfig()
    for f in dataclasses.fields(cfg):
        assert f.name in documented, f"{f.name} is missing from the settings table"
        want = _doc_value(getattr(cfg, f.name))
        got = documented[f.name]
        assert got == want, f"{f.name}: the table says {got}, the code {want}"
