"""Brute-force references for the estimator's sampling and scoring (issue 11).

Tiny problems whose answer is computed here by the definitions of SPEC section 4, written as
plain loops over a 6 x 6 pixel x 50 point table:

* the correspondence sampler draws pairs ``(u, c)`` with probability proportional to
  ``(Pr(u) p(c|u))^gamma`` (chi-square test of 200,000 draws, directly and through
  ``PoseEstimator``);
* ``s_M`` and ``s_C`` of every scored hypothesis equal the hand-computed sums (nearest point
  per pixel, 3 x 3 max-pooled log-probabilities);
* on a soft, blurred oracle of a sphere with asymmetric keys every rotation has the same
  silhouette, so only the correspondence score identifies the rotation: correct scoring picks
  the right pose, the mask score alone does not.

Mutation check (each mutation made in a copy of the tree, these four tests run, failures):

* ``s_C`` forced to 0 (in ``scoring.corr_scores`` or where the estimator calls it):
  ``test_scores_match_hand_computed_sums``, ``test_only_correct_scoring_picks_...``;
* sign of the mask term in sampling flipped (``CorrespondenceSampler``'s pixel weights, or the
  log-probabilities the estimator passes it): ``test_estimator_samples_...`` and
  ``test_only_correct_scoring_...``, plus ``test_sampler_draws_...`` for the sampler's own;
* uniform pixel weights in sampling: ``test_sampler_draws_...``, ``test_estimator_samples_...``,
  ``test_only_correct_scoring_...``;
* also caught: gamma dropped from the mask term (the three sampling-sensitive tests), no
  3 x 3 max-pool in ``s_C``, object/background swapped in ``s_M``, ``s_C / log 2`` instead of
  ``/ log |S|`` (``test_scores_match_hand_computed_sums``, the last two also the sphere test).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

from surfemb_core.geometry.pose import Pose
from surfemb_core.pose import CropObservation, EstimatorConfig, ObjectSurface, PoseEstimator
from surfemb_core.pose import hypotheses as hyp_mod
from surfemb_core.pose.distributions import augment_keys, normalisers
from surfemb_core.pose.hypotheses import CorrespondenceSampler
from surfemb_core.pose.synthetic import fourier_key_fn

pytestmark = pytest.mark.usefixtures("one_torch_thread")

GAMMA = 1.5


# ------------------------------------------------------------------ a sphere, rendered exactly
def fibonacci_sphere(n: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) evenly spread points on a sphere of ``radius`` mm and their outward normals."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z**2)
    nrm = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return radius * nrm, nrm


def sphere_crop(
    rng: np.random.Generator,
    res: int,
    f: float,
    z: float,
    radius: float,
    key_fn,
    query_scale: float,
    noise: float,
    blur_px: float,
    mask_logit: float,
    mask_blur_px: float,
    rotation: np.ndarray | None = None,
) -> tuple[CropObservation, Pose]:
    """An oracle crop of a sphere centred on the object origin, by exact ray casting.

    Queries: ``query_scale * key_fn(x_obj / radius)`` at the pixel's ray hit, zero elsewhere,
    blurred spatially (Gaussian, ``blur_px``), plus Gaussian noise (std ``noise`` per
    dimension); mask logits ``+-mask_logit`` blurred by ``mask_blur_px``.
    """
    R = Rotation.random(random_state=rng).as_matrix() if rotation is None else rotation
    c = (res - 1) / 2.0
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    t = np.array([0.0, 0.0, z])
    uu, vv = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64))
    d = np.stack([(uu - c) / f, (vv - c) / f, np.ones_like(uu)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ t  # ray . centre
    disc = b**2 - (t @ t - radius**2)
    hit = disc > 0
    s = b - np.sqrt(np.where(hit, disc, 0.0))
    x_cam = d * s[..., None]
    x_obj = (x_cam - t) @ R  # R^T (x - t), row vectors
    e = key_fn(np.zeros((1, 3))).shape[1]
    q = np.zeros((res, res, e))
    q[hit] = query_scale * key_fn(x_obj[hit] / radius)
    if blur_px > 0:
        q = gaussian_filter(q, sigma=(blur_px, blur_px, 0))
    q += rng.normal(0.0, noise, size=q.shape)
    m = np.where(hit, mask_logit, -mask_logit).astype(np.float64)
    if mask_blur_px > 0:
        m = gaussian_filter(m, sigma=mask_blur_px)
    obs = CropObservation(m.astype(np.float32), q.astype(np.float32), K)
    return obs, Pose(R, t)


def sphere_surface(n: int, radius: float, key_fn) -> ObjectSurface:
    pts, nrm = fibonacci_sphere(n, radius)
    return ObjectSurface(
        points=pts.astype(np.float32),
        normals=nrm.astype(np.float32),
        keys=key_fn(pts / radius),
        diameter=2 * radius,
    )


KEY_FN = fourier_key_fn(12, 1.0, seed=3)


@pytest.fixture(scope="module")
def tiny():
    """A 6 x 6 crop of a 50-point sphere, soft queries and a soft mask (downsample 1)."""
    rng = np.random.default_rng(11)
    surface = sphere_surface(50, 40.0, KEY_FN)
    obs, pose = sphere_crop(
        rng, res=6, f=25.0, z=500.0, radius=40.0, key_fn=KEY_FN, query_scale=3.0, noise=0.3,
        blur_px=0.0, mask_logit=5.0, mask_blur_px=0.8,
    )  # fmt: skip
    return obs, surface, pose


# ------------------------------------------------------------------ brute-force definitions
def brute_table(obs: CropObservation, surface: ObjectSurface):
    """log Pr(u) (P,), log p(c|u) (P, M) and lse (P,) by the definitions, float64."""
    q = np.asarray(obs.queries, dtype=np.float64).reshape(-1, surface.emb_dim)
    k = np.asarray(surface.keys, dtype=np.float64)
    logits = q @ k.T  # (P, M)
    lse = np.array([math.log(sum(math.exp(v) for v in row)) for row in logits])
    log_p = logits - lse[:, None]
    m = np.asarray(obs.mask_logits, dtype=np.float64).reshape(-1)
    log_pr = -np.log1p(np.exp(-m))  # log sigmoid
    return log_pr, log_p, lse


def brute_pair_probabilities(obs, surface, gamma, min_mask_prob):
    """(P, M) probabilities ∝ (Pr(u) p(c|u))^gamma over pixels with Pr(u) >= min_mask_prob."""
    log_pr, log_p, _ = brute_table(obs, surface)
    w = np.exp(gamma * (log_pr[:, None] + log_p))
    w[np.exp(log_pr) < min_mask_prob] = 0.0
    return w / w.sum()


def chi_square_p(counts: np.ndarray, probs: np.ndarray) -> float:
    """p-value of observed counts against probabilities; cells expected < 5 are pooled."""
    n = counts.sum()
    exp = probs.reshape(-1) * n
    obs = counts.reshape(-1).astype(np.float64)
    if np.any((exp == 0) & (obs > 0)):
        return 0.0
    big = exp >= 5
    f_obs = np.append(obs[big], obs[~big].sum())
    f_exp = np.append(exp[big], exp[~big].sum())
    if f_exp[-1] < 5:  # the pool itself too small: merge it into the smallest large cell
        j = int(np.argmin(f_exp[:-1]))
        f_obs[j] += f_obs[-1]
        f_exp[j] += f_exp[-1]
        f_obs, f_exp = f_obs[:-1], f_exp[:-1]
    return float(scipy.stats.chisquare(f_obs, f_exp).pvalue)


def brute_scores(obs, surface, R, t, pool=3):
    """``s_M`` and ``s_C`` of one pose by loops (downsample 1, all surface points)."""
    h, w = obs.height, obs.width
    K = np.asarray(obs.K_crop)
    pts = np.asarray(surface.points, dtype=np.float64)
    log_pr, log_p, _ = brute_table(obs, surface)
    m = np.asarray(obs.mask_logits, dtype=np.float64)
    log_pos = (-np.log1p(np.exp(-m))).reshape(h, w)
    log_neg = (-np.log1p(np.exp(m))).reshape(h, w)
    log_p = log_p.reshape(h, w, -1)
    r = pool // 2
    # nearest point per pixel, pixel = round half up (OpenCV centres at integers)
    near = {}
    for i, x in enumerate(pts @ R.T + t):
        if x[2] <= 0:
            continue
        u = math.floor(K[0, 0] * x[0] / x[2] + K[0, 1] * x[1] / x[2] + K[0, 2] + 0.5)
        v = math.floor(K[1, 1] * x[1] / x[2] + K[1, 2] + 0.5)
        if 0 <= u < w and 0 <= v < h and ((v, u) not in near or x[2] < near[(v, u)][0]):
            near[(v, u)] = (x[2], i)

    def pooled(img, v, u):
        return max(
            img[y, x]
            for y in range(v - r, v + r + 1)
            for x in range(u - r, u + r + 1)
            if 0 <= y < h and 0 <= x < w
        )

    s_m = 0.0
    for v in range(h):
        for u in range(w):
            s_m += pooled(log_pos, v, u) if (v, u) in near else pooled(log_neg, v, u)
    s_m /= h * w
    if not near:
        return s_m, -math.inf
    s_c = 0.0
    for (v, u), (_, i) in near.items():
        s_c += min(0.0, pooled(log_p[:, :, i], v, u))
    return s_m, s_c / len(near)


# ------------------------------------------------------------------ sampling
def test_sampler_draws_match_sharpened_table():
    """``CorrespondenceSampler`` against ``(Pr(u) p(c|u))^gamma`` on a 36 x 50 table."""
    g = torch.Generator().manual_seed(0)
    P, M, E = 36, 50, 6
    queries = torch.randn(P, E, generator=g) * 1.5
    keys = torch.randn(M, E, generator=g)
    mask = torch.rand(P, generator=g) * 8 - 5  # logits in [-5, 3]: Pr(u) from 0.007 to 0.95
    keys_aug = augment_keys(keys)
    lse, block_log = normalisers(queries, keys_aug, GAMMA)
    sampler = CorrespondenceSampler(F.logsigmoid(mask), queries, lse, block_log, keys_aug, GAMMA)
    n = 200_000
    rows, pts = sampler.draw(n, torch.Generator().manual_seed(1))
    assert int(pts.max()) < M  # padded keys are never drawn
    counts = np.zeros((P, M))
    np.add.at(counts, (rows.numpy(), pts.numpy()), 1)

    q, k, m = queries.double().numpy(), keys.double().numpy(), mask.double().numpy()
    log_p = q @ k.T
    log_p -= np.log(np.exp(log_p).sum(axis=1, keepdims=True))
    log_pr = -np.log1p(np.exp(-m))

    def table(gamma, sign=1.0, uniform_pixels=False):
        w = np.exp(gamma * (sign * log_pr[:, None] + log_p))
        if uniform_pixels:
            w /= w.sum(axis=1, keepdims=True)
        return w / w.sum()

    assert chi_square_p(counts, table(GAMMA)) > 1e-3
    # the test has the power to see the errors it guards against
    assert chi_square_p(counts, table(1.0)) < 1e-12
    assert chi_square_p(counts, table(GAMMA, sign=-1.0)) < 1e-12
    assert chi_square_p(counts, table(GAMMA, uniform_pixels=True)) < 1e-12
    # the pixel marginal alone, too (coarser, independent of the key draw)
    assert chi_square_p(counts.sum(axis=1), table(GAMMA).sum(axis=1)) > 1e-3


def test_estimator_samples_from_the_sharpened_table(tiny, monkeypatch):
    """The draws the estimator makes on a 6 x 6 crop x 50 points, against the brute force."""
    obs, surface, _ = tiny
    seen = []
    original = CorrespondenceSampler.draw

    def recording_draw(self, n, generator):
        rows, pts = original(self, n, generator)
        seen.append((self.queries[rows].clone(), pts.clone()))
        return rows, pts

    monkeypatch.setattr(hyp_mod.CorrespondenceSampler, "draw", recording_draw)
    cfg = EstimatorConfig(
        downsample=1, n_samples=50_000, sampling_chunk=0, max_scored=1, refine=False
    )
    PoseEstimator(cfg).estimate(obs, surface, torch.Generator().manual_seed(0))
    assert seen, "the estimator did not sample through CorrespondenceSampler.draw"
    q_img = torch.as_tensor(obs.queries).reshape(-1, surface.emb_dim)
    counts = np.zeros((36, 50))
    n = 0
    for q_rows, pts in seen:
        # identify each drawn pixel by its (unique) query vector
        pix = torch.cdist(q_rows.double(), q_img.double()).argmin(dim=1)
        np.add.at(counts, (pix.numpy(), pts.numpy()), 1)
        n += pts.numel()
    assert n >= 200_000
    probs = brute_pair_probabilities(obs, surface, GAMMA, cfg.min_mask_prob)
    m = np.asarray(obs.mask_logits).reshape(-1)
    assert (1 / (1 + np.exp(-m)) < cfg.min_mask_prob).sum() >= 4  # some pixels excluded
    assert counts[probs.sum(axis=1) == 0].sum() == 0
    assert chi_square_p(counts, probs) > 1e-3
    flipped = brute_pair_probabilities(
        CropObservation(-np.asarray(obs.mask_logits), obs.queries, obs.K_crop), surface,
        GAMMA, 0.0,
    )  # fmt: skip
    assert chi_square_p(counts, flipped) < 1e-12


# ------------------------------------------------------------------ scoring
def test_scores_match_hand_computed_sums(tiny):
    """Every hypothesis' ``s_M``, ``s_C`` and total score equal the sums by their definitions."""
    obs, surface, _ = tiny
    cfg = EstimatorConfig(
        downsample=1, n_samples=3_000, max_scored=60, refine=False, score_all=True
    )
    res = PoseEstimator(cfg).estimate(obs, surface, torch.Generator().manual_seed(0))
    h = res.hypotheses
    assert len(h) >= 20, res.failure
    checked = 0
    for i in range(len(h)):
        s_m, s_c = brute_scores(obs, surface, h.R_cam_obj[i], h.t_cam_obj[i])
        assert h.mask_score[i] == pytest.approx(s_m, abs=1e-5)
        if math.isinf(s_c):
            assert h.score[i] == -math.inf
            continue
        assert h.corr_score[i] == pytest.approx(s_c, abs=1e-4)
        assert h.score[i] == pytest.approx(s_m / math.log(2) + s_c / math.log(50), abs=1e-4)
        checked += 1
    assert checked >= 20
    # the hypotheses are not all alike: the sums are exercised on different masks
    assert np.ptp(h.corr_score[np.isfinite(h.corr_score)]) > 0.1


