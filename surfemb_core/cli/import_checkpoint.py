"""``surfemb import-checkpoint``: convert an authors' SurfEmb checkpoint to the project's format.

Example::

    surfemb import-checkpoint --authors tless-2rs64lwh.compact.ckpt \\
        --obj-ids 1,2,...,30 --objects /data/bop/tless/models --out tless.pt

``--obj-ids`` are the ids in the authors' object-index order (the sorted ids of the dataset's
models); they are not in the file. ``--objects`` (a BOP models folder or an objects YAML) adds
names, mesh hashes and normalisation to the spec, so that loading later checks the meshes.
``--print-spec FILE`` prints the spec of a project checkpoint and exits.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch

from surfemb_core.errors import ConfigError

log = logging.getLogger(__name__)


def parse_ids(text: str) -> list[int]:
    """"1,2,5-7" -> [1, 2, 5, 6, 7]."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                ids.extend(range(int(a), int(b) + 1))
            else:
                ids.append(int(part))
    except ValueError:
        raise ConfigError(f"--obj-ids must be integers like '1,2,5-7', got {text!r}") from None
    if not ids:
        raise ConfigError("--obj-ids is empty")
    return ids


def load_object_models(path: str | Path) -> dict:
    """ObjectModels from a BOP models folder or an objects YAML (``objects.load_objects``)."""
    from surfemb_core.objects import load_objects

    return load_objects(path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--authors", type=Path, help="authors' .ckpt or compact checkpoint")
    parser.add_argument("--obj-ids", help="object ids in the file's order, e.g. 1,2,3 or 1-30")
    parser.add_argument("--out", type=Path, help="project checkpoint to write (.pt)")
    parser.add_argument("--objects", type=Path, default=None,
                        help="BOP models folder or objects YAML: names, mesh hashes, centres")
    parser.add_argument("--fp16", action="store_true", help="store tensors as float16")
    parser.add_argument("--print-spec", type=Path, default=None, metavar="CKPT",
                        help="print the spec of a project checkpoint and exit")


def run(args: argparse.Namespace) -> int:
    from surfemb_core.models.authors import import_authors_state_dict, read_authors_checkpoint
    from surfemb_core.models.checkpoint import file_size_mb, read_spec, save_checkpoint, spec_json

    if args.print_spec is not None:
        print(spec_json(read_spec(args.print_spec)))
        return 0
    if args.authors is None or args.obj_ids is None or args.out is None:
        raise ConfigError("--authors, --obj-ids and --out are required")
    obj_ids = parse_ids(args.obj_ids)
    raw = read_authors_checkpoint(args.authors)
    model, report = import_authors_state_dict(raw.state_dict, raw.hparams, obj_ids,
                                              where=str(args.authors))
    objects = None
    if args.objects is not None:
        models = load_object_models(args.objects)
        missing = [i for i in obj_ids if i not in models]
        if missing:
            raise ConfigError(f"{args.objects}: no object models for ids {missing}")
        objects = [models[i] for i in obj_ids]
    training = {"authors_hparams": json.loads(json.dumps(report.hparams, default=str)),
                "authors_file_kind": raw.kind}
    path = save_checkpoint(args.out, model, objects=objects, training=training,
                           step=raw.global_step,
                           source=f"authors:{Path(args.authors).name}",
                           dtype=torch.float16 if args.fp16 else None)
    print(f"imported {report.n_tensors} tensors ({report.n_mapped} mapped, "
          f"{report.n_duplicates} duplicate encoder tensors verified equal) for objects "
          f"{obj_ids} -> {path} ({file_size_mb(path):.1f} MB)")
    if objects is None:
        log.warning("no --objects given: the spec has no mesh hashes or normalisation; "
                    "loading will not check the meshes")
    return 0
