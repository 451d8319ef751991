"""The main job: held-out scenes -> a bag -> the ROS node over DDS -> metrics and pictures.

:func:`run_demo` calls the project's APIs, in order:

1. **Held-out test scenes** (``surfemb_core.data.synth``): ``images`` synthetic 640 x 480 scenes
   of the demo objects (mug, power drill, can) with the generator's default settings, written
   as the BOP split ``OUT/data/test``. The seed must differ from the training data's
   (:data:`TRAIN_SEED`): a synthetic image depends only on (seed, scene, image), so another
   seed gives scenes the model has never seen. Images already there are not rendered again.
2. **A bag** (``surfemb bag from-bop``, ``surfemb_ros.bag.from_bop``): the scenes as a rosbag2
   bag (MCAP) ``OUT/scenes_bag``: colour, depth, camera info, the ground-truth visible boxes as
   the stand-in detector's ``Detection2DArray`` and the ground truth, at ``rate_hz``.
3. **Replay through the node** (``surfemb bag replay``, ``surfemb_ros.bag.replay``): the
   bag's frames are published over DDS on loopback to the real ``surfemb_node`` (lifecycle
   node, embedded checkpoint, parameters from this config) and its outputs recorded
   (``offline=True``: the same per-frame path without DDS) -> ``OUT/results.csv`` (BOP19),
   ``OUT/bag/`` (inputs + the node's detections, poses, markers, overlays, TF, diagnostics).
   Always a fresh run, so the files reflect the checkpoint used now.
4. **Evaluation** (``surfemb_core.eval.evaluate`` on the bag's ground truth): AR_VSD,
   AR_MSSD, AR_MSPD, AR and ADD(-S) -> ``OUT/eval.json``, ``OUT/recall_curves.png``.
5. **Pictures** (``surfemb_core.viz.demo_pictures``): ``OUT/outlines.png`` (estimated green,
   ground truth red), ``OUT/embeddings.png`` (crop, mask, queries, keys, distributions of one
   instance), and the node's overlay images from the output bag, ``OUT/overlays/*.png`` and
   their contact sheet ``OUT/overlays.png``.

``surfemb demo`` (``surfemb_core.cli.demo``) is the command line; ``docs/demo.md`` explains the
output. Steps 2-3 need the ROS layer (``surfemb_ros``, imported when they run; the core itself
imports no ROS).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np

from surfemb_core.errors import CheckpointError, ConfigError, MissingFileError
from surfemb_core.viz.demo_pictures import OUTLINE_OK_MSSD  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

#: seed of the synthetic training data of the embedded checkpoint (``surfemb synth`` default)
TRAIN_SEED = 0
#: split folder of the demo's test scenes
DEMO_SPLIT = "test"


def assets_dir() -> Path:
    """The package's ``assets`` folder (objects, checkpoints)."""
    return Path(str(resources.files("surfemb_core") / "assets"))


def default_objects_dir() -> Path:
    """The demo objects: a BOP models folder (1 mug, 2 power_drill, 3 can), mm."""
    return assets_dir() / "objects"


def foxglove_layout() -> Path:
    """The Foxglove layout of the output bag, ``config/foxglove_layout.json``."""
    return Path(__file__).resolve().parent.parent / "config" / "foxglove_layout.json"


def default_checkpoint() -> Path:
    """The embedded small-width checkpoint, ``surfemb_core/assets/checkpoints/demo_small.pt``."""
    return assets_dir() / "checkpoints" / "demo_small.pt"


