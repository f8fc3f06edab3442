"""``mix:``: several dataset specs trained as one."""

import cv2
import numpy as np
import pytest

from fsjax.data.dataset import FREE, OBSTACLE, resized
from fsjax.data.spec import load_dataset
from fsjax.errors import FsjaxError


def write_folder(root, names, height, width, value):
    """``root/images/NAME.png`` (grey ``value``) + ``root/masks/NAME.png`` (left half free)."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for name in names:
        cv2.imwrite(str(root / "images" / f"{name}.png"), np.full((height, width, 3), value, np.uint8))
        mask = np.zeros((height, width), np.uint8)
        mask[:, : width // 2] = 255
        cv2.imwrite(str(root / "masks" / f"{name}.png"), mask)


def test_mix_holds_every_part_at_the_size_most_frames_have(tmp_path):
    write_folder(tmp_path / "a", ["x", "y"], 24, 32, 10)
    write_folder(tmp_path / "b", ["x"], 48, 64, 200)
    write_folder(tmp_path / "c", ["z", "w"], 24, 32, 90)
    mixed = load_dataset(f"mix:folder:{tmp_path / 'a'}|folder:{tmp_path / 'b'}"
                         f"|folder:{tmp_path / 'c'}", "train")
    assert mixed.frames.shape == (5, 24, 32, 3) and mixed.labels.shape == (5, 24, 32)
    assert mixed.names == ("0/x", "0/y", "1/x", "2/w", "2/z")
    assert [int(f[0, 0, 0]) for f in mixed.frames] == [10, 10, 200, 90, 90]
    # the large frame's labels resized by nearest neighbour: still only free and obstacle,
    # left half free
    assert set(np.unique(mixed.labels[2])) == {OBSTACLE, FREE}
    assert (mixed.labels[2][:, :16] == FREE).all() and (mixed.labels[2][:, 16:] == OBSTACLE).all()
    assert "mix:" in mixed.source and "32x24" in mixed.source


def test_a_part_keeps_its_own_options(camvid_dir):
    road, road_and_pavement = f"camvid:{camvid_dir}", f"camvid:{camvid_dir}?free=3,4"
    mixed = load_dataset(f"mix:{road}|{road_and_pavement}", "val")
    first, second = load_dataset(road, "val"), load_dataset(road_and_pavement, "val")
    assert len(mixed) == len(first) + len(second) and mixed.frame_size == first.frame_size
    np.testing.assert_array_equal(mixed.labels[:len(first)], first.labels)
    np.testing.assert_array_equal(mixed.labels[len(first):], second.labels)
    assert (second.labels == FREE).sum() > (first.labels == FREE).sum()


def test_resized_keeps_labels_to_the_values_they_had():
    labels = np.zeros((1, 5, 7), np.uint8)
    labels[0, :, 3:] = 255
    labels[0, 2, 0] = 1
    dataset = load_dataset_from_arrays(np.full((1, 5, 7, 3), 50, np.uint8), labels)
    out = resized(dataset, 13, 11)
    assert out.frame_size == (13, 11) and set(np.unique(out.labels)) <= {0, 1, 255}
    assert resized(dataset, 5, 7) is dataset


def load_dataset_from_arrays(frames, labels):
    from fsjax.data.dataset import Dataset
    return Dataset(frames, labels, tuple(str(i) for i in range(len(frames))), "arrays")


@pytest.mark.parametrize("spec, message", [
    ("mix:synthetic:?n=2", "needs two or more specs"),
    ("mix:synthetic:?n=2|", "needs two or more specs"),
    ("mix:synthetic:?n=2|nope:x", "unknown kind 'nope'"),
])
def test_mistakes_are_one_line(spec, message):
    with pytest.raises(FsjaxError, match=message):
        load_dataset(spec, "train")
