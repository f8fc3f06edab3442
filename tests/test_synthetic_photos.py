"""Photo textures (synthetic:?photos=DIR): patches show on the surfaces they dress, labels and
every other look stay as without them, bad folders get one line."""

import cv2
import jax
import numpy as np
import pytest

from fsjax.cli import main
from fsjax.config import CameraConfig
from fsjax.data import synthetic as syn
from fsjax.data.spec import load_dataset
from fsjax.data.synthetic import photos as photo_lib
from fsjax.data.synthetic.scene import WINDOW
from fsjax.errors import FsjaxError

W, H = 96, 72
CAM = CameraConfig.default_for(W, H, height_m=0.5, pitch_deg=20.0, max_range_m=8.0)
WALL = dict(center=(3.0, 0.0), half=(0.05, 4.0), z=(0.0, 2.5), color=(0.5, 0.5, 0.5))


def render_one(scene):
    frames = syn.render(syn.stack([scene]), syn.cameras([CAM]), width=W, height=H, boundary=False)
    return jax.tree.map(lambda a: np.asarray(a[0]), frames)


def solid_patches(*colours):
    return np.stack([np.broadcast_to(np.float32(c), (8, 8, 3)) for c in colours])


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory):
    """Four random-noise 'photographs' of different sizes."""
    root = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(0)
    for k, (h, w) in enumerate([(60, 80), (90, 70), (50, 50), (120, 40)]):
        cv2.imwrite(str(root / f"p{k}.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    (root / "notes.txt").write_text("not an image: skipped")
    return root


def test_a_patch_shows_on_the_wall_and_the_floor_that_wear_it():
    plain = syn.make_scene([WALL], ambient=0.8)
    dressed = plain._replace(photos=solid_patches((0.1, 0.1, 0.9), (0.9, 0.1, 0.1)),
                             box_photo=np.where(np.arange(syn.MAX_BOXES) == 0, 1, -1).astype(np.int32),
                             floor_photo=np.asarray(True))
    a, b = render_one(plain), render_one(dressed)
    floor, wall = a.surface == syn.FLOOR, a.surface == syn.BOX
    assert floor.sum() > 100 and wall.sum() > 100
    np.testing.assert_array_equal(a.free, b.free)
    np.testing.assert_array_equal(a.surface, b.surface)
    rgb = b.rgb.astype(float)
    assert (rgb[wall][:, 0] > 2 * rgb[wall][:, 2]).mean() > 0.95      # red wall (patch 1)
    assert (rgb[floor][:, 2] > 2 * rgb[floor][:, 0]).mean() > 0.95    # blue floor (patch 0)
    grey = a.rgb.astype(float)[wall]
    assert (np.abs(grey[:, 0] - grey[:, 2]) < 20).mean() > 0.95       # without: the grey paint


def test_mirrored_repeats_meet_without_a_seam():
    photos = jax.numpy.asarray(np.random.default_rng(1).random((1, 16, 16, 3), np.float32))
    at = lambda u, v: np.asarray(photo_lib.photo_texel(photos, 0, u, v))  # noqa: E731
    side = photo_lib.PHOTO_METRES
    np.testing.assert_array_equal(at(0.3 * side, 0.1), at(1.7 * side, 0.1))   # mirrored
    np.testing.assert_array_equal(at(0.3 * side, 0.1), at(-0.3 * side, 0.1))
    np.testing.assert_array_equal(at(0.3 * side, 0.1), at(2.3 * side, 0.1))   # period 2
    assert not np.array_equal(at(0.3 * side, 0.1), at(0.7 * side, 0.1))


def test_photos_change_looks_only_and_are_drawn_from_their_own_seed(photo_dir):
    seeds = [(0, 0, k) for k in range(4)]
    plain, _, plain_scenes = syn.render_batch(seeds, W, H, boundary=False)
    dressed, _, scenes = syn.render_batch(seeds, W, H, boundary=False, photos=str(photo_dir))
    again, _, _ = syn.render_batch(seeds, W, H, boundary=False, photos=str(photo_dir))
    np.testing.assert_array_equal(np.asarray(plain.free), np.asarray(dressed.free))
    np.testing.assert_array_equal(np.asarray(dressed.rgb), np.asarray(again.rgb))
    assert np.abs(np.asarray(plain.rgb).astype(int) - np.asarray(dressed.rgb)).mean() > 5
    photo_fields = {"photos", "box_photo", "floor_photo"}
    for field in syn.Scene._fields:
        if field not in photo_fields:
            np.testing.assert_array_equal(getattr(plain_scenes, field), getattr(scenes, field))
    assert scenes.photos.shape == (4, photo_lib.PHOTOS_PER_SCENE, photo_lib.PHOTO_TEXELS,
                                   photo_lib.PHOTO_TEXELS, 3)
    windows = scenes.box_material == WINDOW
    assert not (scenes.box_photo[windows] >= 0).any() and (scenes.box_photo >= 0).any()


def test_the_spec_takes_a_photo_folder_and_names_a_bad_one(photo_dir, tmp_path, capsys):
    data = load_dataset(f"synthetic:?n=2&width={W}&height={H}&photos={photo_dir}", "train")
    assert data.frames.shape == (2, H, W, 3) and "photos=" in data.source
    with pytest.raises(FsjaxError, match="no such folder"):
        load_dataset(f"synthetic:?n=2&photos={tmp_path / 'missing'}", "train")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FsjaxError, match="no .png"):
        load_dataset(f"synthetic:?n=2&photos={tmp_path / 'empty'}", "train")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "broken.png").write_bytes(b"not a png")
    with pytest.raises(FsjaxError, match="broken.png: cannot be read"):
        load_dataset(f"synthetic:?n=2&photos={tmp_path / 'bad'}", "train")
    code = main(["train", "--out", str(tmp_path / "run"), "--data",
                 f"synthetic:?n=2&photos={tmp_path / 'missing'}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "missing" in err[0]


def test_photo_floor_sets_the_share_of_floors_that_wear_a_patch(photo_dir):
    seeds = [(0, 0, k) for k in range(12)]
    floors = {share: syn.render_batch(seeds, W, H, boundary=False, photos=str(photo_dir),
                                      photo_floor=share)[2].floor_photo
              for share in (0.0, 0.5, 1.0)}
    assert not floors[0.0].any() and floors[1.0].all() and 0 < floors[0.5].sum() < 12
    boxes = [syn.render_batch(seeds[:4], W, H, boundary=False, photos=str(photo_dir),
                              photo_floor=share)[2].box_photo for share in (0.0, 1.0)]
    np.testing.assert_array_equal(*boxes)           # the boxes' patches do not move with it
    data = load_dataset(f"synthetic:?n=2&width={W}&height={H}&photos={photo_dir}&photo_floor=0",
                        "train")
    assert "photo_floor=0" in data.source


@pytest.mark.parametrize("options, message", [
    ("photo_floor=0.2", "needs 'photos=DIR'"),
    ("photos={dir}&photo_floor=1.5", "'photo_floor=1.5' must be a number from 0 to 1"),
    ("photos={dir}&photo_floor=half", "'photo_floor=half' must be"),
])
def test_a_bad_photo_floor_is_named(photo_dir, options, message):
    with pytest.raises(FsjaxError, match=message):
        load_dataset(f"synthetic:?n=2&{options.format(dir=photo_dir)}", "train")