def _rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1 @ R2.T) - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def test_only_correct_scoring_picks_the_right_rotation_of_a_sphere():
    """Soft, blurred oracle: a sphere's silhouette is the same for every rotation.

    ``s_M`` cannot tell the rotations apart (it prefers the hypotheses whose translation fits
    best, which correlates with the rotation only loosely); ``s_C`` can. Over 16 crops the best
    total score must be the right rotation (within 15 degrees) at least 13 times, and at least
    3 times more often than the best mask score alone (measured 15 and 10, 14 and 9, 16 and 11
    with the crop seeds 5, 6, 7: the mask alone is right only by the translation's luck).
    """
    radius = 50.0
    surface = sphere_surface(3_000, radius, KEY_FN)
    rng = np.random.default_rng(5)
    cfg = EstimatorConfig(n_samples=1_500, max_scored=200, refine=False, score_all=True)
    est = PoseEstimator(cfg)
    right_total = right_mask = 0
    n = 16
    for i in range(n):
        obs, pose = sphere_crop(
            rng, res=72, f=270.0, z=600.0, radius=radius, key_fn=KEY_FN, query_scale=8.0,
            noise=0.8, blur_px=1.5, mask_logit=3.0, mask_blur_px=1.5,
        )  # fmt: skip
        res = est.estimate(obs, surface, torch.Generator().manual_seed(i))
        assert res.pose is not None, res.failure
        h = res.hypotheses
        assert np.all(np.isfinite(h.corr_score))  # score_all: every hypothesis has s_C
        best_mask = int(np.argmax(h.mask_score))
        right_total += _rotation_error_deg(h.R_cam_obj[0], pose.R_cam_obj) < 15.0
        right_mask += _rotation_error_deg(h.R_cam_obj[best_mask], pose.R_cam_obj) < 15.0
    assert right_total >= 13
    assert right_mask <= right_total - 3  # the problem needs s_C: the mask alone is wrong more


