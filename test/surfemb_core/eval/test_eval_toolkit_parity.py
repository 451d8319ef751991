"""The BOP19 evaluation against figures computed once by the official BOP toolkit.

The fixture (``toolkit_parity/``) is a BOP test split in the toolkit's ``lmo`` layout with
three 640 x 480 images, three objects each (the demo's mug, drill and rotationally symmetric
can; one image with an occluding plane), depth rendered by the toolkit's own renderer, and one
perturbed estimate per instance, with errors that straddle the thresholds. ``reference.json``
holds ``eval_bop19_pose.py``'s scores on it; ``toolkit_parity/make_reference.py`` says how it
was made. Before the VSD renders moved to the toolkit's pixel centres, AR_VSD here was 0.3933
against the toolkit's 0.3911.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from surfemb_core.bop.dataset import BopDataset
from surfemb_core.bop.results import read_results_csv
from surfemb_core.eval.evaluate import EvalConfig, evaluate_results
from surfemb_core.objects import load_bop_models

HERE = Path(__file__).resolve().parent / "toolkit_parity"
ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"
ID_MAP = {1: 1, 2: 5, 3: 6}  # project id -> the fixture's lmo id


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("toolkit_parity") / "lmo"
    shutil.copytree(HERE / "data" / "lmo", root)
    models = root / "models_eval"
    models.mkdir(exist_ok=True)
    info_src = json.loads((ASSETS / "models_info.json").read_text())
    info = {}
    for src, dst in ID_MAP.items():
        shutil.copy(ASSETS / f"obj_{src:06d}.ply", models / f"obj_{dst:06d}.ply")
        info[str(dst)] = info_src[str(src)]
    (models / "models_info.json").write_text(json.dumps(info))
    ds = BopDataset(root, models_subdir="models_eval")
    objects = load_bop_models(models)
    results = read_results_csv(HERE / "data" / "results" / "surfemb_lmo-test.csv")
    return evaluate_results(ds.split("test"), objects, results, targets=ds.test_targets(),
                            config=EvalConfig(metrics=("vsd", "mssd", "mspd")))


@pytest.fixture(scope="module")
def reference():
    return json.loads((HERE / "reference.json").read_text())


@pytest.mark.parametrize("name", ["vsd", "mssd", "mspd"])
def test_average_recall_equals_the_toolkit(report, reference, name):
    want = reference["summary"][f"bop19_average_recall_{name}"]
    assert report.ar(name) == pytest.approx(want, abs=1e-12)


def test_bop19_ar_equals_the_toolkit(report, reference):
    ar = np.mean([report.ar(n) for n in ("vsd", "mssd", "mspd")])
    assert ar == pytest.approx(reference["summary"]["bop19_average_recall"], abs=1e-12)


@pytest.mark.parametrize("name", ["mssd", "mspd"])
def test_recall_per_threshold_equals_the_toolkit(report, reference, name):
    curve = report.curves[name]
    want = reference["recall"][name]
    ths = sorted(want, key=float)
    assert len(ths) == curve.thresholds.size
    np.testing.assert_allclose(curve.recall[0], [want[t] for t in ths], atol=1e-12)


def test_vsd_recall_per_tau_and_threshold_equals_the_toolkit(report, reference):
    curve = report.curves["vsd"]
    taus = sorted((k for k in reference["recall"] if k.startswith("vsd@")),
                  key=lambda k: float(k.split("=")[1]))
    assert len(taus) == curve.variants.size
    for i, key in enumerate(taus):
        want = reference["recall"][key]
        ths = sorted(want, key=float)
        np.testing.assert_allclose(curve.recall[i], [want[t] for t in ths], atol=1e-12,
                                   err_msg=key)
