"""An append-only, resumable BOP19 results CSV: one durable write per image.

``surfemb infer`` writes the rows of each image with a single ``write`` followed by ``flush``
and ``fsync``, then records the image in a side file ``<csv>.done`` (one ``scene_id im_id`` per
line, also fsynced). On resume:

* a trailing line without its newline (a kill in the middle of a write) is dropped;
* rows of images not listed in ``.done`` (at most the last image, cut short by a kill between
  its rows and its ``.done`` line) are dropped, and the image is done again;
* images listed in ``.done`` are skipped, including images that produced no rows.

A CSV without its ``.done`` file (written by another tool) counts every image in it as done.
Rows are formatted by :func:`surfemb_core.bop.results.format_results_csv` (BOP19 exactly).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from surfemb_core.bop.results import RESULTS_HEADER, PoseResult, format_results_csv
from surfemb_core.errors import MalformedFileError
from surfemb_core.io import append_durable, atomic_write_text

log = logging.getLogger(__name__)


def _parse_key(line: str) -> tuple[int, int] | None:
    parts = line.split(",", 2)
    if len(parts) < 3:
        return None
    try:
        return int(parts[0]), int(parts[1])
    except ValueError:
        return None


class ResultsLog:
    """Resumable writer of a BOP19 results CSV.

    Args:
        path: the results CSV (created with its header when absent).
        resume: keep what is there (True) or start afresh (False: both files are replaced).

    Attributes:
        done: (scene_id, im_id) pairs already processed.
    """

    def __init__(self, path: str | os.PathLike, resume: bool = True):
        self.path = Path(path)
        self.done_path = self.path.with_name(self.path.name + ".done")
        self.done: set[tuple[int, int]] = set()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not resume:
            for p in (self.path, self.done_path):
                if p.exists():
                    p.unlink()
        if self.path.exists():
            self._recover()
        else:
            append_durable(self.path, RESULTS_HEADER + "\n")
            if self.done_path.exists():
                self.done_path.unlink()

    def _recover(self) -> None:
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        partial = lines.pop()  # text after the last newline ("" when the file ends cleanly)
        if partial:
            log.warning("%s: dropping a partial last line (interrupted write): %r",
                        self.path, partial[:80])
        has_done_file = self.done_path.exists()
        done: set[tuple[int, int]] = set()
        if has_done_file:
            dtext = self.done_path.read_text(encoding="utf-8")
            dlines = dtext.split("\n")
            if dlines and dlines[-1]:
                dlines.pop()  # partial line of the side file
            for dl in dlines:
                f = dl.split()
                if len(f) == 2 and f[0].lstrip("-").isdigit() and f[1].lstrip("-").isdigit():
                    done.add((int(f[0]), int(f[1])))
        kept = []
        dropped = set()
        for i, line in enumerate(lines):
            if i == 0 and line.replace(" ", "") == RESULTS_HEADER:
                continue
            if not line.strip():
                continue
            key = _parse_key(line)
            if key is None:
                raise MalformedFileError(self.path, "not a results row", field=f"line {i + 1}",
                                         value=line[:80])
            if has_done_file and key not in done:
                dropped.add(key)
                continue
            kept.append(line)
            done.add(key)
        if dropped:
            log.warning("%s: dropping the rows of unfinished image(s) %s; they are redone",
                        self.path, sorted(dropped))
        if partial or dropped or not lines or lines[0].replace(" ", "") != RESULTS_HEADER:
            atomic_write_text(self.path, "\n".join([RESULTS_HEADER, *kept]) + "\n")
        if not has_done_file:
            # adopt a CSV written elsewhere: every image in it counts as done
            append_durable(self.done_path, "".join(f"{s} {i}\n" for s, i in sorted(done)))
        self.done = done

    def is_done(self, scene_id: int, im_id: int) -> bool:
        return (int(scene_id), int(im_id)) in self.done

    def append_image(self, scene_id: int, im_id: int, rows: Sequence[PoseResult]) -> None:
        """Write one image's rows durably (one write + fsync), then mark the image done.

        Raises:
            MalformedFileError: a row belongs to another image or the times differ.
        """
        key = (int(scene_id), int(im_id))
        for r in rows:
            if (r.scene_id, r.im_id) != key:
                raise MalformedFileError(self.path, f"row of image {(r.scene_id, r.im_id)} "
                                         f"given for image {key}")
        if rows:
            body = format_results_csv(rows, self.path).split("\n", 1)[1]
            append_durable(self.path, body)
        append_durable(self.done_path, f"{key[0]} {key[1]}\n")
        self.done.add(key)
