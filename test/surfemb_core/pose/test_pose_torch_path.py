"""The estimator's torch path, the one CUDA runs, against the CPU's compiled path.

On the CPU the estimator runs its hot loops as compiled kernels (``kernels.py``) and the
refinement objective on NumPy views; on a GPU every stage is torch. The first tests switch every
kernel and the NumPy objective off and run the whole estimator on the CPU, so the code a GPU
runs is exercised on every machine. The ``gpu`` tests run the same checks on CUDA (deselected by
default, skipped without a device; ``python -m pytest -m gpu test/surfemb_core/pose``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import surfemb_core
from surfemb_core.errors import RenderError
from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import rotation_angle
from surfemb_core.objects.model import load_bop_models
from surfemb_core.objects.sampling import even_surface_samples
from surfemb_core.pose import (
    EstimatorConfig,
    PoseEstimator,
    distributions,
    outline,
    refine,
    scoring,
)
from surfemb_core.pose.estimator import crop_generators
from surfemb_core.pose.synthetic import fourier_key_fn, make_oracle_crop, oracle_surface

ASSETS = Path(surfemb_core.__file__).parent / "assets" / "objects"
# small enough for seconds, and every stage on: sampling in chunks with the stopping rule,
# two candidates explored (so the re-scoring runs), the polish, the half-pixel outline
# The outline term (surfemb_core.pose.outline, on by default) is the same NumPy code on both
# paths; with it on, BFGS's endpoint on a failed line search turns the float32 / float64
# differences of the correspondence objective into up to 1.4 deg, so the paths are compared
# without it, and test_torch_path_with_the_outline_term_stays_on_target runs it on torch.
CFG = EstimatorConfig(n_samples=1_200, max_scored=150, refine_max_iter=40, refine_top_k=2,
                      refine_explore_iter=20, refine_max_points=3_000, refine_outline=0.0,
                      refine_outline_explore=0.0)  # fmt: skip


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread_module):
    """The test machine is shared: small torch ops on 2 contended threads spin for ages."""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The mug with oracle keys, and three sharp crops of it."""
    obj = load_bop_models(ASSETS)[1]
    ss = even_surface_samples(obj, 8_000, cache_dir=tmp_path_factory.mktemp("samples"))
    key_fn = fourier_key_fn(12, 1.0, seed=0)
    surface = oracle_surface(ss.points, ss.normals, obj.diameter, key_fn, obj.normalize)
    try:
        from surfemb_core.render.renderer import Renderer

        renderer = Renderer()

        def render(K, pose, res):
            r = renderer.render_object(obj, K, pose, res, res)
            return r.coords, r.mask, r.depth

        render(np.array([[300.0, 0, 111.5], [0, 300, 111.5], [0, 0, 1]]),
               Pose(np.eye(3), np.array([0, 0, 600.0])), 224)  # fmt: skip
    except (ImportError, RenderError):  # no GL here: point z-buffer of the samples
        render = None
    rng = np.random.default_rng(11)
    crops = [
        make_oracle_crop(rng, ss.points, ss.normals, obj.diameter, key_fn, obj.normalize,
                         render=render)
        for _ in range(3)
    ]  # fmt: skip
    return obj, surface, crops


@pytest.fixture
def torch_path(monkeypatch):
    """Every compiled kernel off, and the refinement objective on torch tensors (CUDA's)."""
    for module, name in (
        (distributions, "exp_sums_kernel"), (distributions, "sample_in_blocks_kernel"),
        (refine, "visible_points_kernel"), (refine, "refine_sums"),
        (scoring, "zbuffer_indices_kernel"), (scoring, "corr_scores_kernel"),
        (outline, "best_offset_kernel"), (outline, "outline_sums_kernel"),
    ):  # fmt: skip
        monkeypatch.setattr(module, name, None)
    post_init = refine.RefineProblem.__post_init__

    def torch_objective(self) -> None:
        post_init(self)
        object.__setattr__(self, "_np", None)
        object.__setattr__(self, "_kernel", None)

    monkeypatch.setattr(refine.RefineProblem, "__post_init__", torch_objective)


def _estimates(est, crops, surface):
    gens = crop_generators(torch.Generator().manual_seed(5), len(crops))
    return [est.estimate(c.obs, surface, g) for c, g in zip(crops, gens)]


