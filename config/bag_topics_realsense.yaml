# Topic mapping for a bag recorded from realsense2_camera (ROS 2 Jazzy, 4.x defaults:
# namespace /camera, node camera, align_depth.enable:=true) and a 2D detector publishing
# vision_msgs/Detection2DArray on /detections_output (e.g. isaac_ros_yolov8). The detector's
# class ids must be listed in the objects YAML (`class_ids:` per object).
#   surfemb bag replay robot_bag --out out/robot --topics config/bag_topics_realsense.yaml
image: /camera/camera/color/image_raw
camera_info: /camera/camera/color/camera_info
depth: /camera/camera/aligned_depth_to_color/image_raw
detections: /detections_output
ground_truth: ""
frame_id: camera_color_optical_frame
# drivers stamp colour and depth apart by a few ms; detectors copy the colour image's header
slop_s: 0.02
