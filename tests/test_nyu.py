"""The nyu: reader on a tiny NYU-layout folder built here (the real data stays outside)."""

import cv2
import numpy as np
import pytest
import scipy.io

from fsjax.data.dataset import IGNORE
from fsjax.data.nyu import FLOOR, FLOOR_MAT
from fsjax.data.spec import load_dataset
from fsjax.errors import FsjaxError


@pytest.fixture()
def nyu_root(tmp_path):
    """Four 8x6 frames: 0 and 2 train, 1 and 3 test (1-based in splits.mat, as NYU's)."""
    (tmp_path / "nyu_images").mkdir()
    (tmp_path / "nyu_labels40").mkdir()
    rng = np.random.default_rng(0)
    for n in range(4):
        labels = np.zeros((6, 8), np.uint8)          # wall
        labels[3:] = FLOOR
        labels[5, :2] = FLOOR_MAT
        if n == 3:
            labels[:] = 7                            # no floor at all
        cv2.imwrite(str(tmp_path / "nyu_images" / f"{n}.jpg"), rng.integers(0, 255, (6, 8, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "nyu_labels40" / f"{n}.png"), labels)
    scipy.io.savemat(tmp_path / "splits.mat", {"trainNdxs": np.array([[1], [3]]),
                                               "testNdxs": np.array([[2], [4]])})
    return tmp_path


def test_floor_is_free_on_the_official_split(nyu_root):
    test = load_dataset(f"nyu:{nyu_root}", "test")
    assert test.names == ("1", "3")
    assert test.frames.shape == (2, 6, 8, 3)
    expected = np.zeros((6, 8), np.uint8)
    expected[3:] = 1
    expected[5, :2] = 0                               # a floor mat is not free by default
    np.testing.assert_array_equal(test.labels[0], expected)
    assert not test.labels[1].any()
    assert load_dataset(f"nyu:{nyu_root}", "train").names == ("0", "2")
    assert load_dataset(f"nyu:{nyu_root}", "val").names == ("1", "3")


def test_floor_mat_and_min_floor_options(nyu_root):
    with_mats = load_dataset(f"nyu:{nyu_root}?floor_mat=1", "test")
    assert with_mats.labels[0][5, :2].all() and with_mats.labels[0][3:].all()
    floored = load_dataset(f"nyu:{nyu_root}?min_floor=0.05", "test")
    assert floored.names == ("1",)


def test_n_keeps_evenly_spaced_frames(nyu_root):
    for number in range(4, 20, 2):                    # more train frames: 0, 2, 4, ..., 18
        cv2.imwrite(str(nyu_root / "nyu_images" / f"{number}.jpg"), np.zeros((6, 8, 3), np.uint8))
        cv2.imwrite(str(nyu_root / "nyu_labels40" / f"{number}.png"), np.full((6, 8), FLOOR, np.uint8))
    train = list(range(0, 20, 2))
    scipy.io.savemat(nyu_root / "splits.mat", {"trainNdxs": np.array(train)[:, None] + 1,
                                               "testNdxs": np.array([[2], [4]])})
    assert load_dataset(f"nyu:{nyu_root}", "train").names == tuple(map(str, train))
    assert load_dataset(f"nyu:{nyu_root}?n=4", "train").names == ("0", "6", "12", "18")
    assert load_dataset(f"nyu:{nyu_root}?n=1", "train").names == ("0",)
    with pytest.raises(FsjaxError, match="'n=11': the train split has 10 frames"):
        load_dataset(f"nyu:{nyu_root}?n=11", "train")
    with pytest.raises(FsjaxError, match="option 'n' must be a positive integer, got 'x'"):
        load_dataset(f"nyu:{nyu_root}?n=x", "train")


def test_bad_options_and_files_are_one_line_errors(nyu_root, tmp_path_factory):
    with pytest.raises(FsjaxError, match="floor_mat=2"):
        load_dataset(f"nyu:{nyu_root}?floor_mat=2")
    with pytest.raises(FsjaxError, match="min_floor"):
        load_dataset(f"nyu:{nyu_root}?min_floor=x")
    with pytest.raises(FsjaxError, match="unknown option"):
        load_dataset(f"nyu:{nyu_root}?free=3")
    cv2.imwrite(str(nyu_root / "nyu_labels40" / "1.png"), np.full((6, 8), 45, np.uint8))
    with pytest.raises(FsjaxError, match="class value 45"):
        load_dataset(f"nyu:{nyu_root}", "test")
    (nyu_root / "splits.mat").unlink()
    with pytest.raises(FsjaxError, match="splits.mat: missing"):
        load_dataset(f"nyu:{nyu_root}", "test")


def write_unlabelled_maps(nyu_root, mirror=True):
    """h-0-0's test maps of frames 1 and 3: 1-based classes, 0 = unlabelled, mirrored left-right;
    the three rightmost columns of the frame unlabelled."""
    folder = nyu_root / "nyu_test_labels40"
    folder.mkdir(exist_ok=True)
    for n in (1, 3):
        classes = cv2.imread(str(nyu_root / "nyu_labels40" / f"{n}.png"), cv2.IMREAD_UNCHANGED)
        one_based = classes.astype(np.uint8) + 1
        one_based[:, -3:] = 0
        cv2.imwrite(str(folder / f"new_nyu_class40_{n + 1:04d}.png"),
                    one_based[:, ::-1] if mirror else one_based)


def test_unlabelled_ignore_leaves_nyus_unlabelled_pixels_out(nyu_root):
    write_unlabelled_maps(nyu_root)
    counted = load_dataset(f"nyu:{nyu_root}", "test")
    ignored = load_dataset(f"nyu:{nyu_root}?unlabelled=ignore", "test")
    assert ignored.names == counted.names
    np.testing.assert_array_equal(ignored.frames, counted.frames)
    assert (ignored.labels[:, :, -3:] == IGNORE).all()
    np.testing.assert_array_equal(ignored.labels[:, :, :-3], counted.labels[:, :, :-3])
    assert "unlabelled=ignore" in ignored.source
    assert load_dataset(f"nyu:{nyu_root}?unlabelled=obstacle", "test").labels.max() == 1


def test_unlabelled_ignore_refuses_what_it_cannot_check(nyu_root):
    with pytest.raises(FsjaxError, match="nyu_test_labels40: missing"):
        load_dataset(f"nyu:{nyu_root}?unlabelled=ignore", "test")
    write_unlabelled_maps(nyu_root, mirror=False)  # not in the frame's orientation
    with pytest.raises(FsjaxError, match="new_nyu_class40_0002.png: labelled pixels disagree"):
        load_dataset(f"nyu:{nyu_root}?unlabelled=ignore", "test")
    with pytest.raises(FsjaxError, match="test split only"):
        load_dataset(f"nyu:{nyu_root}?unlabelled=ignore", "train")
    with pytest.raises(FsjaxError, match="'unlabelled=maybe' must be one of obstacle, ignore"):
        load_dataset(f"nyu:{nyu_root}?unlabelled=maybe", "test")
