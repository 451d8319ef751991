"""``surfemb synth``: render synthetic training scenes from CAD models as a BOP dataset.

Example::

    surfemb synth --models surfemb_core/assets/objects --out data/synth --split train_pbr \\
        --images 2000 --seed 0 --workers 2 --preview synth_preview.png

The output folder is a BOP dataset root (``models/`` + ``train_pbr/``) that ``surfemb train``
reads like BOP's own ``train_pbr``. Rerunning the same command resumes an interrupted run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from surfemb_core.data.synth.config import SynthConfig

    d = SynthConfig()
    p.add_argument("--models", required=False, default=None,
                   help="BOP models folder (models_info.json + obj_XXXXXX.ply) or objects YAML")
    p.add_argument("--objects-yaml", default=None,
                   help="objects YAML (id, name, mesh, units); alternative to --models")
    p.add_argument("--out", required=True, help="output dataset root (created)")
    p.add_argument("--split", default="train_pbr", help="split folder name (default train_pbr)")
    p.add_argument("--images", type=int, required=True, help="number of images in the data set")
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    p.add_argument("--workers", type=int, default=None,
                   help="rendering processes (default: min(2, CPU count))")
    p.add_argument("--obj-ids", type=int, nargs="+", default=None,
                   help="target object ids (default all); the others become distractors")
    p.add_argument("--distractors", default=None,
                   help="extra distractor meshes: a BOP models folder or objects YAML")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--images-per-scene", type=int, default=d.images_per_scene)
    p.add_argument("--targets", type=int, nargs=2, default=list(d.targets_per_image),
                   metavar=("MIN", "MAX"), help="target instances per image (with repeats)")
    p.add_argument("--n-distractors", type=int, nargs=2, default=list(d.distractors_per_image),
                   metavar=("MIN", "MAX"), help="distractor instances per image")
    p.add_argument("--fx", type=float, nargs=2, default=list(d.fx_range), metavar=("MIN", "MAX"),
                   help="focal length range, px")
    p.add_argument("--size", type=float, nargs=2, default=list(d.size_range),
                   metavar=("MIN", "MAX"), help="projected diameter / image height range")
    p.add_argument("--depth-scale", type=float, default=d.depth_scale,
                   help="mm per depth png unit (default 0.1)")
    real = p.add_argument_group("closer to real photographs (all off by default)")
    real.add_argument("--shadows", action="store_true",
                      help="shadow mapping from the strongest light of each image")
    real.add_argument("--support-plane", action="store_true",
                      help="tabletop scenes: objects rest in stable poses on a random plane")
    real.add_argument("--sensor-effects", type=float, default=d.sensor_effects, metavar="P",
                      help="probability of each camera effect (exposure, white balance, defocus, "
                           "noise, JPEG); 0 = none")
    real.add_argument("--extra-backgrounds", action="store_true",
                      help="more background texture kinds (wood, tiles, blobs, weave)")
    real.add_argument("--realistic", action="store_true",
                      help="all of the above (--sensor-effects 0.5 unless given)")
    p.add_argument("--config", default=None,
                   help="JSON file of SynthConfig fields (overrides the flags above)")
    p.add_argument("--max-new", type=int, default=None,
                   help="render at most this many missing images now (resume later)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete an existing split of the same name first")
    p.add_argument("--preview", default=None, help="write a contact sheet PNG of a few images")
    p.add_argument("--preview-count", type=int, default=12, help="images on the contact sheet")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def synth_config(args: argparse.Namespace):
    """The ``SynthConfig`` of the parsed flags (``--config`` JSON fields override them)."""
    from surfemb_core.data.synth.config import SynthConfig

    fields = dict(
        seed=args.seed, width=args.width, height=args.height,
        images_per_scene=args.images_per_scene, targets_per_image=tuple(args.targets),
        distractors_per_image=tuple(args.n_distractors), fx_range=tuple(args.fx),
        size_range=tuple(args.size), depth_scale=args.depth_scale,
        shadows=args.shadows or args.realistic,
        support_plane=args.support_plane or args.realistic,
        sensor_effects=args.sensor_effects if args.sensor_effects > 0 or not args.realistic
        else 0.5,
        extra_backgrounds=args.extra_backgrounds or args.realistic,
    )
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            from surfemb_core.errors import MissingFileError

            raise MissingFileError(path, "synth config JSON")
        fields.update(json.loads(path.read_text()))
    return SynthConfig.from_dict(fields)


def run(args: argparse.Namespace) -> int:
    from surfemb_core.data.synth.run import generate_dataset, load_object_set, summary_dict
    from surfemb_core.errors import ConfigError

    if args.preview and args.images < 1:
        raise ConfigError(f"--preview needs at least one image (--images {args.images})")
    src = args.models or args.objects_yaml
    if src is None:
        raise ConfigError("give --models (BOP models folder or YAML) or --objects-yaml")
    if args.models and args.objects_yaml:
        raise ConfigError("give only one of --models and --objects-yaml")
    objects, models_src = load_object_set(src)
    if args.obj_ids:
        missing = sorted(set(args.obj_ids) - set(objects))
        if missing:
            raise ConfigError(f"--obj-ids {missing} not in {src} (has {sorted(objects)})")
        targets = {k: objects[k] for k in args.obj_ids}
    else:
        targets = dict(objects)
    distractors = {k: v for k, v in objects.items() if k not in targets}
    if args.distractors:
        extra, _ = load_object_set(args.distractors)
        clash = sorted(set(extra) & (set(targets) | set(distractors)))
        if clash:
            raise ConfigError(f"--distractors ids {clash} clash with the object ids of {src}")
        distractors.update(extra)
    cfg = synth_config(args)
    workers = args.workers if args.workers is not None else max(1, min(2, os.cpu_count() or 1))

    def _on_term(signum, frame):  # SIGTERM as Ctrl-C: commit what is done, then exit
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _on_term)
    summary = generate_dataset(
        targets, args.out, args.images, cfg, split=args.split, workers=workers,
        distractors=distractors, models_src=models_src, progress=not args.no_progress,
        max_new_images=args.max_new, overwrite=args.overwrite,
    )
    print(json.dumps(summary_dict(summary)))
    if args.preview:
        from surfemb_core.data.synth.preview import contact_sheet

        out = contact_sheet(Path(args.out), args.split, args.preview, n=args.preview_count)
        print(f"preview: {out}")
    return 0
