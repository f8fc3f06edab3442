"""`fsjax demo --quick`: the README's main job, end to end on synthetic scenes."""

import json

import cv2

from fsjax import pointcloud
from fsjax.cli import main


def test_demo_quick_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mIoU" in printed and "fps" in printed and str(out / "summary.json") in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["held_out_scenes"] == 8
    assert 0.0 <= summary["miou"] <= 1.0
    overlays = sorted((out / "navigation" / "overlays").glob("*.png"))
    assert len(overlays) == 8
    assert cv2.imread(str(overlays[0])).shape == (144, 192, 3)
    assert cv2.imread(str(out / "navigation" / "birdseye.png")) is not None
    assert cv2.imread(str(out / "inputs.png")).shape[1] == 4 * 192
    pcds = sorted((out / "navigation" / "pcd").glob("*.pcd"))
    assert len(pcds) == 8
    points, intensity = pointcloud.read_pcd(pcds[0])
    assert points.shape[1] == 3 and len(points) == len(intensity)
    assert (out / "navigation" / "points_bag").is_dir()


def test_demo_refuses_an_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--quick", "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err
