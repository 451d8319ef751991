"""BOP19 scoring parity on a small fixture, against a brute-force write-out of the toolkit.

The fixture (written here): two 128 x 96 test images with three objects each (a box with a
discrete symmetry, an asymmetric convex polyhedron, the demo can with its continuous
symmetry), one occluder, depth maps ray cast at the toolkit's pixel centres, and estimates that
straddle the thresholds, one with a translation error of exactly 0.15 x diameter (integer box
vertices and translations, diameter 160 mm, so the error is exact in floating point).

The reference numbers come from ``toolkit_reference.py``, an independent re-implementation of
the toolkit's formulas (symmetries, MSSD, MSPD, VSD with bop19 visibility, matching, recall,
the thresholds ``np.arange(0.05, 0.51, 0.05)``). The official toolkit could not be run here (no
network to fetch it), so these are not official-toolkit figures; ``toolkit_parity/`` holds the
script that produces those where the toolkit is available.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from toolkit_reference import (
    BOP19_FRACTIONS,
    BOP19_MSPD_TH,
    VSD_DELTA,
    get_symmetry_transformations,
    mspd,
    mssd,
    overlapping_sphere_projections,
    raycast_depth,
    recall_curve,
    rotation_matrix,
    vsd_from_depth,
)

ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"
W, H = 128, 96
K = np.array([[150.0, 0.0, 63.7], [0.0, 151.0, 47.3], [0.0, 0.0, 1.0]])
DEPTH_SCALE = 0.1


def _models(root: Path) -> dict:
    """obj 1: box (integer vertices, one discrete symmetry, diameter 160); obj 2: asymmetric
    convex polyhedron; obj 3: the demo can (continuous symmetry). Returns models_info."""
    models = root / "models"
    models.mkdir(parents=True)
    box = trimesh.creation.box(extents=(80.0, 50.0, 30.0))
    box.export(models / "obj_000001.ply")
    pts = np.random.default_rng(11).normal(size=(40, 3)) * [40.0, 25.0, 15.0]
    hull = trimesh.convex.convex_hull(pts)
    hull.export(models / "obj_000002.ply")
    shutil.copy(ASSETS / "obj_000003.ply", models / "obj_000003.ply")
    can_info = json.loads((ASSETS / "models_info.json").read_text())["3"]
    hull_v = np.asarray(hull.vertices)
    diam2 = float(np.max(np.linalg.norm(hull_v[:, None] - hull_v[None], axis=-1)))
    info = {
        "1": {"diameter": 160.0,
              "symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()]},
        "2": {"diameter": diam2},
        "3": can_info,
    }
    (models / "models_info.json").write_text(json.dumps(info))
    return info


def _scenes(diam: dict):
    """Per image: GT (obj, R, t) and estimates (obj, R, t, score)."""
    rng = np.random.default_rng(7)
    out = []
    for im_id in range(2):
        gts, ests = [], []
        xs = [-90.0, 0.0, 90.0]
        for k, obj in enumerate((1, 2, 3)):
            if obj == 1:
                R = np.eye(3)
                t = np.array([xs[k], -10.0 + 20 * im_id, 520.0])
            else:
                R = rotation_matrix(rng.uniform(0, np.pi), rng.normal(size=3))
                t = np.array([xs[k] + rng.uniform(-8, 8), rng.uniform(-20, 20),
                              rng.uniform(480, 560)])
            gts.append((obj, R, t))
            d = diam[obj]
            case = (im_id * 3 + k) % 5
            if case == 0:    # exactly 0.15 d along x (exact: integers, d = 160)
                Re, te = R, t + np.array([24.0, 0.0, 0.0])
            elif case == 1:  # small rotation error
                Re, te = rotation_matrix(np.radians(6.0), rng.normal(size=3)) @ R, \
                    t + rng.normal(0, 2, 3)
            elif case == 2:  # larger rotation and depth error
                Re, te = rotation_matrix(np.radians(18.0), rng.normal(size=3)) @ R, \
                    t + np.array([0, 0, 25.0])
            elif case == 3:  # in-plane offset
                Re, te = R, t + np.array([8.0, -6.0, 0.0])
            else:            # far off
                Re, te = rotation_matrix(np.radians(90.0), rng.normal(size=3)) @ R, \
                    t + np.array([0.6 * d, 0, 60.0])
            ests.append((obj, Re, te, float(rng.uniform(0.3, 1.0))))
        # a lower-scored second estimate of object 2: inst_count 1 keeps only the best
        o, R, t = gts[1]
        ests.append((o, R, t + np.array([1.0, 0.0, 0.0]), 0.01))
        out.append((im_id, gts, ests))
    return out


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    from surfemb_core.bop import io as bio
    from surfemb_core.bop.results import PoseResult, TestTarget, write_test_targets
    from surfemb_core.geometry.pose import Pose

    root = tmp_path_factory.mktemp("parity")
    info = _models(root)
    diam = {int(k): float(v["diameter"]) for k, v in info.items()}
    meshes = {o: trimesh.load(root / "models" / f"obj_{o:06d}.ply", process=False)
              for o in (1, 2, 3)}
    scene = bio.scene_dir(root / "test", 0)
    cams, gt_json, gt_info, targets, results, renders = {}, {}, {}, [], [], {}
    for im_id, gts, ests in _scenes(diam):
        depths = [raycast_depth(meshes[o].vertices, meshes[o].faces, R, t, K, W, H)
                  for o, R, t in gts]
        layers = list(depths)
        if im_id == 1:  # an occluding plane over the left quarter, 400 mm away
            layers.append(np.where(np.arange(W)[None, :] < W // 4, 400.0, 0.0) + np.zeros((H, 1)))
        scene_depth = np.min([np.where(d > 0, d, np.inf) for d in layers], axis=0)
        scene_depth = np.where(np.isfinite(scene_depth), scene_depth, 0.0)
        bio.write_depth(bio.depth_path(scene, im_id), scene_depth, DEPTH_SCALE)
        cams[im_id] = bio.SceneCamera(K=K, depth_scale=DEPTH_SCALE)
        gt_json[im_id], gt_info[im_id] = [], []
        for (o, R, t), d in zip(gts, depths):
            gt_json[im_id].append(bio.InstanceGT(obj_id=o, pose=Pose(R, t)))
            mask = d > 0
            visib = mask & (np.abs(d - scene_depth) < 1e-6)
            ys, xs = np.nonzero(mask)
            box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1,
                            ys.max() - ys.min() + 1])
            gt_info[im_id].append(bio.InstanceInfo(
                bbox_obj=box, bbox_visib=box, px_count_all=int(mask.sum()),
                px_count_valid=int(mask.sum()), px_count_visib=int(visib.sum()),
                visib_fract=float(visib.sum() / mask.sum())))
            targets.append(TestTarget(0, im_id, o, 1))
            renders[(im_id, o, "gt")] = d
        for k, (o, R, t, s) in enumerate(ests):
            results.append(PoseResult(0, im_id, o, s, Pose(R, t), 1.0))
            renders[(im_id, k)] = raycast_depth(meshes[o].vertices, meshes[o].faces, R, t,
                                                K, W, H)
    bio.write_scene_camera(scene / "scene_camera.json", cams)
    bio.write_scene_gt(scene / "scene_gt.json", gt_json)
    bio.write_scene_gt_info(scene / "scene_gt_info.json", gt_info)
    write_test_targets(root / "test_targets_bop19.json", targets)
    return root, info, meshes, targets, results, renders


def _reference(fixture, fractions=BOP19_FRACTIONS):
    """Recall curves of the toolkit's formulas (toolkit_reference), on the ray cast renders;
    ``fractions``: the MSSD / VSD thresholds and VSD taus (the toolkit's by default)."""
    root, info, meshes, targets, results, renders = fixture
    diam = {int(k): float(v["diameter"]) for k, v in info.items()}
    syms = {int(k): get_symmetry_transformations(v, 0.01) for k, v in info.items()}
    gt = json.loads((root / "test" / "000000" / "scene_gt.json").read_text())
    depth_test = {}
    for im in (0, 1):
        png = cv2.imread(str(root / "test" / "000000" / "depth" / f"{im:06d}.png"),
                         cv2.IMREAD_UNCHANGED)
        depth_test[im] = png.astype(np.float64) * DEPTH_SCALE
    ests = []
    per_image: dict = {}
    for r in results:
        k = per_image.setdefault(r.im_id, 0)
        per_image[r.im_id] += 1
        ests.append({"scene_id": 0, "im_id": r.im_id, "obj_id": r.obj_id, "score": r.score,
                     "R": r.pose.R_cam_obj, "t": r.pose.t_cam_obj, "k": k})
    tg = [(t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in targets]

    def gts_of(e):
        return {g: (np.reshape(x["cam_R_m2c"], (3, 3)), np.asarray(x["cam_t_m2c"], float))
                for g, x in enumerate(gt[str(e["im_id"])]) if x["obj_id"] == e["obj_id"]}

    def err_mssd(e):
        o, d = e["obj_id"], diam[e["obj_id"]]
        pts = np.asarray(meshes[o].vertices, float)
        return {g: (mssd(e["R"], e["t"], Rg, tg_, pts, syms[o]) / d
                    if np.linalg.norm(e["t"] - tg_) < d else np.inf)
                for g, (Rg, tg_) in gts_of(e).items()}

    def err_mspd(e):
        pts = np.asarray(meshes[e["obj_id"]].vertices, float)
        return {g: mspd(e["R"], e["t"], Rg, tg_, K, pts, syms[e["obj_id"]]) * 640.0 / W
                for g, (Rg, tg_) in gts_of(e).items()}

    vsd_memo: dict = {}

    def err_vsd(e, tau_idx):
        o, d = e["obj_id"], diam[e["obj_id"]]
        key = (e["im_id"], e["k"])
        if key not in vsd_memo:  # every tau at once, as the toolkit's vsd() returns them
            vsd_memo[key] = {}
            for g, (_, tg_) in gts_of(e).items():
                if not overlapping_sphere_projections(0.5 * d, e["t"], tg_):
                    vsd_memo[key][g] = [1.0] * len(fractions)
                    continue
                vsd_memo[key][g] = vsd_from_depth(
                    renders[key], renders[(e["im_id"], o, "gt")], depth_test[e["im_id"]], K,
                    VSD_DELTA, fractions, d)
        return {g: errs[tau_idx] for g, errs in vsd_memo[key].items()}

    rec = {"mssd": recall_curve(tg, ests, err_mssd, fractions),
           "mssd_errors": [err_mssd(e) for e in ests],
           "mspd": recall_curve(tg, ests, err_mspd, BOP19_MSPD_TH),
           "vsd": np.stack([recall_curve(tg, ests, lambda e, i=i: err_vsd(e, i), fractions)
                            for i in range(len(fractions))])}
    return rec


@pytest.fixture(scope="module")
def project_report(fixture):
    pytest.importorskip("moderngl")
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import read_test_targets
    from surfemb_core.eval.evaluate import evaluate_results
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render.renderer import Renderer

    root, info, meshes, targets, results, renders = fixture
    renderer = Renderer()
    try:
        report = evaluate_results(BopSplit(root, "test"), load_bop_models(root / "models"),
                                  results, read_test_targets(root / "test_targets_bop19.json"),
                                  renderer=renderer)
    finally:
        renderer.release()
    return report


def test_thresholds_and_taus_are_the_toolkits():
    from surfemb_core.eval.metrics import VSD_TAUS
    from surfemb_core.eval.recall import MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_THRESHOLDS

    for ours in (VSD_TAUS, MSSD_THRESHOLDS, VSD_THRESHOLDS):
        assert list(ours) == BOP19_FRACTIONS.tolist()       # bit for bit
    assert list(MSPD_THRESHOLDS) == BOP19_MSPD_TH.astype(float).tolist()
    assert MSSD_THRESHOLDS[2] == 0.15000000000000002 and 0.15 < MSSD_THRESHOLDS[2]


def test_mssd_and_mspd_recall_equal_the_toolkit_formulas(fixture, project_report):
    ref = _reference(fixture)
    for name in ("mssd", "mspd"):
        np.testing.assert_array_equal(project_report.curves[name].recall[0], ref[name])
    # the box estimate 24 mm = 0.15 d off has an error of exactly 0.15, which counts at the
    # toolkit's third threshold 0.15000000000000002 but not at a rounded 0.15
    assert {0: 0.15} in ref["mssd_errors"]
    rounded = _reference(fixture, np.array([round(0.05 * i, 2) for i in range(1, 11)]))
    assert round(6 * rounded["mssd"][2]) == round(6 * ref["mssd"][2]) - 1
    assert project_report.curves["mssd"].recall[0][2] == ref["mssd"][2]


def test_vsd_formula_is_bit_for_bit_on_the_same_depth_maps(fixture):
    from surfemb_core.eval.metrics import vsd_from_depth as ours

    root, info, meshes, targets, results, renders = fixture
    png = cv2.imread(str(root / "test" / "000000" / "depth" / "000001.png"),
                     cv2.IMREAD_UNCHANGED)
    depth_test = png.astype(np.float64) * DEPTH_SCALE
    n = 0
    for k, r in enumerate(x for x in results if x.im_id == 1):
        d = float(info[str(r.obj_id)]["diameter"])
        a = ours(renders[(1, k)], renders[(1, r.obj_id, "gt")], depth_test, K, d)
        b = vsd_from_depth(renders[(1, k)], renders[(1, r.obj_id, "gt")], depth_test, K,
                           VSD_DELTA, BOP19_FRACTIONS, d)
        np.testing.assert_array_equal(a, b)
        n += int(0 < b[0] < 1)
    assert n >= 2                                          # not only trivial 0 / 1 errors


def test_vsd_renders_use_the_toolkits_pixel_centres(fixture):
    """render_depth (principal point -0.5 px) reproduces depth ray cast at (u + .5, v + .5)."""
    pytest.importorskip("moderngl")
    from surfemb_core.eval.vsd import render_depth
    from surfemb_core.geometry.pose import Pose
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render.renderer import Renderer

    root, info, meshes, targets, results, renders = fixture
    objects = load_bop_models(root / "models")
    gt = json.loads((root / "test" / "000000" / "scene_gt.json").read_text())
    renderer = Renderer()
    try:
        for x in gt["0"]:
            o = x["obj_id"]
            pose = Pose(np.reshape(x["cam_R_m2c"], (3, 3)), np.asarray(x["cam_t_m2c"]))
            ref = renders[(0, o, "gt")]
            shifted = render_depth(renderer, objects[o], K, pose, W, H)
            plain = renderer.render_object(objects[o], K, pose, W, H).depth
            n = int((ref > 0).sum())
            bad_shifted = int(((shifted > 0) != (ref > 0)).sum())
            bad_plain = int(((plain > 0) != (ref > 0)).sum())
            assert bad_shifted <= max(2, 0.01 * n), (o, bad_shifted, n)
            assert bad_plain > 3 * bad_shifted + 5, (o, bad_plain, bad_shifted)
            both = (shifted > 0) & (ref > 0)
            np.testing.assert_allclose(shifted[both], ref[both], rtol=1e-4)
    finally:
        renderer.release()


def test_ar_vsd_matches_the_toolkit_formulas(fixture, project_report):
    ref = _reference(fixture)
    ours = project_report.curves["vsd"].recall
    assert ours.shape == ref["vsd"].shape == (10, 10)
    # the GL renders and the ray cast agree to a few edge pixels: recall within one target
    assert np.abs(ours - ref["vsd"]).max() <= 1 / 6 + 1e-12
    # equal here (llvmpipe); without the -0.5 px shift they differ by 0.0033
    assert abs(project_report.ar("vsd") - float(ref["vsd"].mean())) < 1e-3
    print("AR_VSD project", project_report.ar("vsd"), "reference", float(ref["vsd"].mean()),
          "AR_MSSD", project_report.ar("mssd"), "AR_MSPD", project_report.ar("mspd"))
