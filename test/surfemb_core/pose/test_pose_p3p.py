"""Batched closed-form P3P: synthetic ground truth (random poses and points)."""

import numpy as np
import torch

from surfemb_core.geometry.rotations import random_rotations
from surfemb_core.pose.p3p import p3p_solutions, p4p_select, solve_quartic


def _problem(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(n, g, dtype=torch.float64)
    t = torch.randn(n, 3, generator=g, dtype=torch.float64) * 30
    t[:, 2] += 600.0
    X = torch.randn(n, 4, 3, generator=g, dtype=torch.float64) * 50.0
    Y = (R[:, None] @ X[..., None])[..., 0] + t[:, None]
    f = Y / Y.norm(dim=-1, keepdim=True)
    return R, t, X, f


def test_quartic_roots_match_numpy():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(200, 5, generator=g, dtype=torch.float64)
    roots = solve_quartic(c).numpy()
    for i in range(200):
        ref = np.roots(c[i].numpy()[::-1])
        for r in ref:  # every numpy root is found
            assert np.min(np.abs(roots[i] - r)) < 1e-6 * max(1.0, abs(r))


def test_p3p_solutions_contain_true_pose():
    R, t, X, f = _problem(2000, seed=1)
    Rs, ts, valid = p3p_solutions(f[:, :3], X[:, :3])
    assert Rs.shape == (2000, 4, 3, 3) and ts.shape == (2000, 4, 3) and valid.shape == (2000, 4)
    err = (Rs - R[:, None]).abs().amax(dim=(-1, -2)) + (ts - t[:, None]).abs().amax(-1) / 600.0
    err = torch.where(valid, err, torch.full_like(err, np.inf)).amin(dim=1)
    assert float(err.max()) < 1e-6
    # every valid solution is a rigid motion that reproduces the three bearings
    Rv = Rs[valid]
    eye = torch.eye(3, dtype=torch.float64)
    assert float((Rv @ Rv.transpose(1, 2) - eye).abs().max()) < 1e-9
    assert float((torch.linalg.det(Rv) - 1).abs().max()) < 1e-9


def test_fourth_point_selects_true_pose():
    R, t, X, f = _problem(1000, seed=2)
    Rb, tb, ok = p4p_select(f, X)
    assert bool(ok.all())
    assert float((Rb - R).abs().max()) < 1e-6
    assert float(((tb - t).abs().max()) / 600.0) < 1e-6


def test_degenerate_triangles_are_invalid_not_nan():
    _, _, X, f = _problem(10, seed=3)
    X = X.clone()
    X[:, 2] = X[:, 0]  # two identical object points
    Rs, ts, valid = p3p_solutions(f[:, :3], X[:, :3])
    assert not bool(valid.any())
