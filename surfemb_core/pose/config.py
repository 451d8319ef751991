"""Settings of the pose estimator: one frozen, validated dataclass (SPEC section 4 defaults)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from surfemb_core.errors import ConfigError


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`surfemb_core.pose.PoseEstimator`.

    The defaults are the authors' (SPEC section 4) where the paper fixes a value; the others
    are this implementation's speed settings, chosen by measurement (``benchmarks/estimator.py``).

    Attributes:
        gamma: sharpening exponent; correspondences are sampled with probability proportional
            to ``(Pr(u) p(c|u)) ** gamma``. Must be > 0.
        n_samples: number of sampled 4-correspondence sets (pose hypotheses before pruning).
        max_scored: at most this many surviving hypotheses are scored (the first ones drawn).
        sampling_chunk: correspondence sets are drawn (and solved, pruned) this many at a
            time, stopping once ``max_scored`` have survived or ``n_samples`` were drawn: the
            scored hypotheses are still the first survivors in draw order, without solving sets
            that could never be scored. 0 draws all ``n_samples`` at once. It is also the
            period of the ``stop_support`` check: 1,000 (default) lets easy crops stop after
            about 250 hypotheses instead of 650 (measured: -25 % CPU per sharp crop, the same
            recall over the benchmark family).
        stop_support: adaptive termination (RANSAC-style): after each sampling chunk the
            hypotheses so far are scored, and drawing stops once the best one has at least
            this many hypotheses in its basin (``distinct_angle_deg``,
            ``distinct_translation``): a pose that many independent draws agree on is not
            beaten by more draws of the same distributions. Hard crops (flat distributions,
            symmetric objects) rarely agree and keep drawing. 0 (authors): draw until
            ``max_scored`` survived or ``n_samples`` were drawn. Measured in
            docs/python_api.md.
        downsample: integer factor of the crop downsampling for hypotheses and scoring
            (queries and mask logits average-pooled ``downsample x downsample``).
        mask_max_pool: kernel of the spatial max-pooling of the mask log-probabilities and of the
            correspondence log-probabilities used in scoring (1 disables; odd).
        min_span: the first three image points of a hypothesis must be pairwise at least
            ``min_span x`` the downsampled crop side apart.
        depth_range: (near, far) divisors: the hypothesis depth must lie in
            ``[f d / (s near), f d / (s far)]`` (f downsampled focal length, d diameter,
            s downsampled side). Defaults (20, 0.5).
        prune_facing: drop hypotheses whose three P3P points face away from the camera.
        min_mask_prob: pixels whose (pooled) mask probability is below this are never sampled
            (their sampling weight is below ``min_mask_prob ** gamma``); they are still scored.
        score_points_per_pixel: the scoring z-buffer uses a random subset of the surface samples,
            about this many per pixel of the expected silhouette (two sides of the object),
            at least ``min_score_points`` and at most all of them.
        min_score_points: lower bound of that subset.
        hypothesis_batch: hypotheses whose ``s_C`` is computed per chunk, in order of their
            upper bound (the z-buffers take ``scoring.ZBUFFER_CHUNK`` at a time).
        score_all: compute ``s_C`` for every hypothesis. When False (default) hypotheses are
            scored in order of an upper bound of their total (``s_M / log 2`` plus the mean of
            per-pixel bounds of ``log p(c | u)`` over the pixels they cover, ``/ log |S|``) and
            the rest is skipped once no later one can beat the best total score: the same best
            hypothesis, but skipped ones carry ``score = corr_score = NaN``.
        exact_background_normalisers: compute the softmax normaliser of pixels outside the
            sampled region (mask probability < ``min_mask_prob``) over all keys when a
            scored hypothesis covers them. When False (default) it is estimated from
            ``background_norm_keys`` evenly spread keys (the authors' refinement estimate):
            only hypotheses that cover pixels the mask calls background, and which ``s_M``
            already penalises, see the difference.
        background_norm_keys: size of that key subset.
        refine: refine the best hypothesis.
        refine_max_iter: BFGS iteration limit of the final refinement (the polish): 200 since
            the second 2026-12-24 session (100 before, with ``refine_explore_iter`` 60; 50
            and 30 before that: see ``refine_explore_iter``). At 100 the polish stopped at its
            limit in 11 of 30 crops of the symmetric can: the depth direction is flat (a 0.1 d
            depth error moves the silhouette by only one or two pixels). Measured: on 30
            crops (seed 2) the can 0.93 -> 0.97, and 0.80 -> 0.90 on seed 0; the other
            conditions equal (every one on seeds 0 and 1, seven on 30 crops of seed 2); the
            seed-1 can's median MSPD 1.09 -> 1.04 px; about 0.02 s more per crop.
            SciPy's own BFGS limit, which the authors' code kept, is 1,200 for six
            parameters.
        refine_norm_keys: keys (evenly spread subset) used to estimate the per-pixel softmax
            denominator of the refinement objective at full resolution (the authors used 4096).
        refine_norm_stride: the denominator image is evaluated every this many pixels and
            interpolated bilinearly in between.
        refine_max_points: at most this many visible surface points in the refinement objective
            (15,000 since 2026-12-24, 5,000 before: on 30 crops, soft distributions' recall
            0.87 -> 0.97 and the symmetric can's 0.97 -> 1.00; lower median MSPD on most sharp
            conditions; about 0.02 s more per crop. 10,000 lost three can crops of 30).
        refine_outlier: robust refinement: each visible point's likelihood is the mixture
            ``(1 - refine_outlier) p(c | q) + refine_outlier / |S|``, so points whose
            correspondence is worse than uniform (occluders, strong noise under a confident
            mask) stop pulling the pose. 0 is the authors' mean log-likelihood. Default 0.1
            (measured on the held-out mix: recall 0.67 -> 1.0, median MSPD 2.4 -> 0.9 px).
        refine_min_cos: leave visible points seen more obliquely than this out of the
            refinement objective (cosine between the surface normal and the line of sight;
            all are kept when fewer than a quarter would remain). Points near the silhouette
            project onto edge pixels whose bilinear neighbourhood mixes in background, which
            biases the optimum towards a smaller, farther pose. 0 (default) keeps every
            visible point, as the authors do. 0.15 lowered the median MSPD on 9 of 12
            benchmark conditions (sharp 0.63 -> 0.51 px) but raised it on the symmetric can
            on three seeds (1.29 -> 1.80 px on seed 0): where the keys are symmetric, the
            silhouette points are what fixes the width, so it stays off.
        refine_silhouette: weight of the refinement's silhouette term
            (``surfemb_core.pose.silhouette``): at the visible points on the projected
            contour, the mask should say "object" a pixel inside and "background" a pixel
            outside, a depth cue the correspondences lack (on the benchmark every failing crop
            of five conditions had been 0.09-0.18 d too far). Contour points whose
            correspondence is worse than a tenth of a uniform guess at the start (an occluder's
            or confident noise's queries) are left out of it. 0 (default, the authors'
            objective): off. Measured at 1 (second 2026-12-24 session, 30 crops of seed 2,
            with ``refine_max_iter`` 200): the confident mask 0.90 -> 0.97, soft 0.97 -> 1.00,
            a real occluder (visible mask) 1.00 -> 1.00 (0.97 before contour points were
            checked against their correspondences), the plate and the 36 px object equal,
            but the symmetric can 0.97 -> 0.87: its contour runs along the caps' sharp rims,
            whose outermost surface samples lie inside the true outline, and the term pushes
            them onto it (from the true pose it refines 1.6 % of the diameter too near, where
            the correspondences alone are within 0.5 %). About 0.08 s more per crop. Off
            because of the can.
        refine_outline: weight of the outline term (``surfemb_core.pose.outline``) in the
            final refinement (the polish, or the only refinement): the front-facing surface
            points on the outline of their own projection (one per outline pixel, chosen at
            the start of each refinement) are charged by their distance from the mask's
            outline, less the uniform mask offset that fits them best
            (``refine_outline_free_offset``), beyond a dead zone (0.25 px either side of that
            offset; 1 px inside and 0.5 px outside the mask's outline when the term trusts
            it: what the pixel grid and the samples cannot resolve), with a Welsch cost
            of scale 3 px that fades for points far off; outline points over implausible
            correspondences (an occluder's queries) are left out. The term is the weight
            times the mean cost over the outline points. Why: the correspondence objective
            counts surface points, and points whose pixels carry no information (an
            occluder's weak queries under a mask that says "object") gain by moving onto
            informative pixels, which for an object whose keys change slowly across a face
            pulls the pose too far; and where the keys are constant round an axis only the
            outline holds the width. Nothing in the objective said the object must still
            cover the mask. On by default since the fifth 2026-12-24 session (3.0 here,
            ``refine_outline_explore`` 0.3), measured on 80 crops per condition (seeds 0 / 1
            with 10, 2 / 3 with 30) against the objective without it: the thin plate 0.85 ->
            0.95 (its median MSPD 0.70 -> 0.39 px), the symmetric can 0.90 -> 0.99 (0.94 ->
            0.70 px), the masks 2 px too loose / tight 0.99 / 1.00 -> 1.00 / 1.00, the 36 px
            object +4, truncated, the confident mask and the held-out mix +1 each, the real
            occluder +1 -2, the others equal (net +26 -4 of 1,200 crops), the median MSPD
            lower on all 15 conditions; about 1.1x the time per crop (paired). 0: off (the
            authors' objective).
        refine_outline_explore: weight of the outline term in the exploration rounds
            (``refine_explore_rounds``), which find the basin from a hypothesis: weak there, so
            that the correspondences lead. Measured (fourth 2026-12-24 session, without the
            free offset, 1,040 crops over the 13 conditions with exact masks): within 0.1 d
            1,029 with 0.3 in the rounds and 3.0 in the polish, 1,024 / 1,026 / 1,015 with
            0.3 / 1.0 / 3.0 in every refinement, 1,008 without the term
            (docs/python_api.md).
        refine_outline_free_offset: the outline term fits a uniform offset of the mask's
            outline per evaluation (``outline.best_offset``: the offset that minimises the
            cost, so that the gradient needs no derivative of it) and charges the distances
            less that offset. Why: a mask head is often a pixel or two too loose or too tight
            all round, and a term that trusts the outline to a pixel then drags the pose
            nearer or farther: with the mask 2 px off (``benchmarks.estimator`` conditions
            ``mask_dilated_2px`` / ``mask_eroded_2px``, 80 crops each) the sharp mug's
            recall is 0.56 / 0.53 without the free offset and 1.00 / 1.00 with it. The
            depth cue that remains is the outline's shape (a depth error scales the outline,
            which a uniform offset only matches for a circle); on exact masks the plate and
            the can gain more than trusting the mask did (0.925 / 0.99 trusting it, with its
            1.5 px dead zone; 0.95 / 0.99 with the free offset and ``outline.FREE_DEAD_ZONE_PX``
            round it). False: trust the mask's outline (rendered masks, masks
            cut from depth).
        refine_half_pixel_outline: the refinement image has nodes at every half pixel, and
            where a node lies between object and background pixels of the mask (probability
            >= 0.5) it takes the object pixels' values, so the background begins half a pixel
            out, at the mean position of the true outline (``refine.half_pixel_field``).
            False: nodes at pixel centres only (the authors' bilinear sampling). On since the
            second 2026-12-24 session. Why: there a surface point on the outline reads a mix
            with the background query, and a farther pose raises its likelihood. From the
            true pose the refinement went +0.024 d too far on the 150 px mug and +0.069 d at
            36 px; with the half-pixel outline +0.003 d and +0.011 d (``python -m
            benchmarks.diagnose --from-truth``, 30 crops of seed 2). On the benchmark
            (seeds 0 and 1 with 10 crops, 2 and 3 with 30): 24 more crops of 950 within 0.1
            d (the 36 px object 0.63 -> 0.87 and 0.60 -> 0.83 on 30 crops), lower median
            MSPD on nearly every condition (truncated 1.10 -> 0.74 px, the real occluder 1.18
            -> 0.89 px on seed 3), but the symmetric can lost 3 of 30 crops on seed 2 and its
            MSPD rose (0.87 -> 1.24 px there): with keys constant round its axis, its width
            is held by the pull the outline exerts. About 0.05 s more per crop; the image
            takes four times the memory: 42 MB for a whole 224 px crop, which is why the
            estimator builds it for the mask's box (plus 10 % of the crop side) only, 27 MB for
            a 150 px object and 5 MB at 36 px.
        refine_gtol: gradient tolerance of BFGS (objective is a mean log-likelihood in nats).
            With ``refine_optimizer="bfgs"`` it is never what stops the refinement on the
            benchmark: near the optimum the gradient of the bilinear objective stays 100-1000
            times larger, and the step tolerance ``refine_xtol_px`` stops it.
        refine_optimizer: what drives every refinement: ``"bfgs"`` (default since
            2026-12-25): ``surfemb_core.pose.bfgs.minimize_bfgs``, BFGS with a backtracking
            (Armijo) line search that doubles a step too short, stopped by
            ``refine_xtol_px``; ``"scipy"``: ``scipy.optimize.minimize(method="BFGS")`` to
            ``refine_gtol`` (the authors', and this estimator's before). Why: SciPy's Wolfe
            line search failed on the kinks of the bilinear objective near its optimum, at
            two to three evaluations per iteration; every polish traced ended that way.
            Measured (2026-12-25, 80 crops per condition of the 16 benchmark conditions):
            +5 -1 crops within 0.1 d of 1,280 (the plate 76 -> 78, the can 79 -> 80, the real
            occluder 78 -> 80, the confident mask 80 -> 79), median MSPD within 0.05 px; the
            refinements' work (evaluations x points) 0.36 x SciPy's per crop;
            ``median_total_s`` 0.64 -> 0.50 s on seed 0. docs/python_api.md has the figures.
        refine_xtol_px: with ``refine_optimizer="bfgs"``, a refinement stops once three
            quasi-Newton steps in a row move the visible points' centroid (and a point at the
            scale radius ``diameter / 2`` by the rotation) by less than this, in crop pixels.
            0.01 (default) against 0.005 and 0.003 (300 crops of six conditions; the last
            two with a first build that reset the count at a backtracked step): work 0.36 /
            0.62 / 0.74 x SciPy's, recall 297 / 296 / 296, median MSPD within 0.05 px.
        depth_adjust: with a depth crop, shift the refined pose along its viewing ray (SPEC).
        depth_keep: keep pixels with at least this fraction of the maximum depth weight.
        depth_iterations: applications of the depth rule (re-rendered at the adjusted pose).
        chunk_pixels: pixels per tile when computing softmax normalisers.
        chunk_keys: keys per tile when computing softmax normalisers (cache sized).
        num_threads: torch intra-op threads during ``estimate`` (restored afterwards; this is
            process-global, so do not run other torch work in parallel threads meanwhile).
            Default 1: one intra-op thread per estimate (measured: on a 2-core CPU shared
            with other busy processes, 2 threads were up to 8x slower than 1, and on a quiet
            one at most about 1.3x faster; see docs/python_api.md). 0 leaves torch's setting.
        hypothesis_keys: sample correspondences from (and compute the scoring normalisers
            over) an even subset of this many surface samples; 0 (authors) uses all of them.
            The subset's normalisers are rescaled by ``M / hypothesis_keys`` (the authors'
            refinement estimate). Refinement always uses every sample.
        span_of_mask: the span rule is relative to the extent of the sampled mask region
            (when smaller than the crop) instead of the crop side, so small objects
            (<= 40 px in a 224 px crop) keep hypotheses. False is the authors' rule.
        small_object_window: when the mask region is small (its extent x 1.5 is less than
            2/3 of the crop side), hypotheses and scoring work on a window around it at a
            finer factor (down to full resolution) with the same working side, so a 40 px
            object in a 224 px crop is not reduced to 13 pixels; the depth rule then takes
            1.5 x the mask extent as the crop side (the box a detector would give; the crop
            side otherwise prunes every pose of an object spanning less than half the crop).
            False: the whole crop at ``downsample`` (the authors).
        refine_top_k: refine the best hypothesis and the next ``refine_top_k - 1`` distinct
            ones (each ``refine_explore_rounds`` times with ``refine_explore_points`` points),
            keep the best by ``refine_select``, then refine the winner once more with the
            visible surface re-selected and ``refine_max_points`` points. 1 (default): only
            the best hypothesis is explored and polished. Measured on the benchmark
            family (3 crops per condition, load 8-15): top 3 gave the same recall overall
            (9.7 against 10.0 summed over 12 conditions) at about 20 % more CPU time, better
            on the overlapping-parts and confident-mask conditions, worse on the symmetric can
            (the re-scored criterion cannot rank poses of a rotationally symmetric object).
        refine_explore_rounds: refinements of each candidate before the final one, each
            re-selecting the visible surface at the previous result (the paper's known
            failure: the surface visible at a wrong initial pose keeps pulling towards it).
            0 with ``refine_top_k=1`` is the authors' single refinement. Default 3, measured
            on the benchmark family (10 crops per condition, seeds 0 and 1,
            docs/python_api.md): soft distributions recall 0.6 -> 1.0 / 1.0, the symmetric
            can 0.8 -> 0.9 / 1.0, mean over 12 conditions 0.87 -> 0.90 / 0.92, about 0.15 s
            more per crop; on soft crops a single refinement stopped 0.12-0.25 d off where
            repeated rounds from its result reached 0.04-0.09 d.
        refine_explore_points: visible surface points per exploration refinement.
        refine_explore_iter: BFGS iteration limit of an exploration refinement (it only has
            to reach its basin; the final refinement of the winner starts from the
            exploration's inverse-Hessian estimate and runs up to ``refine_max_iter``).
            60 since 2026-12-24 (30 before; with ``refine_max_iter`` 100 instead of 50): the
            rounds stopped at their limit in about two thirds of the crops. Measured on 10 +
            10 + 30 benchmark crops (seeds 0, 1, 2): six more crops within 0.1 d (thin plate
            +3, held-out +2, small +2, overlapping parts +1, confident mask +1, symmetric can
            -3) and lower median MSPD on most conditions, for about 0.05 s per crop.
        refine_select: criterion that picks among the refined candidates: ``"score"`` (the
            hypothesis score ``s_M / log 2 + s_C / log |S|`` re-evaluated at the refined
            pose: the same criterion as hypothesis ranking, with the mask term that makes
            poses with different visible surfaces comparable) or ``"likelihood"`` (the mean
            refinement log-likelihood of each candidate's own visible surface).
        distinct_angle_deg: two hypotheses are the same basin when their rotations differ
            by less than this and their translations by less than
            ``distinct_translation x diameter``.
        distinct_translation: see ``distinct_angle_deg``.
        prior_n_samples: with a prior (warm start, ``estimate(..., prior=...)``) at most this
            many correspondence sets are drawn ...
        prior_max_scored: ... and at most this many sampled hypotheses are scored beside the
            prior poses (tracking at lower cost; 300 / 50 rather than 1,000 / 100 since the
            cold path got cheaper: measured on the pipeline's tracking test, CPU per frame
            -36 to -54 % against -6 to -27 % with 1,000 / 100, MSSD 0.043 against 0.086 d).
        batch_workers: ``estimate_batch`` runs the per-crop stages of this many crops at once
            in worker threads (inter-op parallelism); 1 = in one thread, the crops' sampling
            loops in lockstep with P3P batched across them. Results do not depend on it.
    """

    gamma: float = 1.5
    n_samples: int = 10_000
    max_scored: int = 1_000
    sampling_chunk: int = 1_000
    stop_support: int = 10
    downsample: int = 3
    mask_max_pool: int = 3
    min_span: float = 0.1
    depth_range: tuple[float, float] = (20.0, 0.5)
    prune_facing: bool = True
    min_mask_prob: float = 0.02
    score_points_per_pixel: float = 4.0
    min_score_points: int = 2_000
    hypothesis_batch: int = 100
    score_all: bool = False
    exact_background_normalisers: bool = False
    background_norm_keys: int = 4_096
    refine: bool = True
    refine_max_iter: int = 200
    refine_norm_keys: int = 4_096
    refine_norm_stride: int = 2
    refine_max_points: int = 15_000
    refine_gtol: float = 1e-4
    refine_optimizer: str = "bfgs"
    refine_xtol_px: float = 0.01
    refine_outlier: float = 0.1
    refine_min_cos: float = 0.0
    refine_silhouette: float = 0.0
    refine_half_pixel_outline: bool = True
    refine_outline: float = 3.0
    refine_outline_explore: float = 0.3
    refine_outline_free_offset: bool = True
    depth_adjust: bool = True
    depth_keep: float = 0.8
    depth_iterations: int = 2
    chunk_pixels: int = 64
    chunk_keys: int = 4_096
    num_threads: int = 1
    hypothesis_keys: int = 0
    span_of_mask: bool = True
    small_object_window: bool = True
    refine_top_k: int = 1
    refine_explore_rounds: int = 3
    refine_explore_points: int = 1_500
    refine_explore_iter: int = 60
    refine_select: str = "score"
    distinct_angle_deg: float = 15.0
    distinct_translation: float = 0.1
    prior_n_samples: int = 300
    prior_max_scored: int = 50
    batch_workers: int = 1

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"EstimatorConfig.{name}={getattr(self, name)!r}: {why}")

        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int",) and (not isinstance(v, int) or isinstance(v, bool)):
                raise bad(f.name, "must be an int")
            if f.type in ("float",) and (
                isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
            ):
                raise bad(f.name, "must be a finite number")
            if f.type in ("bool",) and not isinstance(v, bool):
                raise bad(f.name, "must be a bool")
            if f.type in ("str",) and not isinstance(v, str):
                raise bad(f.name, "must be a str")
        if self.gamma <= 0:
            raise bad("gamma", "must be > 0")
        for name in (
            "n_samples",
            "max_scored",
            "downsample",
            "mask_max_pool",
            "min_score_points",
            "hypothesis_batch",
            "refine_norm_keys",
            "background_norm_keys",
            "refine_norm_stride",
            "depth_iterations",
            "refine_max_points",
            "chunk_pixels",
            "chunk_keys",
            "refine_top_k",
            "refine_explore_points",
            "refine_explore_iter",
            "prior_n_samples",
            "prior_max_scored",
            "batch_workers",
        ):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        if self.stop_support < 0:
            raise bad("stop_support", "must be >= 0")
        if self.refine_explore_rounds < 0:
            raise bad("refine_explore_rounds", "must be >= 0")
        if self.sampling_chunk < 0:
            raise bad("sampling_chunk", "must be >= 0")
        if self.num_threads < 0:
            raise bad("num_threads", "must be >= 0")
        if self.hypothesis_keys < 0:
            raise bad("hypothesis_keys", "must be >= 0")
        if self.refine_select not in ("score", "likelihood"):
            raise bad("refine_select", "must be 'score' or 'likelihood'")
        if not self.distinct_angle_deg >= 0 or not self.distinct_translation >= 0:
            raise bad("distinct_angle_deg", "distinct_angle_deg and distinct_translation >= 0")
        if self.refine_max_iter < 0:
            raise bad("refine_max_iter", "must be >= 0")
        if self.mask_max_pool % 2 != 1:
            raise bad("mask_max_pool", "must be odd")
        if not 0 <= self.min_span < 1:
            raise bad("min_span", "must be in [0, 1)")
        if not 0 <= self.min_mask_prob < 1:
            raise bad("min_mask_prob", "must be in [0, 1)")
        if self.score_points_per_pixel <= 0:
            raise bad("score_points_per_pixel", "must be > 0")
        if not self.refine_silhouette >= 0:
            raise bad("refine_silhouette", "must be >= 0")
        if not self.refine_outline >= 0:
            raise bad("refine_outline", "must be >= 0")
        if not self.refine_outline_explore >= 0:
            raise bad("refine_outline_explore", "must be >= 0")
        if not 0 <= self.refine_min_cos < 1:
            raise bad("refine_min_cos", "must be in [0, 1)")
        if not 0 <= self.refine_outlier < 1:
            raise bad("refine_outlier", "must be in [0, 1)")
        if self.refine_gtol <= 0:
            raise bad("refine_gtol", "must be > 0")
        if self.refine_optimizer not in ("bfgs", "scipy"):
            raise bad("refine_optimizer", "must be 'bfgs' or 'scipy'")
        if not self.refine_xtol_px >= 0:
            raise bad("refine_xtol_px", "must be >= 0")
        if not 0 < self.depth_keep <= 1:
            raise bad("depth_keep", "must be in (0, 1]")
        dr = self.depth_range
        if (
            not isinstance(dr, tuple)
            or len(dr) != 2
            or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in dr)
            or not dr[0] > dr[1]
        ):
            raise bad("depth_range", "must be a tuple (near, far) of positive numbers, near > far")

    @classmethod
    def fast(cls) -> EstimatorConfig:
        """A faster setting: fewer hypotheses, a shorter refinement."""
        return cls(n_samples=3_000, max_scored=300, refine_max_iter=30)

    @classmethod
    def authors(cls, **overrides) -> EstimatorConfig:
        """The authors' configuration of the method (benchmark reference).

        Every hypothesis scored (``score_all``), all keys, the span rule on the crop side,
        one refinement of the best hypothesis (no exploration rounds). The speed-only
        choices of this implementation (tiling, point subset in scoring) are kept: they do
        not change what is computed beyond float rounding and the scoring subset.
        """
        kw = dict(
            score_all=True, hypothesis_keys=0, span_of_mask=False, small_object_window=False,
            refine_top_k=1, refine_explore_rounds=0, refine_outlier=0.0, refine_min_cos=0.0,
            refine_silhouette=0.0, refine_half_pixel_outline=False, refine_outline=0.0,
            refine_outline_explore=0.0, stop_support=0, refine_optimizer="scipy",
        )  # fmt: skip
        kw.update(overrides)
        return cls(**kw)