def test_corr_upper_bound_is_the_block_bound_and_bounds_every_s_c():
    """The per-pixel bound that lets scoring skip hypotheses (``_corr_upper_bounds``) equals
    ``max_B log sum_{c in B} exp(gamma q.k_c) / gamma - lse`` (blocks of 64 keys; 3 x 3
    max-pooled; 0 outside the sampled region), is at least the best ``log p(c|u)`` of its
    neighbourhood, and bounds ``s_C`` of every hypothesis through the mean over its pixels."""
    from surfemb_core.pose.distributions import BLOCK
    from surfemb_core.pose.estimator import _corr_upper_bounds
    from surfemb_core.pose.scoring import zbuffer_indices

    rng = np.random.default_rng(13)
    surface = sphere_surface(10 * BLOCK, 40.0, KEY_FN)  # 10 blocks
    obs, _ = sphere_crop(
        rng, res=6, f=25.0, z=500.0, radius=40.0, key_fn=KEY_FN, query_scale=6.0, noise=0.3,
        blur_px=0.0, mask_logit=5.0, mask_blur_px=0.8,
    )  # fmt: skip
    cfg = EstimatorConfig(downsample=1, n_samples=3_000, max_scored=60, refine=False,
                          score_all=True)  # fmt: skip
    est = PoseEstimator(cfg)
    pc = est._prepare(obs, surface)
    lse_c, block_log = normalisers(pc.q_ds.reshape(-1, 12)[pc.cand], pc.keys_aug, cfg.gamma)
    ub = _corr_upper_bounds(pc, lse_c, block_log, cfg).double().numpy()

    _, log_p, lse = brute_table(obs, surface)
    q = np.asarray(obs.queries, dtype=np.float64).reshape(36, -1)
    logits = (q @ np.asarray(surface.keys, dtype=np.float64).T).reshape(36, 10, BLOCK)
    block = np.log(np.exp(GAMMA * logits).sum(axis=2))  # (P, blocks)
    cand = np.zeros(36, dtype=bool)
    cand[pc.cand.numpy()] = True
    assert 0 < cand.sum() < 36
    per_pixel = np.where(cand, np.minimum(0.0, block.max(axis=1) / GAMMA - lse + 1e-3), 0.0)
    best = np.where(cand, log_p.max(axis=1), 0.0)

    def pooled(img):
        img = img.reshape(6, 6)
        out = np.empty_like(img)
        for v in range(6):
            for u in range(6):
                out[v, u] = img[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2].max()
        return out

    np.testing.assert_allclose(ub, pooled(per_pixel), atol=1e-4)
    assert np.all(ub >= pooled(best) - 1e-9)  # a bound
    # and not the trivial one where the whole neighbourhood was sampled
    inner = pooled(np.where(cand, 0.0, 1.0)) == 0
    assert inner.sum() >= 4 and np.all(ub[inner] < -0.1)

    res = est.estimate(obs, surface, torch.Generator().manual_seed(0))
    h = res.hypotheses
    K = torch.as_tensor(obs.K_crop, dtype=torch.float32)
    R, t = torch.as_tensor(h.R_cam_obj).float(), torch.as_tensor(h.t_cam_obj).float()
    idx = zbuffer_indices(R, t, torch.as_tensor(surface.points), K, 6, 6)
    checked = 0
    for i in range(len(h)):
        cov = (idx[i] >= 0).numpy()
        if cov.any():
            assert h.corr_score[i] <= ub.reshape(-1)[cov].mean() + 1e-6
            checked += 1
    assert checked >= 20


