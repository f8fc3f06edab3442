"""Frame sources: images of every kind decode to RGB uint8, bad input fails clearly."""

import cv2
import numpy as np
import pytest

from fsjax import frames
from fsjax.errors import FsjaxError

RNG = np.random.default_rng(0)


def rgb_image(height=48, width=64):
    return RNG.integers(0, 256, (height, width, 3), dtype=np.uint8)


def write(path, image):
    """Write an RGB (or grey / RGBA / 16-bit) array with OpenCV, which wants BGR order."""
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    assert cv2.imwrite(str(path), image)
    return path


def test_png_round_trips_as_rgb(tmp_path):
    image = rgb_image()
    path = write(tmp_path / "a.png", image)
    np.testing.assert_array_equal(frames.read_image(path), image)
    assert frames._header_size(path.read_bytes()) == (64, 48)


def test_jpeg_decodes_close_to_the_original(tmp_path):
    image = np.tile(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], (48, 1, 3))
    image[..., 0] = 200  # a red-ish gradient: channel order matters
    out = frames.read_image(write(tmp_path / "a.jpg", image))
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(int) - image).mean() < 3


def test_grey_rgba_and_16_bit_become_rgb_uint8(tmp_path):
    grey = RNG.integers(0, 256, (40, 50), dtype=np.uint8)
    out = frames.read_image(write(tmp_path / "grey.png", grey))
    assert out.shape == (40, 50, 3)
    for channel in range(3):
        np.testing.assert_array_equal(out[..., channel], grey)

    rgb = rgb_image(40, 50)
    rgba = np.concatenate([rgb, np.full((40, 50, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(frames.read_image(write(tmp_path / "rgba.png", rgba)), rgb)

    deep = RNG.integers(0, 65536, (40, 50, 3)).astype(np.uint16)
    out = frames.read_image(write(tmp_path / "deep.png", deep))
    assert out.dtype == np.uint8
    assert np.abs(out.astype(int) - (deep >> 8).astype(int)).max() <= 1


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_files_are_refused(tmp_path, suffix):
    path = write(tmp_path / f"full{suffix}", rgb_image())
    cut = tmp_path / f"cut{suffix}"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(FsjaxError, match="cut.*(truncated|corrupt)"):
        frames.read_image(cut)


def test_missing_file_not_an_image_and_tiny_image(tmp_path):
    with pytest.raises(FsjaxError, match="nope.png: image file not found"):
        frames.read_image(tmp_path / "nope.png")
    (tmp_path / "notes.png").write_text("not pixels")
    with pytest.raises(FsjaxError, match="notes.png: not an image"):
        frames.read_image(tmp_path / "notes.png")
    with pytest.raises(FsjaxError, match="20x100 pixels.*at least 32"):
        frames.read_image(write(tmp_path / "tiny.png", rgb_image(100, 20)))


def test_huge_jpeg_is_shrunk_on_read(tmp_path):
    # 8000 x 6000, smooth so it encodes fast; read back with the longer side capped.
    rows = np.linspace(0, 255, 6000, dtype=np.float32)[:, None]
    cols = np.linspace(0, 255, 8000, dtype=np.float32)[None, :]
    image = np.stack(np.broadcast_arrays(rows, cols, (rows + cols) / 2), axis=-1).astype(np.uint8)
    path = write(tmp_path / "huge.jpg", image)
    del image
    # The size comes from the header, so the decode runs at 1/8 scale (1000 x 750), not full.
    assert frames._header_size(path.read_bytes()) == (8000, 6000)
    assert frames._reduce_flag((8000, 6000), 1000) == cv2.IMREAD_REDUCED_COLOR_8
    out = frames.read_image(path, max_side=1000)
    assert out.shape == (750, 1000, 3)
    # The top-right pixel is bright in the column ramp, dark in the row ramp.
    assert out[0, -1, 1] > 200 and out[0, -1, 0] < 30


def test_folder_is_sorted_skips_other_files_and_resizes_to_the_first(tmp_path):
    write(tmp_path / "b.png", rgb_image(48, 64))
    write(tmp_path / "a.png", rgb_image(48, 64))
    write(tmp_path / "c.jpg", rgb_image(96, 128))  # another size: resized to 64 x 48
    (tmp_path / "readme.txt").write_text("ignored")
    kind, stream = frames.open_frames(str(tmp_path))
    got = list(stream)
    assert kind == "folder"
    assert [f.name for f in got] == ["a", "b", "c"]
    assert all(f.image.shape == (48, 64, 3) and f.image.dtype == np.uint8 for f in got)
    assert [f.stamp_ns for f in got] == [0, frames.IMAGE_PERIOD_NS, 2 * frames.IMAGE_PERIOD_NS]
    _, limited = frames.open_frames(str(tmp_path), max_frames=2)
    assert len(list(limited)) == 2


def test_empty_folder_and_missing_input(tmp_path):
    with pytest.raises(FsjaxError, match="no image files"):
        frames.open_frames(str(tmp_path))
    with pytest.raises(FsjaxError, match="input not found"):
        frames.open_frames(str(tmp_path / "nothing"))


def test_video_file_frames(tmp_path):
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    assert writer.isOpened()
    for k in range(5):
        writer.write(np.full((48, 64, 3), 40 * k, np.uint8))
    writer.release()
    kind, stream = frames.open_frames(str(path))
    got = list(stream)
    assert kind == "video" and len(got) == 5
    assert all(f.image.shape == (48, 64, 3) for f in got)
    means = [f.image.mean() for f in got]
    assert means == sorted(means) and abs(means[-1] - 160) < 10
    assert [f.name for f in got[:2]] == ["frame_000000", "frame_000001"]


def test_unopenable_video_and_absent_camera(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(FsjaxError, match="broken.mp4: (cannot open video|video holds no)"):
        frames.open_frames(str(tmp_path / "broken.mp4"))
    with pytest.raises(FsjaxError, match="camera 7: cannot open camera index 7"):
        frames.open_frames("7")


def test_synthetic_spec_as_input_gives_its_test_split_with_the_default_camera():
    from fsjax.data.spec import load_dataset

    kind, stream = frames.open_frames("synthetic:?n=2&width=64&height=48")
    got = list(stream)
    assert kind == "synthetic" and len(got) == 2
    expected = load_dataset("synthetic:?n=2&width=64&height=48&fixed_camera=1", "test")
    np.testing.assert_array_equal(got[1].image, expected.frames[1])
    assert got[1].stamp_ns > got[0].stamp_ns