@dataclass(frozen=True)
class DemoConfig:
    """Settings of :func:`run_demo` (defaults: the README's ``bash scripts/demo.sh``).

    Attributes:
        out: output folder (``data/``, ``results.csv``, ``eval.json``, PNGs).
        checkpoint: project checkpoint; None: :func:`default_checkpoint`.
        objects_dir: BOP models folder of the objects; None: :func:`default_objects_dir`.
        images: number of held-out test images.
        seed: seed of the test scenes and of the estimator's generators; must differ from
            :data:`TRAIN_SEED`.
        use_depth: RGB-D mode (depth crops to the estimator, depth adjustment on).
        device: torch device.
        width, height: test image size, pixels.
        crop_res: crop side, pixels (a multiple of 32; 224 as trained).
        tta: four-rotation test-time augmentation of the query model.
        n_surface_samples: even surface samples per object (the authors: about 75,000).
        estimator: ``surfemb_core.pose.EstimatorConfig``; None: its defaults (with the depth
            adjustment only in RGB-D mode).
        synth_overrides: extra ``SynthConfig`` fields for the test scenes (e.g. a smaller
            ``targets_per_image`` in tests); the defaults are the training generator's.
        sheet_images: at most this many images on the outline sheet.
        n_pixels: query pixels whose correspondence distributions are drawn.
        offline: replay without DDS (the node's per-frame path in this process).
        rate_hz: frame rate of the bag's stamps.
        pipeline_factory: test seam of the node (``PipelineParams -> FramePipeline``, e.g. an
            oracle); None: the node loads the checkpoint.
    """

    out: Path = Path("out/demo")
    checkpoint: Path | None = None
    objects_dir: Path | None = None
    images: int = 8
    seed: int = 7
    use_depth: bool = False
    device: str = "cpu"
    width: int = 640
    height: int = 480
    crop_res: int = 224
    tta: bool = True
    n_surface_samples: int = 75_000
    estimator: object | None = None
    synth_overrides: dict = field(default_factory=dict)
    sheet_images: int = 8
    n_pixels: int = 3
    offline: bool = False
    rate_hz: float = 2.0
    pipeline_factory: object | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.images < 1:
            raise ConfigError(f"images must be >= 1, got {self.images}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.seed == TRAIN_SEED:
            raise ConfigError(
                f"seed {self.seed} is the seed of the checkpoint's synthetic training data: "
                "those scenes are not held out; choose another seed (default 7)")
        if self.sheet_images < 1 or self.n_pixels < 1:
            raise ConfigError("sheet_images and n_pixels must be >= 1")


@dataclass(frozen=True)
class DemoSummary:
    """What :func:`run_demo` did and where it wrote it.

    Attributes:
        out: output folder.
        data_root: BOP dataset root of the test scenes (``split`` inside).
        split: split folder name.
        checkpoint: the checkpoint used.
        n_images: test images processed.
        n_crops: detections (GT boxes) run through the model.
        n_poses: poses estimated (the others: "no pose").
        mean_time_per_image_s: mean inference time per image (crops + model + estimator),
            seconds, as written in the results CSV.
        eval: ``EvalReport.to_dict()`` (AR figures, per object, curves).
        table: the printed AR table.
        files: name -> path of every file written (results, eval, PNGs).
        stage_seconds: wall time of each demo step, seconds.
        warnings: warnings of the inference run.
    """

    out: Path
    data_root: Path
    split: str
    checkpoint: Path
    n_images: int
    n_crops: int
    n_poses: int
    mean_time_per_image_s: float
    eval: dict
    table: str
    files: dict[str, Path]
    stage_seconds: dict[str, float]
    warnings: tuple[str, ...] = ()
    mode: str = "dds"
    frames_per_s: float = 0.0
    wall_s: float = 0.0

    @property
    def average_recall(self) -> float | None:
        """BOP19 AR (None when VSD could not be computed)."""
        return self.eval.get("bop19_average_recall")

    def text(self) -> str:
        """A short human-readable summary (what the CLI prints last)."""
        def f(v):
            return "n/a" if v is None else f"{v:.3f}"

        e = self.eval
        how = "through surfemb_node over DDS (loopback)" if self.mode == "dds" else \
            "offline (the node's per-frame path, no DDS)"
        lines = [
            f"demo: {self.n_images} held-out test images, {self.n_crops} objects "
            f"(GT boxes), {self.n_poses} poses, {how}; checkpoint {self.checkpoint}",
            f"  time per image: {self.mean_time_per_image_s:.2f} s (frame in -> poses out); "
            f"replay {self.frames_per_s:.3g} frames/s; whole demo {self.wall_s:.0f} s",
            f"  AR {f(e.get('bop19_average_recall'))}  (VSD {f(e.get('bop19_average_recall_vsd'))}"
            f", MSSD {f(e.get('bop19_average_recall_mssd'))}, "
            f"MSPD {f(e.get('bop19_average_recall_mspd'))}),  ADD(-S) recall "
            f"{f(e.get('add_s_recall'))}",
            "  steps: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.stage_seconds.items()),
        ]
        if self.warnings:
            lines.append(f"  warnings: {len(self.warnings)} (listed in summary.json); first: "
                         f"{self.warnings[0]}")
        lines += ["  files:"]
        lines += [f"    {k:<14} {p}" for k, p in self.files.items()]
        bag = self.files.get("bag")
        if bag is not None:
            lines += [
                f"  open the output bag in Foxglove: File > Open local file(s) > "
                f"{next(Path(bag).glob('*.mcap'), bag)}",
                f"    then Layout > Import from file > {foxglove_layout()} "
                "(overlay image, 3D mesh markers in the camera frame, diagnostics)"]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready summary (without the curves)."""
        e = {k: v for k, v in self.eval.items() if k != "curves"}
        return {"out": str(self.out), "data_root": str(self.data_root), "split": self.split,
                "checkpoint": str(self.checkpoint), "n_images": self.n_images,
                "n_crops": self.n_crops, "n_poses": self.n_poses,
                "mean_time_per_image_s": self.mean_time_per_image_s, "eval": e,
                "files": {k: str(v) for k, v in self.files.items()},
                "stage_seconds": {k: round(v, 3) for k, v in self.stage_seconds.items()},
                "warnings": list(self.warnings), "mode": self.mode,
                "frames_per_s": self.frames_per_s, "wall_s": round(self.wall_s, 3)}


def _say(echo: Callable[[str], None] | None, text: str) -> None:
    if echo is not None:
        echo(text)
    else:
        log.info(text)


def make_test_scenes(config: DemoConfig, progress: bool = False):
    """Step 1: render the held-out test scenes into ``OUT/data/test`` (resumable).

    An earlier demo run's scenes with other settings (another seed, size or objects) are
    replaced: ``OUT/data`` is the demo's own folder.

    Returns:
        (SynthSummary, {obj_id: ObjectModel} of the data set's ``models`` folder).
    """
    from surfemb_core.data.synth.config import SynthConfig
    from surfemb_core.data.synth.run import generate_dataset, load_object_set
    from surfemb_core.objects import load_bop_models

    objects_dir = Path(config.objects_dir or default_objects_dir())
    objects, models_src = load_object_set(objects_dir)
    fields = dict(seed=config.seed, width=config.width, height=config.height)
    fields.update(config.synth_overrides)
    cfg = SynthConfig(**fields)
    root = config.out / "data"
    kwargs = dict(cfg=cfg, split=DEMO_SPLIT, workers=1, models_src=models_src,
                  progress=progress)
    try:
        summary = generate_dataset(objects, root, config.images, **kwargs)
    except ConfigError as err:
        log.warning("%s: %s; rendering the demo's test scenes again", root, err)
        shutil.rmtree(root / "models", ignore_errors=True)  # the objects may have changed too
        summary = generate_dataset(objects, root, config.images, overwrite=True, **kwargs)
    return summary, load_bop_models(root / "models")


def missing_checkpoint_error(path: Path) -> MissingFileError:
    """The error for an absent checkpoint: names the file and what to do."""
    err = MissingFileError(path, "demo checkpoint")
    err.args = (f"{err}; pass --checkpoint PATH (a project checkpoint from `surfemb train` or "
                "`surfemb import-checkpoint`), or put the embedded one at that path",)
    return err


def load_demo_checkpoint(path: Path, objects: dict, device: str):
    """Load the demo checkpoint, checked against the objects (mesh hashes, normalisation).

    Returns:
        LoadedCheckpoint.

    Raises:
        MissingFileError: the file does not exist (the message names it).
        CheckpointError: not a project checkpoint, or none of the objects is in it.
    """
    from surfemb_core.models.checkpoint import load_checkpoint, read_spec

    path = Path(path)
    if not path.is_file():
        raise missing_checkpoint_error(path)
    spec = read_spec(path)
    ids = {int(d["id"]) for d in spec.get("objects", [])}
    usable = {i: o for i, o in objects.items() if i in ids}
    if not usable:
        raise CheckpointError(f"{path}: none of the demo objects {sorted(objects)} is in the "
                              f"checkpoint (ids {sorted(ids)})")
    return load_checkpoint(path, usable, map_location=device)


def _estimator_config(config: DemoConfig):
    from surfemb_core.pose import EstimatorConfig

    if config.estimator is not None:
        est = config.estimator
        if not isinstance(est, EstimatorConfig):
            raise ConfigError(f"DemoConfig.estimator must be an EstimatorConfig, got "
                              f"{type(est).__name__}")
        return est if config.use_depth else replace(est, depth_adjust=False)
    return EstimatorConfig(depth_adjust=bool(config.use_depth))


def node_parameters(config: DemoConfig, checkpoint: Path) -> dict:
    """The node's parameters (name -> value) for the demo's settings."""
    params = {"checkpoint": str(checkpoint), "device": config.device, "tta": config.tta,
              "crop_res": config.crop_res, "use_depth": bool(config.use_depth),
              "seed": config.seed, "n_surface_samples": config.n_surface_samples}
    if config.objects_dir is not None:
        raise ConfigError("the demo replays through the node, which reads an objects YAML: "
                          "objects_dir is not supported any more (use the node's "
                          "objects_file parameter with surfemb bag replay)")
    for f in fields(_estimator_config(config)):
        v = getattr(_estimator_config(config), f.name)
        params[f"estimator.{f.name}"] = list(v) if isinstance(v, tuple) else v
    return params


def _overlay_pictures(bag_dir: Path, out: Path, limit: int) -> tuple[list[Path], object]:
    """The node's overlay images of the output bag as PNGs, and their contact sheet."""
    from surfemb_core.io import save_png
    from surfemb_core.viz.outlines import contact_sheet
    from surfemb_ros.bag.io import open_bag
    from surfemb_ros.bag.types import deserialize
    from surfemb_ros.conversions import color_to_rgb, image_to_numpy

    bag = open_bag(bag_dir)
    paths, tiles, caps = [], [], []
    for i, m in enumerate(bag.messages(["/surfemb_node/debug/overlay"])):
        msg = deserialize(m.data, m.msgtype)
        arr, enc = image_to_numpy(msg)
        rgb = np.ascontiguousarray(color_to_rgb(arr, enc))
        paths.append(save_png(out / f"{i:04d}.png", rgb))
        if len(tiles) < limit:
            tiles.append(rgb)
            caps.append(f"frame {i} (node overlay)")
    sheet = contact_sheet(tiles, caps, cols=4, thumb_width=400) if tiles else None
    return paths, sheet


def run_demo(config: DemoConfig = DemoConfig(), progress: bool = False,
             echo: Callable[[str], None] | None = None) -> DemoSummary:
    """Run the main job (see the module docstring) and return what it wrote.

    Args:
        config: settings.
        progress: tqdm progress bars for the long loops (synthesis, replay, pictures).
        echo: called with a line of text at each step (e.g. ``print``); None: logging only.

    Returns:
        DemoSummary.

    Raises:
        MissingFileError: the checkpoint does not exist (before anything is rendered).
        CheckpointError: the checkpoint does not fit the demo objects.
        ConfigError: bad settings.
        KeyboardInterrupt: Ctrl-C; the output bag is closed (readable).
    """
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import read_results_csv
    from surfemb_core.eval.plots import plot_recall_curves
    from surfemb_core.io import save_png
    from surfemb_core.render.renderer import get_renderer
    from surfemb_core.viz.demo_pictures import embedding_sheet, outline_sheet
    from surfemb_ros.bag.cli import ros_environment
    from surfemb_ros.bag.from_bop import FromBopConfig, bop_to_bag
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    t_all = time.perf_counter()
    out = config.out
    ckpt_path = Path(config.checkpoint or default_checkpoint())
    # fail before any rendering when the checkpoint is absent
    if not ckpt_path.is_file():
        raise missing_checkpoint_error(ckpt_path)
    params = node_parameters(config, ckpt_path)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    files: dict[str, Path] = {}

    # 1. held-out test scenes
    t = time.perf_counter()
    _say(echo, f"[1/5] test scenes: {config.images} held-out synthetic images (seed "
               f"{config.seed}) -> {out / 'data' / DEMO_SPLIT}")
    synth, objects = make_test_scenes(config, progress)
    root = synth.root
    split = BopSplit(root, DEMO_SPLIT)
    images = sorted(split.images())[: config.images]
    times["synth"] = time.perf_counter() - t
    if synth.n_new:
        _say(echo, f"      rendered {synth.n_new} image(s), {synth.images_per_s:.1f} img/s")
    else:
        _say(echo, "      already there")
    ck = load_demo_checkpoint(ckpt_path, objects, config.device)
    usable = {i: o for i, o in objects.items() if i in set(ck.model.obj_ids)}

    # 2. the bag
    t = time.perf_counter()
    ros_environment()
    in_bag = out / "scenes_bag"
    shutil.rmtree(in_bag, ignore_errors=True)
    _say(echo, f"[2/5] bag: surfemb bag from-bop -> {in_bag} (colour, depth, camera info, "
               f"GT boxes as detections, ground truth; {config.rate_hz:g} Hz)")
    bop_to_bag(FromBopConfig(dataset=root, split=DEMO_SPLIT, out=in_bag, depth=True,
                             rate_hz=config.rate_hz, images=images), progress=progress)
    files["input_bag"] = in_bag
    times["bag"] = time.perf_counter() - t

    # 3. replay through the node
    t = time.perf_counter()
    mode = "offline" if config.offline else "dds"
    how = ("offline, no DDS" if config.offline else
           "publisher -> surfemb_node -> subscriber over DDS on loopback")
    _say(echo, f"[3/5] replay: {how}; {config.crop_res} px crops, "
               f"TTA {'on' if config.tta else 'off'}, "
               f"{'RGB-D' if config.use_depth else 'RGB'}, "
               f"{params['estimator.n_samples']} hypotheses, device {config.device}")
    rep = replay_bag(ReplayConfig(bag=in_bag, out=out, mode=mode, params=params, fresh=True),
                     pipeline_factory=config.pipeline_factory, progress=progress,
                     echo=lambda _: None)  # the demo prints the table itself
    files.update({"results": rep.files["results"], "bag": rep.files["bag"]})
    times["replay"] = time.perf_counter() - t
    results = read_results_csv(out / "results.csv")
    n_crops = sum(1 for k in images for i in split.gt_info(*k)
                  if i.visib_fract >= 0.1 and i.px_count_visib > 0)  # the GT boxes
    _say(echo, f"      {rep.processed} frames, {n_crops} detections, "
               f"{len(results)} poses, {rep.fps:.3g} frames/s")

    # 4. evaluation (done by the replay against the bag's ground truth)
    _say(echo, "[4/5] evaluation: BOP19 AR (VSD, MSSD, MSPD) and ADD(-S)")
    ev = dict(rep.eval or {})
    files["eval"] = out / "eval.json"
    if rep.report is not None:
        files["recall_curves"] = save_png(out / "recall_curves.png",
                                          plot_recall_curves(rep.report.curves))
    table = rep.table or ""
    if echo is not None and table:
        echo(table)
    times_img = [r.time_s for r in results]
    mean_t = float(np.mean(times_img)) if times_img else float("nan")

    # 5. pictures
    t = time.perf_counter()
    _say(echo, "[5/5] pictures: outlines (green estimate, red ground truth), embeddings, "
               "the node's overlays")
    renderer = get_renderer()
    files["outlines"] = save_png(out / "outlines.png", outline_sheet(
        split, usable, results, images[: config.sheet_images], renderer, progress=progress))
    emb = embedding_sheet(split, usable, ck.model, ck.normalisation, images, renderer,
                          crop_res=config.crop_res, tta=config.tta, device=config.device,
                          n_surface_samples=config.n_surface_samples, seed=config.seed,
                          n_pixels=config.n_pixels)
    if emb is not None:
        files["embeddings"] = save_png(out / "embeddings.png", emb)
    else:
        log.warning("no instance visible enough for the embedding picture")
    shutil.rmtree(out / "overlays", ignore_errors=True)
    ov, sheet = _overlay_pictures(rep.files["bag"], out / "overlays", config.sheet_images)
    if sheet is not None:
        files["overlays"] = save_png(out / "overlays.png", sheet)
        files["overlay_pngs"] = out / "overlays"
    times["pictures"] = time.perf_counter() - t

    files["summary"] = out / "summary.json"
    summary = DemoSummary(
        out=out, data_root=root, split=DEMO_SPLIT, checkpoint=ckpt_path, n_images=len(images),
        n_crops=n_crops, n_poses=len(results), mean_time_per_image_s=mean_t, eval=ev,
        table=table, files=files, stage_seconds=times, warnings=tuple(rep.warnings),
        mode=mode, frames_per_s=rep.fps, wall_s=time.perf_counter() - t_all)
    files["summary"].write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    _say(echo, "summary")
    return summary