def _assert_batch_is_sequential(est, crops, surface) -> None:
    """``est.estimate_batch`` gives each crop ``est.estimate``'s hypotheses and pose, bit for
    bit, with the generators ``crop_generators`` splits from the same seed."""
    seq = _estimates(est, crops, surface)
    bat = est.estimate_batch([c.obs for c in crops], [surface] * len(crops),
                             torch.Generator().manual_seed(5))  # fmt: skip
    for a, b in zip(seq, bat):
        np.testing.assert_array_equal(a.hypotheses.score, b.hypotheses.score)
        np.testing.assert_array_equal(a.pose.R_cam_obj, b.pose.R_cam_obj)
        np.testing.assert_array_equal(a.pose.t_cam_obj, b.pose.t_cam_obj)


def _close(a, b, diameter: float) -> None:
    """The same estimate up to float rounding: the same pose within 0.5 deg and 0.5 % of the
    diameter (the paths draw the same keys and solve the same P3P; BFGS then amplifies the
    last bits a little), and both refined."""
    assert a.pose is not None and b.pose is not None, (a.failure, b.failure)
    assert a.refined and b.refined
    assert np.degrees(rotation_angle(a.pose.R_cam_obj.T @ b.pose.R_cam_obj)) < 0.5
    assert np.linalg.norm(a.pose.t_cam_obj - b.pose.t_cam_obj) < 0.005 * diameter


def _ok(r, crop, verts: np.ndarray, diameter: float) -> bool:
    err = np.linalg.norm(r.pose.transform(verts) - crop.pose.transform(verts), axis=1).max()
    return bool(err < 0.1 * diameter)


@pytest.fixture(scope="module")
def compiled(scene):
    """The CPU's compiled path on the three crops."""
    obj, surface, crops = scene
    return _estimates(PoseEstimator(CFG), crops, surface)


def test_torch_path_gives_the_compiled_paths_estimates(scene, compiled, torch_path):
    obj, surface, crops = scene
    got = _estimates(PoseEstimator(CFG), crops, surface)
    verts = np.asarray(obj.mesh.vertices)
    for a, b, c in zip(compiled, got, crops):
        _close(a, b, obj.diameter)
        assert _ok(b, c, verts, obj.diameter)
        assert b.hypotheses.n_sampled == a.hypotheses.n_sampled


def test_torch_path_with_the_outline_term_stays_on_target(scene, torch_path):
    """With the outline term on (3.0 in the polish, 0.3 in the rounds), the torch path's
    estimates are within 0.1 d of the truth, as the compiled path's are without it (the same
    crops in the test above)."""
    obj, surface, crops = scene
    cfg = dataclasses.replace(CFG, refine_outline=3.0, refine_outline_explore=0.3)
    verts = np.asarray(obj.mesh.vertices)
    for b, c in zip(_estimates(PoseEstimator(cfg), crops, surface), crops):
        assert b.pose is not None and b.refined
        assert _ok(b, c, verts, obj.diameter)


def test_torch_path_batch_is_bit_identical_to_estimate(scene, torch_path):
    """``estimate_batch`` keeps each crop's result bit-identical to ``estimate`` on the torch
    path too (one worker: the crops' sampling loops in lockstep, P3P batched across them)."""
    _, surface, crops = scene
    _assert_batch_is_sequential(PoseEstimator(dataclasses.replace(CFG, batch_workers=1)),
                                crops, surface)  # fmt: skip


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_gives_the_cpus_estimates(scene, compiled):
    obj, surface, crops = scene
    got = _estimates(PoseEstimator(CFG, device="cuda"), crops, surface)
    verts = np.asarray(obj.mesh.vertices)
    for a, b, c in zip(compiled, got, crops):
        assert b.pose is not None and _ok(b, c, verts, obj.diameter), b.failure
        # float32 on the GPU sums in another order: the same basin, not the same bits
        assert np.degrees(rotation_angle(a.pose.R_cam_obj.T @ b.pose.R_cam_obj)) < 2.0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_batch_is_bit_identical_to_estimate(scene):
    _, surface, crops = scene
    _assert_batch_is_sequential(PoseEstimator(CFG, device="cuda"), crops, surface)
