# Topic mapping of `surfemb bag from-bop` / `surfemb bag replay` (these are the defaults).
# role: topic in the bag ("" or null: the bag has none). Types:
#   image: sensor_msgs/msg/Image (rgb8, bgr8, mono8)    camera_info: sensor_msgs/msg/CameraInfo
#   depth: sensor_msgs/msg/Image (16UC1 mm, 32FC1 m)     detections: vision_msgs/msg/Detection2DArray
#   ground_truth: vision_msgs/msg/Detection3DArray (score = visible fraction; from-bop writes it)
image: /camera/color/image_raw
camera_info: /camera/color/camera_info
depth: /camera/aligned_depth_to_color/image_raw
detections: /detections
ground_truth: /ground_truth/detections
# header frame id written by from-bop (the camera's optical frame)
frame_id: camera_color_optical_frame
# seconds a depth / camera_info / detections stamp may differ from the colour image's (0: equal)
slop_s: 0.0
