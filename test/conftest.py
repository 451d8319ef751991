"""Project-wide pytest set-up.

The environment is fixed here, at import of this file and so before any test module can import
rclpy: ROS discovery stays on this machine and every test run gets a ROS domain of its own, so a
plain ``pytest`` is as safe as ``bash scripts/test.sh``.
"""

from __future__ import annotations

import os
import warnings

_RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
if os.environ.get(_RANGE, "LOCALHOST") != "LOCALHOST":
    warnings.warn(
        f"{_RANGE}={os.environ[_RANGE]!r} replaced by LOCALHOST: tests never leave the machine",
        stacklevel=1,
    )
os.environ[_RANGE] = "LOCALHOST"
# 10..99: valid for Fast DDS on Linux; distinct per process so parallel runs do not see each other.
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 10))
# Under pytest-xdist every worker (gw0, gw1, ...) gets domains of its own: worker N owns the two
# domains base + 2N and base + 2N + 1 (mod 90, in 10..99), because a test may put a child process
# on "its domain + 1" (test/surfemb_ros/bag/test_interrupt.py); two workers' graphs never meet.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
if _WORKER.startswith("gw") and _WORKER[2:].isdigit():
    _base = int(os.environ["ROS_DOMAIN_ID"]) - 10
    os.environ["ROS_DOMAIN_ID"] = str((_base + 2 * int(_WORKER[2:])) % 90 + 10)
# albumentations contacts the internet at import unless told not to (SPEC §8).
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

import pytest  # noqa: E402


@pytest.fixture
def ros_context():
    """A fresh, initialised ``rclpy.Context`` for one test, shut down afterwards.

    Skips the test when rclpy cannot be imported.

    Yields:
        rclpy.Context: initialised with this run's ROS_DOMAIN_ID.
    """
    rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)


def _one_thread():
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def one_torch_thread():
    """Run a test with one torch thread (tiny models are fastest so), restoring the count after.

    Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    yield from _one_thread()


@pytest.fixture(scope="module")
def one_torch_thread_module():
    """``one_torch_thread`` for a whole module, so module-scoped fixtures run with it too.

    Use with ``@pytest.fixture(autouse=True, scope="module")`` or ``usefixtures``.
    """
    yield from _one_thread()


@pytest.fixture(autouse=True, scope="session")
def _surfemb_cache(tmp_path_factory):
    """Point ``SURFEMB_CACHE`` (surface samples, keys) at a temporary folder for the session,
    so tests never write into the user's ``~/.cache/surfemb``; subprocesses inherit it.

    Under pytest-xdist the folder is the run's (beside the workers' own temporary folders) and
    shared by all workers, so a sample set one worker made is read by the others (cache files
    are written atomically, so a worker reads the old or the new file, never half of one)."""
    before = os.environ.get("SURFEMB_CACHE")
    if _WORKER:
        cache = tmp_path_factory.getbasetemp().parent / "surfemb_cache"
        cache.mkdir(exist_ok=True)
    else:
        cache = tmp_path_factory.mktemp("surfemb_cache")
    os.environ["SURFEMB_CACHE"] = str(cache)
    yield
    if before is None:
        os.environ.pop("SURFEMB_CACHE", None)
    else:
        os.environ["SURFEMB_CACHE"] = before


# Under pytest-xdist (scripts/test.sh: two workers, whole files per worker, in collection order
# with --no-loadscope-reorder) the longest files go first, so that the short ones fill in at the
# end and both workers finish together. Measured on the 2-core machine (wall s, serial, load 2):
# each about 30-85 s. A stale list only costs balance, never a test.
_LONGEST_FIRST = (
    "test/surfemb_core/pose/test_pose_estimator.py",
    "test/surfemb_ros/bag/test_interrupt.py",
    "test/surfemb_core/train/test_train_trainer.py",
    "test/surfemb_ros/test_node.py",
    "test/surfemb_ros/bag/test_replay.py",
    "test/surfemb_core/data/test_synth_dataset.py",
    "test/surfemb_core/train/test_train_distributed.py",
    "test/surfemb_core/test_demo.py",
)


def pytest_collection_modifyitems(config, items):
    """Under xdist, move the files of ``_LONGEST_FIRST`` to the front (stable: the order inside
    every file, and among the other files, is kept). A plain run keeps pytest's order."""
    if not _WORKER:
        return
    rank = {path: i for i, path in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))
