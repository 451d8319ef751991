"""A replay in a child process, for the interruption tests (SIGINT, SIGKILL).

Usage: python replay_child.py BAG OUT DATASET SPLIT DELAY_S [MODE]

The pipeline is the oracle of the test seam (``conftest.OracleFactory``), each frame made
``DELAY_S`` seconds slower so that the parent can interrupt the run between frames.
Exit code 130 after Ctrl-C, like ``surfemb``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest import FAST_PARAMS, OracleFactory  # noqa: E402


class SlowOracle(OracleFactory):
    def __init__(self, root, split, delay):
        super().__init__(root, split)
        self.delay = delay

    def __call__(self, params):
        pipe = super().__call__(params)
        process = pipe.process

        def slow(frame, seed_key, priors=None):
            time.sleep(self.delay)
            return process(frame, seed_key, priors)

        pipe.process = slow
        return pipe


def main() -> int:
    import signal

    import torch

    # a launcher may start us with SIGINT ignored (asynchronous jobs of non-interactive shells);
    # then Python installs no KeyboardInterrupt handler and the test's Ctrl-C would be lost
    signal.signal(signal.SIGINT, signal.default_int_handler)

    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    torch.set_num_threads(1)
    bag, out, root, split, delay = sys.argv[1:6]
    mode = sys.argv[6] if len(sys.argv) > 6 else "dds"
    try:
        replay_bag(ReplayConfig(bag=Path(bag), out=Path(out), mode=mode, params=FAST_PARAMS),
                   pipeline_factory=SlowOracle(root, split, float(delay)))
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