def test_corr_upper_bound_holds_with_a_hypothesis_key_subset():
    """With ``hypothesis_keys`` the scoring points are drawn from the subset the sampling
    blocks cover, so the block bound (with the subset's normaliser correction) still bounds
    every hypothesis' ``s_C`` and skipping hypotheses by it picks the same best one."""
    from surfemb_core.pose.distributions import BLOCK
    from surfemb_core.pose.estimator import _corr_upper_bounds, _Scorer

    rng = np.random.default_rng(14)
    surface = sphere_surface(10 * BLOCK, 40.0, KEY_FN)
    obs, _ = sphere_crop(
        rng, res=6, f=25.0, z=500.0, radius=40.0, key_fn=KEY_FN, query_scale=6.0, noise=0.3,
        blur_px=0.0, mask_logit=5.0, mask_blur_px=0.8,
    )  # fmt: skip
    kw = dict(downsample=1, n_samples=3_000, max_scored=60, refine=False,
              hypothesis_keys=5 * BLOCK, min_score_points=200, score_points_per_pixel=20.0)
    cfg = EstimatorConfig(score_all=True, **kw)
    est = PoseEstimator(cfg)
    pc = est._prepare(obs, surface)
    assert pc.hsub is not None
    lse_c, block_log = normalisers(pc.q_ds.reshape(-1, 12)[pc.cand], pc.keys_aug, cfg.gamma)
    ub = _corr_upper_bounds(pc, lse_c, block_log, cfg)
    # brute force: blocks of the subset's keys, the subset's normaliser scaled by M / m
    q = np.asarray(obs.queries, dtype=np.float64).reshape(36, -1)
    logits = q @ np.asarray(surface.keys, dtype=np.float64)[pc.hsub.numpy()].T  # (36, 320)
    block = np.log(np.exp(GAMMA * logits.reshape(36, 5, BLOCK)).sum(axis=2))
    lse_sub = np.log(np.exp(logits).sum(axis=1)) + math.log(10 / 5)
    cand = np.zeros(36, dtype=bool)
    cand[pc.cand.numpy()] = True
    per_pixel = np.where(cand, np.minimum(0.0, block.max(axis=1) / GAMMA - lse_sub + 1e-3), 0)
    img = per_pixel.reshape(6, 6)
    pooled = np.array(
        [[img[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2].max() for u in range(6)]
         for v in range(6)]
    )  # fmt: skip
    np.testing.assert_allclose(ub.double().numpy(), pooled, atol=1e-4)
    lse = torch.full((36,), math.nan)
    lse[pc.cand] = lse_c + pc.lse_corr
    scorer = _Scorer(est, pc, lse, torch.Generator().manual_seed(0), ub)
    subset = {tuple(p) for p in pc.points[pc.hsub].tolist()}
    assert all(tuple(p) in subset for p in scorer.pts_dec.tolist())
    res = est.estimate(obs, surface, torch.Generator().manual_seed(0))
    h = res.hypotheses
    idx, _, covered, c_ub = scorer.zbuffers(
        torch.as_tensor(h.R_cam_obj).float(), torch.as_tensor(h.t_cam_obj).float()
    )
    s_c = scorer.corr(idx)
    assert int(covered.sum()) >= 20
    assert bool((s_c[covered] <= c_ub[covered] + 1e-6).all())
    fast = PoseEstimator(EstimatorConfig(score_all=False, **kw)).estimate(
        obs, surface, torch.Generator().manual_seed(0)
    )
    np.testing.assert_allclose(fast.hypotheses.R_cam_obj[0], h.R_cam_obj[0])
    assert fast.score == pytest.approx(res.score, abs=1e-6)
