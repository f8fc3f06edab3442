"""Bad datasets through the CLI: exit status 2, one error whose first line names the dataset
and the problem count, then every problem found (not just the first), and no traceback.

Each case runs ``fsjax train`` in-process; the dataset is loaded (and rejected) before any
model is built, so these tests are fast.
"""

import re

import cv2
import numpy as np
import pytest

from fsjax.cli import main
from fsjax.data import decode
from fsjax.data.folder import load_folder
from fsjax.errors import FsjaxError

H, W = 24, 32


@pytest.fixture(autouse=True)
def no_cache(monkeypatch):
    """Every load decodes afresh (no disk cache, empty memory cache)."""
    monkeypatch.setenv(decode.CACHE_ENV, "off")
    decode.clear_memory_cache()
    yield
    decode.clear_memory_cache()


def write(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)
    return path


def frame(seed=0, height=H, width=W):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def mask(height=H, width=W):
    out = np.zeros((height, width), np.uint8)
    out[height // 2:] = 255
    return out


def folder(root, names=("a", "b", "c")):
    for i, name in enumerate(names):
        write(root / "images" / f"{name}.png", frame(i))
        write(root / "masks" / f"{name}.png", mask())
    return root


def train(capsys, spec, tmp_path, *extra):
    """``fsjax train`` on ``spec``: (exit status, stderr lines of the error)."""
    rc = main(["train", "--data", spec, "--out", str(tmp_path / "run"), "--size", "32",
               "--epochs", "1", "--samples-per-epoch", "2", "--batch-size", "2", *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err[err.index("fsjax: error:"):].rstrip("\n").splitlines() if rc else []
    return rc, lines


def check_problems(lines, where, expected):
    """First line ``fsjax: error: <where>: N problem(s) found``; then one line per problem."""
    count = len(expected)
    assert re.fullmatch(rf"fsjax: error: {re.escape(where)}: {count} problems? found", lines[0]), lines
    problems = [line.strip() for line in lines[1:]]
    assert len(problems) == count, problems
    for start in expected:
        assert sum(problem.startswith(start) for problem in problems) == 1, (start, problems)


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    rc, lines = train(capsys, f"folder:{tmp_path / 'data'}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {tmp_path / 'data'}",
                   ["images: missing folder", "masks: missing folder"])


def test_empty_images_and_masks_folders(tmp_path, capsys):
    (tmp_path / "data" / "images").mkdir(parents=True)
    (tmp_path / "data" / "masks").mkdir()
    rc, lines = train(capsys, f"folder:{tmp_path / 'data'}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {tmp_path / 'data'}",
                   ["images: no images", "masks: no images"])


def test_missing_dataset_folder(tmp_path, capsys):
    rc, lines = train(capsys, f"folder:{tmp_path / 'nowhere'}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {tmp_path / 'nowhere'}", ["missing folder"])


def test_frames_without_masks_all_named(tmp_path, capsys):
    data = folder(tmp_path / "data", names=("a", "b", "c", "d"))
    (data / "masks" / "b.png").unlink()
    (data / "masks" / "d.png").unlink()
    write(data / "masks" / "z.png", mask())
    rc, lines = train(capsys, f"folder:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {data}",
                   ["images/b.png: no mask 'b.*' in masks", "images/d.png: no mask 'd.*' in masks",
                    "masks/z.png: no frame 'z.*' in images"])


def test_mask_of_another_size(tmp_path, capsys):
    data = folder(tmp_path / "data")
    write(data / "masks" / "b.png", mask(H // 2, W))
    rc, lines = train(capsys, f"folder:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {data}",
                   [f"masks/b.png: mask is {H // 2}x{W} but its frame images/b.png is {H}x{W}"])


def test_mask_with_unexpected_values(tmp_path, capsys):
    data = folder(tmp_path / "data")
    three = mask()
    three[0, 0] = 128
    write(data / "masks" / "a.png", three)
    write(data / "masks" / "c.png", np.dstack([mask(), mask() // 2, mask()]))  # colour
    rc, lines = train(capsys, f"folder:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {data}",
                   ["masks/a.png: mask has 3 distinct values (0, 128, 255)",
                    "masks/c.png: colour mask"])


def test_broken_frame_files_in_a_dataset(tmp_path, capsys):
    data = folder(tmp_path / "data", names=("png", "jpg", "text", "empty", "ok"))
    png = cv2.imencode(".png", frame(7))[1].tobytes()
    jpg = cv2.imencode(".jpg", frame(8))[1].tobytes()
    (data / "images" / "png.png").write_bytes(png[: len(png) // 2])
    (data / "images" / "jpg.png").unlink()
    (data / "images" / "jpg.jpg").write_bytes(jpg[: len(jpg) - 2])
    (data / "images" / "text.png").write_text("no pixels here")
    (data / "images" / "empty.png").write_bytes(b"")
    rc, lines = train(capsys, f"folder:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {data}",
                   ["images/png.png: truncated PNG file", "images/jpg.jpg: truncated JPEG file",
                    "images/text.png: not a readable image", "images/empty.png: empty file"])


def test_every_problem_of_a_dataset_in_one_error(tmp_path, capsys):
    data = folder(tmp_path / "data", names=("a", "b", "c", "d", "e"))
    (data / "masks" / "a.png").unlink()                                   # no mask
    write(data / "masks" / "b.png", mask(H, W + 8))                      # mask size
    write(data / "masks" / "c.png", np.arange(H * W, dtype=np.uint8).reshape(H, W))  # values
    (data / "images" / "d.png").write_bytes(b"\x89PNG\r\n\x1a\n")          # truncated
    write(data / "images" / "e.png", frame(5, H + 2, W))     # another frame size: resized, no
    write(data / "masks" / "e.png", mask(H + 2, W))          # problem
    rc, lines = train(capsys, f"folder:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"folder dataset {data}",
                   ["images/a.png: no mask", "masks/b.png: mask is", "masks/c.png: mask has",
                    "images/d.png: truncated PNG"])


def test_debug_flag_shows_the_traceback(tmp_path):
    (tmp_path / "data").mkdir()
    with pytest.raises(FsjaxError, match="2 problems found"):
        main(["--debug", "train", "--data", f"folder:{tmp_path / 'data'}",
              "--out", str(tmp_path / "run")])


def camvid(root, splits=("train", "val", "test")):
    for split in splits:
        for i in range(2):
            write(root / split / f"{split}{i}.png", frame(i))
            write(root / f"{split}annot" / f"{split}{i}.png", np.full((H, W), 3, np.uint8))
    return root


def test_segnet_layout_missing_a_split(tmp_path, capsys):
    data = camvid(tmp_path / "camvid", splits=("train", "test"))
    rc, lines = train(capsys, f"camvid:{data}", tmp_path, "--val-data", f"camvid:{data}")
    assert rc == 2
    check_problems(lines, f"camvid dataset {data}",
                   ["val: missing folder", "valannot: missing folder"])


def test_segnet_layout_missing_annotations_and_bad_classes(tmp_path, capsys):
    data = camvid(tmp_path / "camvid", splits=("train",))
    (data / "trainannot" / "train1.png").unlink()
    bad = np.full((H, W), 3, np.uint8)
    bad[0, :2] = (12, 40)
    write(data / "trainannot" / "train0.png", bad)
    write(data / "train" / "extra.png", frame(3))
    write(data / "trainannot" / "extra.png", np.full((H, W), 3, np.uint16) * 1000)  # 16-bit
    rc, lines = train(capsys, f"camvid:{data}", tmp_path)
    assert rc == 2
    check_problems(lines, f"camvid dataset {data}",
                   ["train/train1.png: no mask", "trainannot/train0.png: unexpected class values 12, 40",
                    "trainannot/extra.png: annotation of shape"])


def test_folder_without_the_requested_split(tmp_path, capsys):
    folder(tmp_path / "data" / "train")
    folder(tmp_path / "data" / "test")
    rc, lines = train(capsys, f"folder:{tmp_path / 'data'}", tmp_path,
                      "--val-data", f"folder:{tmp_path / 'data'}")
    assert rc == 2
    check_problems(lines, f"folder dataset {tmp_path / 'data'}",
                   ["no 'val' split: found split folders test, train but no val/"])


@pytest.mark.parametrize("spec, words", [
    ("nosuch:/x", "unknown kind 'nosuch'"),
    ("folder:", "needs a path"),
    ("camvid:/x?free=road", "free=road"),
    ("folder:/x?colour=1", "unknown option(s) colour"),
])
def test_bad_dataset_spec(tmp_path, capsys, spec, words):
    rc, lines = train(capsys, spec, tmp_path)
    assert rc == 2 and len(lines) == 1 and words in lines[0]


def test_greyscale_rgba_and_16_bit_frames_are_read_as_rgb(tmp_path):
    data = tmp_path / "data"
    rgb = frame(1)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    write(data / "images" / "grey.png", grey)
    write(data / "images" / "rgba.png", np.dstack([rgb[..., ::-1], np.full((H, W), 7, np.uint8)]))
    write(data / "images" / "deep.png", rgb[..., ::-1].astype(np.uint16) * 257)  # 16-bit BGR
    for name in ("grey", "rgba", "deep"):
        write(data / "masks" / f"{name}.png", mask())
    dataset = load_folder(data)
    frames = dict(zip(dataset.names, dataset.frames))
    assert dataset.frames.shape == (3, H, W, 3) and dataset.frames.dtype == np.uint8
    np.testing.assert_array_equal(frames["grey"], np.repeat(grey[..., None], 3, axis=-1))
    np.testing.assert_array_equal(frames["rgba"], rgb)  # alpha dropped, channels RGB
    np.testing.assert_array_equal(frames["deep"], rgb)  # 16 -> 8 bit keeps the top byte
    np.testing.assert_array_equal(dataset.labels[0], (mask() > 0).astype(np.uint8))


def test_eval_with_a_bad_checkpoint_folder(tmp_path, capsys):
    folder(tmp_path / "data")
    rc = main(["eval", "--checkpoint", str(tmp_path / "norun"), "--data", f"folder:{tmp_path / 'data'}"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines() == [
        f"fsjax: error: {tmp_path / 'norun'}: no checkpoint found (expected best/ or checkpoints/ "
        f"with numbered steps from `fsjax train --out {tmp_path / 'norun'}`, or a shipped "
        f"model's name: indoor)"]
