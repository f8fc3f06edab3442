"""Leave-out splits (holdout=PREFIX): train never holds a held-out frame, val holds all of them."""

import cv2
import numpy as np
import pytest

from fsjax.data.spec import load_dataset, load_dataset_by_size
from fsjax.errors import FsjaxError


def write_folder(root, names, size=(8, 12)):
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for i, name in enumerate(names):
        image = np.full(size + (3,), i * 10, np.uint8)
        mask = np.zeros(size, np.uint8)
        mask[size[0] // 2:] = 255
        cv2.imwrite(str(root / "images" / f"{name}.png"), image)
        cv2.imwrite(str(root / "masks" / f"{name}.png"), mask)


def test_folder_holdout_groups_by_prefix(tmp_path):
    write_folder(tmp_path, ["hall_1", "hall_2", "lab_1", "lab_2", "yard_1"])
    spec = f"folder:{tmp_path}?holdout=lab,yard"
    train, val = load_dataset(spec, "train"), load_dataset(spec, "val")
    assert train.names == ("hall_1", "hall_2")
    assert val.names == ("lab_1", "lab_2", "yard_1")
    assert val.frames[0, 0, 0, 0] == 20  # the frames travel with their names
    assert "holdout=lab,yard" in val.source
    with pytest.raises(FsjaxError, match="folder: option 'holdout=kitchen': no frame name starts "
                                         "with 'kitchen'; the name groups are hall, lab, yard"):
        load_dataset(f"folder:{tmp_path}?holdout=kitchen", "train")
    with pytest.raises(FsjaxError, match="holdout=lab.*never read"):
        load_dataset(f"folder:{tmp_path}?holdout=lab", "test")
    with pytest.raises(FsjaxError, match="leaves no train frames"):
        load_dataset(f"folder:{tmp_path}?holdout=hall,lab,yard", "train")


def test_eval_reads_a_folder_holdout(tmp_path):
    """`fsjax eval --data "folder:...?holdout=P"` loads through load_dataset_by_size."""
    write_folder(tmp_path, ["hall_1", "lab_1", "lab_2"])
    [val] = load_dataset_by_size(f"folder:{tmp_path}?holdout=lab", "val")
    assert val.names == ("lab_1", "lab_2")
    with pytest.raises(FsjaxError, match="unknown option"):
        load_dataset_by_size(f"folder:{tmp_path}?hold=lab", "val")


def test_folder_holdout_with_split_folders_takes_val_from_train_and_val(tmp_path):
    write_folder(tmp_path / "train", ["a_1", "a_2", "b_1"])
    write_folder(tmp_path / "val", ["a_3", "b_2"])
    spec = f"folder:{tmp_path}?holdout=b"
    assert load_dataset(spec, "train").names == ("a_1", "a_2")
    assert load_dataset(spec, "val").names == ("b_1", "b_2")


def test_camvid_leave_one_sequence_out(camvid_dir, monkeypatch):
    from fsjax.data import camvid

    read = []
    original = camvid.pair_by_stem
    monkeypatch.setattr(camvid, "pair_by_stem",
                        lambda folder, *a: read.append(folder.name) or original(folder, *a))
    spec = f"camvid:{camvid_dir}?holdout=0016E5"
    train, val = load_dataset(spec, "train"), load_dataset(spec, "val")
    everything = load_dataset(f"camvid:{camvid_dir}", "train").names \
        + load_dataset(f"camvid:{camvid_dir}", "val").names
    assert not any(name.startswith("0016E5") for name in train.names)
    assert set(val.names) == {n for n in everything if n.startswith("0016E5")}
    assert len(val) == 305 and len(train) == 163  # 204 + 101 frames of 0016E5 held out
    with pytest.raises(FsjaxError, match="camvid: option 'holdout=0016E5' gives train and val"):
        load_dataset(spec, "test")
    assert "test" not in read and "testannot" not in read  # nothing of the test split is read
    with pytest.raises(FsjaxError, match="holdout=0099XX.*groups are 0001TP, 0006R0, 0016E5"):
        load_dataset(f"camvid:{camvid_dir}?holdout=0099XX", "val")
