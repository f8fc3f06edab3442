"""`fsjax demo --quick`: the README's main job, end to end on synthetic scenes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from conftest import ONE_PIECE_CODEGEN_FLAG, TEST_XLA_FLAGS, require_module
from fsjax import pointcloud
from fsjax.cli import main

REPO = Path(__file__).resolve().parents[1]

# Quality floors of `fsjax demo --quick` on its 8 held-out synthetic room scenes, between what it
# measures (mIoU 0.827, freespace IoU 0.844; README) and what a network that learned nothing
# scores there (measured with the demo's learning rate set to 1e-9: 0.718 / 0.770; the crop
# rule's non-free top is right whatever the network says, and the floor is mostly free): a
# demo that stops learning fails here (the paper's BCE loss, 0.710 / 0.727, fails too), and
# its point clouds are empty (checked below).
MIOU_FLOOR = 0.77
IOU_FREE_FLOOR = 0.80
DEMO_LEVEL_FLAG = "--xla_backend_optimization_level=2"


def test_demo_quick_writes_every_output(tmp_path, assets_dir):
    # run as a user runs it: in a process of its own, with XLA's optimisation passes on (the
    # test session turns them off; its 36 training steps run 4x slower without them), the
    # session's loop emitters and LLVM at level 2 instead of 3 (the same scores to the last
    # digit, in 16 % less CPU: RESULTS `tests`); the demo finds the ImageNet file in $FSJAX_ASSETS
    out = tmp_path / "demo"
    flags = os.environ["XLA_FLAGS"].replace(ONE_PIECE_CODEGEN_FLAG, "")
    env = dict(os.environ, FSJAX_ASSETS=str(assets_dir), XLA_FLAGS=f"{flags} {DEMO_LEVEL_FLAG}")
    env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)
    assert TEST_XLA_FLAGS in env["XLA_FLAGS"] and "split_count" not in env["XLA_FLAGS"]
    done = subprocess.run([sys.executable, "-m", "fsjax.cli", "demo", "--quick", "--out", str(out)],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-4000:]
    printed = done.stdout
    assert "mIoU" in printed and "fps" in printed and str(out / "summary.json") in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["held_out_scenes"] == 8
    print("demo quick: miou", summary["miou"], "iou_free", summary["iou_free"])
    assert summary["miou"] >= MIOU_FLOOR and summary["iou_free"] >= IOU_FREE_FLOOR, summary
    overlays = sorted((out / "navigation" / "overlays").glob("*.png"))
    assert len(overlays) == 8
    assert cv2.imread(str(overlays[0])).shape == (144, 192, 3)
    assert cv2.imread(str(out / "navigation" / "birdseye.png")) is not None
    sheet = cv2.imread(summary["contact_sheet"])   # 8 test frames, two to a row
    assert sheet is not None and sheet.shape[0] == 4 * 240
    assert "contact sheet" in printed
    assert cv2.imread(str(out / "inputs.png")).shape[1] == 4 * 192
    pcds = sorted((out / "navigation" / "pcd").glob("*.pcd"))
    assert len(pcds) == 8
    points, intensity = pointcloud.read_pcd(pcds[0])
    assert points.shape[1] == 3 and len(points) == len(intensity) and len(points) > 0
    # read back by a reader nobody here wrote: pypcd4 (PCL's format)
    pypcd4 = require_module("pypcd4")
    cloud = pypcd4.PointCloud.from_path(pcds[0])
    assert list(cloud.fields)[:4] == ["x", "y", "z", "intensity"]
    np.testing.assert_array_equal(cloud.numpy(("x", "y", "z")), points)
    np.testing.assert_array_equal(cloud.numpy(("intensity",))[:, 0], intensity)
    assert (out / "navigation" / "points_bag").is_dir()
    # the shipped indoor model on the same held-out scenes (it never saw a rendered room of
    # this split; measured 0.829 / 0.836), above what a network calling all the floor free scores
    shipped = summary["indoor"]
    print("shipped indoor model on the demo's scenes:", shipped)
    assert shipped["miou"] >= MIOU_FLOOR and shipped["iou_free"] >= IOU_FREE_FLOOR, shipped
    assert cv2.imread(shipped["contact_sheet"]).shape == sheet.shape
    assert "the shipped 'indoor' model" in printed and "--checkpoint indoor" in printed
    check_bag(out / "navigation", frames=8, first_cloud_points=len(points))


def check_bag(folder, frames: int, first_cloud_points: int) -> None:
    """The rosbag2 under ``folder`` (found by its metadata.yaml, whatever its name), read with
    rosbags' own reader: one PointCloud2 and one LaserScan per frame, stamps rising."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    (metadata,) = folder.rglob("metadata.yaml")
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(metadata.parent) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert sorted(types.values()) == ["sensor_msgs/msg/LaserScan", "sensor_msgs/msg/PointCloud2"]
        stamps = {topic: [] for topic in types}
        first_cloud = None
        for connection, timestamp, raw in reader.messages():
            message = typestore.deserialize_cdr(raw, connection.msgtype)
            stamp = message.header.stamp.sec * 10 ** 9 + message.header.stamp.nanosec
            assert stamp == timestamp  # header stamp = the bag's record time
            stamps[connection.topic].append(timestamp)
            if connection.msgtype.endswith("PointCloud2") and first_cloud is None:
                first_cloud = message
    for topic, times in stamps.items():
        assert len(times) == frames, (topic, len(times))
        assert all(b > a for a, b in zip(times, times[1:])), topic
    assert [f.name for f in first_cloud.fields] == ["x", "y", "z", "intensity"]
    assert first_cloud.width * first_cloud.height == first_cloud_points


def test_demo_refuses_an_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--quick", "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err
