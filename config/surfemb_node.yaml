# Parameters of surfemb_node for the embedded demo objects (mug, power_drill, can) and the
# embedded checkpoint:  surfemb_node --ros-args --params-file config/surfemb_node.yaml
# Every parameter, its range and meaning: docs/node.md (generated from surfemb_ros/params.py).
# Parameters not listed here keep their defaults (the core's EstimatorConfig defaults for
# estimator.*). The key "/**/surfemb_node" matches a node named surfemb_node in any namespace.
/**/surfemb_node:
  ros__parameters:
    autostart: true              # configure + activate at start-up (no lifecycle manager needed)
    executor: events             # rclpy EventsExecutor (C++); "single": SingleThreadedExecutor
    objects_file: ""             # "" = config/objects_demo.yaml (the embedded demo objects)
    checkpoint: ""               # "" = surfemb_core/assets/checkpoints/demo_small.pt
    device: cpu
    n_surface_samples: 75000
    seed: 0
    qos_reliable: false          # sensor-data QoS on the inputs
    sync_slop: 0.05              # seconds
    require_depth: false
    crop_res: 224
    tta: false
    use_depth: true
    score_threshold: 0.3
    max_instances_per_class: 5
    top_k: 3
    covariance: true
    warm_start: false
    publish_tf: true
    publish_markers: true
    publish_overlay: true
