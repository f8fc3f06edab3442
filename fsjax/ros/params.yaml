# fsjax ros2 parameters: fsjax ros2 --ros-args --params-file params.yaml
# Copy and edit; a flag given on the command line wins over this file.
# live: ros2 param set applies it while the node runs; start: read at start.
/**:
  ros__parameters:
    checkpoint: "indoor"  # start: a `fsjax train --out` folder, or a shipped model's name (indoor: fsjax.models)
    runtime: "jax"  # start: where the network runs: jax, onnxruntime or openvino
    precision: ""  # start: float32, bfloat16 or int8; empty: the checkpoint's dtype on jax, else float32
    calibration: ""  # start: int8: dataset spec of the frames to calibrate on
    export_cache: ""  # start: folder of the cached ONNX exports (empty: CHECKPOINT/export)
    runtime_threads: 0  # start: threads of the ONNX runtime (0: all cores)
    image_topic: "image"  # start: sensor_msgs/Image input (or remap image:=...)
    compressed: false  # start: subscribe to IMAGE_TOPIC/compressed (sensor_msgs/CompressedImage, jpeg or png) instead of the raw image
    camera_info_topic: "camera_info"  # start: sensor_msgs/CameraInfo input
    no_camera_info: false  # start: ignore camera_info; use --camera or the default camera
    camera_info_wait_s: 5.0  # start: seconds to wait for camera_info (and --odom) before compiling
    camera: ""  # start: camera_info YAML used until (or instead of) camera_info arrives
    image_width: 640  # start: frame width the default camera assumes
    image_height: 480  # start: frame height the default camera assumes
    odom: ""  # start: nav_msgs/Odometry topic: fuse the grid over frames in its frame
    reliable: false  # start: subscribe reliable (default: reliable when every publisher of the image topic is, else the sensor-data best-effort profile)
    height_m: 0.5  # live: camera height above the ground, m
    pitch_deg: 20.0  # live: camera tilt, positive down, deg
    roll_deg: 0.0  # live: camera roll, deg
    yaw_deg: 0.0  # live: camera yaw in base_link, positive left, deg
    x_m: 0.0  # live: camera x (forward) in base_link, m
    y_m: 0.0  # live: camera y (left) in base_link, m
    max_range_m: 10.0  # live: drop ground points farther than this, m
    frame_id: "base_link"  # live: base frame of points, scan and grid
    border: "polar"  # live: border extraction method (the scan needs polar)
    points: 64  # live: border points per frame (polar: at least 2)
    blur_scale: 1.0  # live: point intensity = blur factor x this
    blur_reference: 100.0  # live: blur factor of a frame that counts fully in the fused grid
    free_thresh: 0.45  # live: grid cells below this occupancy probability are free (0)
    occupied_thresh: 0.55  # live: grid cells above this occupancy probability are occupied (100)
    grid_resolution_m: 0.05  # live: grid cell size, m
    grid_size_m: 20.0  # live: side of the fused (--odom) grid, m
    overlay: false  # live: also publish ~/overlay (rgb8)
    stats_period_s: 5.0  # live: seconds between the fps / latency / drops log lines
