"""End-to-end latency of `fsjax ros2`: camera Image -> PointCloud2, through rclpy, at 640x480.

Starts the node (a subprocess, as a robot runs it) and an rclpy camera in this process that
publishes synthetic frames stamped with the wall clock at a fixed rate, open loop (it never
waits for an answer, and its publisher keeps one message: nothing queues on this side; the node
drops frames that arrive while it is busy), and receives the node's PointCloud2. Reports:

* frames sent, answered and dropped (sent - answered), and the node's own totals;
* end-to-end latency p50 / p95 over the answered frames: receive time here - the image's stamp
  (serialising the image, DDS both ways, decoding, undistortion, the pipeline, building and
  publishing the messages);
* the node's own figures from its log: stamp -> publish latency and the jitted pipeline's time
  (p50 / p95), so the overhead of ROS around the pipeline is the difference.

    python experiments/ros_latency.py --checkpoint runs/camvid224 --rate 10 --frames 100
    python experiments/ros_latency.py --runtime onnxruntime --precision float32
    python experiments/ros_latency.py            # random weights, size-224 network

Needs the [ros] extra. Prints one JSON object. Time it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import array
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STATS = re.compile(r"latency p50 ([\d.]+) ms p95 ([\d.]+) ms \(pipeline p50 ([\d.]+) ms "
                   r"p95 ([\d.]+) ms\)")
TOTALS = re.compile(r"totals: (\d+) received, (\d+) published, (\d+) dropped, (\d+) rejected")
COMPILED = re.compile(r"pipeline compiled for \S+ in ([\d.]+) s \(from cache: (\w+)")


def random_checkpoint(size: int, folder: Path) -> Path:
    """A `fsjax train --out` folder with random weights (latency does not depend on their
    values; filled in numpy, so nothing is compiled for it)."""
    import jax

    from fsjax import checkpoint, model
    from fsjax.config import ModelConfig, TrainConfig, to_dict

    config = ModelConfig(size=size)
    rng = np.random.default_rng(0)
    variables = jax.tree_util.tree_map_with_path(
        lambda path, s: (np.ones(s.shape, np.float32) if path[-1].key in ("scale", "var")
                         else rng.normal(0.0, 0.05, s.shape).astype(np.float32)),
        model.abstract_variables(config))
    mngr = checkpoint.manager(folder / checkpoint.LAST, keep=1)
    checkpoint.save(mngr, 1, {"step": np.int32(1), **variables},
                    {"model_config": to_dict(config), "train_config": to_dict(TrainConfig()),
                     "step": 1})
    mngr.close()
    return folder


def frames(width: int, height: int, count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(count):
        frame = np.full((height, width, 3), 120, np.uint8)
        wall = height // 3 + (k * 17) % (height // 3)
        frame[:wall] = rng.integers(0, 256, (wall, width, 3))
        out.append(frame)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="a `fsjax train --out` folder (default: random "
                                             "init at --size)")
    parser.add_argument("--size", type=int, default=224, help="network size without --checkpoint")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=60, help="frames timed (default 60)")
    parser.add_argument("--warmup", type=int, default=5,
                        help="frames sent first and not counted (default 5)")
    parser.add_argument("--rate", type=float, default=5.0, help="camera rate, Hz (default 5)")
    parser.add_argument("--runtime", default="jax", help="the node's --runtime (default jax)")
    parser.add_argument("--precision", help="the node's --precision (default: its own)")
    parser.add_argument("--calibration",
                        help="the node's --calibration (int8: the frames to calibrate on)")
    parser.add_argument("--reliable", action="store_true",
                        help="the node subscribes reliable (default: sensor-data, best effort)")
    args = parser.parse_args()

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, PointCloud2

    work = Path(tempfile.mkdtemp(prefix="fsjax-ros-latency-"))
    run_dir = Path(args.checkpoint) if args.checkpoint else random_checkpoint(args.size,
                                                                              work / "run")
    domain = random.randint(1, 200)
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    log = work / "node.log"
    node_process = subprocess.Popen(
        [sys.executable, "-m", "fsjax.cli", "ros2", "--checkpoint", str(run_dir),
         "--no-camera-info", "--width", str(args.width), "--height", str(args.height),
         "--stats-period", "100000", "--runtime", args.runtime,
         *(["--precision", args.precision] if args.precision else []),
         *(["--calibration", args.calibration] if args.calibration else []),
         *(["--reliable"] if args.reliable else []),
         "--ros-args", "-r", "image:=/latency/image"],
        stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=ROOT, env=env)

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("fsjax_latency_camera", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    # Depth 1: a frame the transport has not sent yet is replaced, never queued behind.
    publisher = node.create_publisher(
        Image, "/latency/image", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    arrived: dict[int, int] = {}
    node.create_subscription(
        PointCloud2, "/fsjax/points",
        lambda m: arrived.setdefault(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                     time.time_ns()), reliable)
    deadline = time.monotonic() + 600
    while publisher.get_subscription_count() == 0:  # the node subscribes once compiled
        if node_process.poll() is not None or time.monotonic() > deadline:
            sys.exit(f"the node did not start; its log: {log}")
        executor.spin_once(timeout_sec=0.1)

    images = frames(args.width, args.height, 8)
    sent = []
    period = 1.0 / args.rate
    for k in range(args.frames + args.warmup):  # the warm-up frames are not counted
        msg = Image()
        msg.header.frame_id = "camera_optical"
        msg.height, msg.width, msg.encoding, msg.step = args.height, args.width, "rgb8", 3 * args.width
        # array.array: rclpy checks a bytes value element by element in Python (~1 s here)
        msg.data = array.array("B", images[k % len(images)].tobytes())
        stamp = time.time_ns()  # as a driver stamps at capture, just before publishing
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
        publisher.publish(msg)
        if k >= args.warmup:
            sent.append(stamp)
        end = time.monotonic() + period
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.005)
    end = time.monotonic() + 10
    while time.monotonic() < end and sent[-1] not in arrived:
        executor.spin_once(timeout_sec=0.01)

    node_process.send_signal(signal.SIGTERM)  # the node logs its totals as it stops
    try:
        node_process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        node_process.kill()
        sys.exit(f"the node did not stop on SIGTERM; its log: {log}")
    node.destroy_node()
    rclpy.shutdown(context=context)
    latency = np.array([(arrived[s] - s) / 1e6 for s in sent if s in arrived])
    text = log.read_text()
    found, totals, compiled = STATS.findall(text), TOTALS.findall(text), COMPILED.findall(text)
    if not len(latency) or not found:
        sys.exit(f"no answers or no stats line; the node's log: {log}")
    node_p50, node_p95, pipe_p50, pipe_p95 = map(float, found[-1])
    received, published, dropped, rejected = map(int, totals[-1])
    percentiles = lambda values: {"p50": round(float(np.percentile(values, 50)), 1),  # noqa: E731
                                  "p95": round(float(np.percentile(values, 95)), 1)}
    print(json.dumps({
        "frame": f"{args.width}x{args.height}", "rate_hz": args.rate,
        "runtime": args.runtime, "precision": args.precision or "the node's default",
        "frames_sent": len(sent), "frames_answered": int(len(latency)),
        "frames_dropped": len(sent) - int(len(latency)),
        "node_totals_with_warmup": {"received": received, "published": published,
                                    "dropped": dropped, "rejected": rejected},
        "end_to_end_ms": percentiles(latency),
        "node_stamp_to_publish_ms": {"p50": node_p50, "p95": node_p95},
        "pipeline_ms": {"p50": pipe_p50, "p95": pipe_p95},
        "first_compile": {"seconds": float(compiled[0][0]), "from_cache": compiled[0][1]}
        if compiled else None,
        "checkpoint": str(args.checkpoint or f"random weights, size {args.size}"),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
