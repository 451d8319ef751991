"""rosbag2 bags stored as MCAP: write BOP scenes as bags, replay bags through the node, evaluate.

Modules:

* :mod:`surfemb_ros.bag.types`: message types by name (rclpy classes, rosbag2 schema text and
  type hashes from the ROS Jazzy definitions plus the packages in ``interfaces/``).
* :mod:`surfemb_ros.bag.io`: :class:`BagWriter` and :func:`open_bag` (rosbag2 folders, bare
  ``.mcap`` files, and the recovery of a folder whose writer was killed).
* :mod:`surfemb_ros.bag.topics`: the topic mapping (which topic holds the colour image, depth,
  camera info, detections, ground truth).
* :mod:`surfemb_ros.bag.frames`: a bag's messages grouped into frames (one per colour image).
* :mod:`surfemb_ros.bag.from_bop`: ``surfemb bag from-bop``.
* :mod:`surfemb_ros.bag.replay`: ``surfemb bag replay`` (over DDS through the node, or offline).
* :mod:`surfemb_ros.bag.info`: ``surfemb bag info``.
* :mod:`surfemb_ros.bag.cli`: the command line.

Serialisation is rclpy's (``rclpy.serialization``); the container is ``rosbags``' rosbag2 writer
and reader; bare and partial MCAP files are read with ``mcap`` (see docs/demo.md).
"""
