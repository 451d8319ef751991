"""Ground truth of a bag as a BOP split, for the core's evaluation (``eval.evaluate``).

:class:`BagGroundTruth` offers the methods of ``surfemb_core.bop.BopSplit`` that
``evaluate_results`` and ``targets_from_gt`` call (``images``, ``gt``, ``gt_info``,
``camera``, ``depth``, ``rgb``), filled from the frames of a bag: the ground-truth
``Detection3DArray`` of each frame (``surfemb_ros.conversions.detection3d_array_to_instances``:
class id -> object, pose in mm, score = visible fraction), the camera info's K, and the depth
image (decoded when the evaluation asks for it, for VSD). So the AR figures of a replay are
the core's BOP19 figures, computed exactly as ``surfemb eval`` computes them on the BOP files
(the only difference: ``scene_gt_info``'s pixel counts and boxes are not in the bag; the
evaluation uses only the visible fraction).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from surfemb_core.bop.io import InstanceGT, InstanceInfo, SceneCamera
from surfemb_core.errors import SurfEmbError
from surfemb_ros.bag import types as bag_types
from surfemb_ros.bag.frames import BagFrame


class NoDepthError(SurfEmbError):
    """A frame of the bag has no depth image (VSD cannot be computed for it)."""


class BagGroundTruth:
    """A ``BopSplit`` stand-in holding the ground truth of a bag's frames.

    Args:
        name: shown in messages (the bag's path).
        class_map: detector class id (str) -> obj_id of the ground-truth class ids.
    """

    def __init__(self, name: str, class_map: Mapping[str, int]):
        self.name = name
        self.class_map = dict(class_map)
        self._gt: dict[tuple[int, int], list[InstanceGT]] = {}
        self._info: dict[tuple[int, int], list[InstanceInfo]] = {}
        self._cam: dict[tuple[int, int], SceneCamera] = {}
        self._size: dict[tuple[int, int], tuple[int, int]] = {}
        self._depth: dict[tuple[int, int], object] = {}
        self.warnings: list[str] = []

    def __repr__(self) -> str:
        return f"BagGroundTruth({self.name!r}, {len(self._gt)} frames)"

    def add_frame(self, frame: BagFrame) -> None:
        """Decode the frame's ground truth and camera (the depth stays raw until asked)."""
        from surfemb_ros.conversions import camera_info_to_K, detection3d_array_to_instances

        if frame.ground_truth is None:
            return
        msg = bag_types.deserialize(frame.ground_truth.data, frame.ground_truth.msgtype)
        inst, warns = detection3d_array_to_instances(msg, self.class_map)
        self.warnings += [f"ground truth of frame {frame.key}: {w}" for w in warns]
        empty = np.full(4, -1)
        self._gt[frame.key] = [InstanceGT(o, p) for o, p, _, _ in inst]
        self._info[frame.key] = [InstanceInfo(empty, empty, 0, 0, 0, float(v))
                                 for _, _, v, _ in inst]
        cam = bag_types.deserialize(frame.camera_info.data, frame.camera_info.msgtype)
        self._cam[frame.key] = SceneCamera(camera_info_to_K(cam))
        self._size[frame.key] = (int(cam.width), int(cam.height))
        if frame.depth is not None:
            self._depth[frame.key] = frame.depth

    def images(self) -> Iterator[tuple[int, int]]:
        yield from sorted(self._gt)

    def __len__(self) -> int:
        return len(self._gt)

    def gt(self, scene_id: int, im_id: int) -> list[InstanceGT]:
        return self._gt[(scene_id, im_id)]

    def gt_info(self, scene_id: int, im_id: int) -> list[InstanceInfo]:
        return self._info[(scene_id, im_id)]

    def camera(self, scene_id: int, im_id: int) -> SceneCamera:
        return self._cam[(scene_id, im_id)]

    def depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W) float32 depth, mm (0 = none).

        Raises:
            NoDepthError: the frame has no depth image.
        """
        from surfemb_ros.conversions import depth_to_mm, image_to_numpy

        raw = self._depth.get((scene_id, im_id))
        if raw is None:
            raise NoDepthError(f"{self.name}: frame {(scene_id, im_id)} has no depth image")
        arr, enc = image_to_numpy(bag_types.deserialize(raw.data, raw.msgtype))
        return depth_to_mm(arr, enc)

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """A black image of the frame's size (the evaluation only reads its size)."""
        w, h = self._size[(scene_id, im_id)]
        return np.zeros((h, w, 3), np.uint8)
