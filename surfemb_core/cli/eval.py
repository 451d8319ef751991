"""``surfemb eval``: score a BOP19 results CSV (AR_VSD, AR_MSSD, AR_MSPD, AR, ADD(-S)).

Example::

    surfemb eval --results out/results.csv --dataset data/synth --split test --out out/eval

prints a table (per object and all targets pooled), writes ``OUT/scores.json`` and
``OUT/recall_curves.png``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", required=True, help="BOP19 results CSV")
    parser.add_argument("--dataset", required=True, help="BOP dataset root (models/, splits)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--targets", default=None,
                        help="test targets JSON (default: DATASET/test_targets_bop19.json if "
                             "present, else every GT instance at least 10%% visible)")
    parser.add_argument("--models", default=None,
                        help="models folder (default: DATASET/models); pass models_eval for "
                             "the BOP toolkit's exact vertices")
    parser.add_argument("--out", required=True, help="output folder (scores.json, PNG)")
    parser.add_argument("--metrics", default="vsd,mssd,mspd,add_s",
                        help="comma-separated subset of vsd,mssd,mspd,add_s")
    parser.add_argument("--only-result-images", action="store_true",
                        help="score only the images the results cover (those in the CSV and "
                             "in its .done file from surfemb infer), e.g. for a partial run")
    parser.add_argument("--vsd-delta", type=float, default=15.0,
                        help="VSD visibility tolerance, mm (BOP19: 15; ITODD: 5)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import read_results_csv, read_test_targets
    from surfemb_core.eval.evaluate import EvalConfig, evaluate_results
    from surfemb_core.eval.plots import plot_recall_curves
    from surfemb_core.io import save_png, write_json
    from surfemb_core.objects import load_bop_models

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)  # an unusable --out fails now, not after scoring
    root = Path(args.dataset)
    split = BopSplit(root, args.split)
    objects = load_bop_models(Path(args.models) if args.models else root / "models")
    results = read_results_csv(args.results)
    targets = None
    tpath = Path(args.targets) if args.targets else root / "test_targets_bop19.json"
    if args.targets or tpath.is_file():
        targets = read_test_targets(tpath)
        log.info("targets from %s (%d)", tpath, len(targets))
    else:
        log.info("no targets file: targets are the GT instances at least 10% visible")
    if args.only_result_images:
        from surfemb_core.eval.evaluate import targets_from_gt

        covered = {(r.scene_id, r.im_id) for r in results}
        done = Path(str(args.results) + ".done")
        if done.is_file():
            for line in done.read_text().splitlines():
                f = line.split()
                if len(f) == 2:
                    covered.add((int(f[0]), int(f[1])))
        if targets is None:
            targets = targets_from_gt(split, images=sorted(covered))
        else:
            targets = [t for t in targets if (t.scene_id, t.im_id) in covered]
        log.info("scoring the %d image(s) the results cover", len(covered))
    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    config = EvalConfig(metrics=metrics, vsd_delta=args.vsd_delta)
    report = evaluate_results(split, objects, results, targets, config,
                              progress=not args.no_progress)
    summary = report.to_dict()
    summary["results"] = str(Path(args.results))
    summary["dataset"] = str(root)
    summary["split"] = args.split
    write_json(out / "scores.json", summary)  # strict JSON: a recall with no target is null
    save_png(out / "recall_curves.png", plot_recall_curves(report.curves))
    print(report.table())
    for note in report.skipped[:10]:
        print(f"skipped: {note}")
    print(f"wrote {out / 'scores.json'} and {out / 'recall_curves.png'}")
    return 0
