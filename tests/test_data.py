"""Tests of fsjax.data: dataset specs, readers, validation, caching, prepare and batches."""

import os
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from fsjax import preprocess, train
from fsjax.config import ModelConfig
from fsjax.data import decode
from fsjax.data.batches import (batch_indices, eval_batches, prepare,
                                random_batches)
from fsjax.data.camvid import load_camvid
from fsjax.data.dataset import FREE, IGNORE, OBSTACLE, Dataset
from fsjax.data.files import MAX_PROBLEM_LINES
from fsjax.data.folder import load_folder
from fsjax.data.spec import SCHEMES, load_dataset
from fsjax.errors import FsjaxError


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh, private decode cache (disk and memory) for one test."""
    monkeypatch.setenv(decode.CACHE_ENV, str(tmp_path / "cache"))
    decode.clear_memory_cache()
    yield tmp_path / "cache"
    decode.clear_memory_cache()


@pytest.fixture(scope="module")
def camvid(camvid_dir_module):
    """CamVid train and val, decoded once for the module (memory cache only)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(decode.CACHE_ENV, "off")
        decode.clear_memory_cache()
        yield {
            "root": camvid_dir_module,
            "train": load_dataset(f"camvid:{camvid_dir_module}", "train"),
            "val": load_dataset(f"camvid:{camvid_dir_module}", "val"),
            "train_pavement": load_dataset(f"camvid:{camvid_dir_module}?free=3,4", "train"),
        }
        decode.clear_memory_cache()


@pytest.fixture(scope="module")
def camvid_dir_module():
    from conftest import require_shared
    return require_shared("data", "camvid")


def write_image(path: Path, array: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)
    return path


def make_folder(root: Path, count: int = 3, height: int = 12, width: int = 16,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A folder dataset of random RGB frames and 0/255 masks; returns (frames RGB, masks)."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (count, height, width, 3), dtype=np.uint8)
    masks = (rng.random((count, height, width)) < 0.5).astype(np.uint8) * 255
    for i in range(count):
        write_image(root / "images" / f"f{i}.png", frames[i][..., ::-1])  # cv2 writes BGR
        write_image(root / "masks" / f"f{i}.png", masks[i])
    return frames, masks


def problems_of(error: pytest.ExceptionInfo) -> list[str]:
    return [line.strip() for line in str(error.value).splitlines()[1:]]


# --------------------------------------------------------------------------- CamVid

def test_camvid_split_counts(camvid):
    train, val = camvid["train"], camvid["val"]
    assert len(train) == 367 and len(val) == 101
    assert train.frames.shape == (367, 360, 480, 3) and train.frames.dtype == np.uint8
    assert train.labels.shape == (367, 360, 480) and train.labels.dtype == np.uint8
    assert len(set(train.names)) == 367 and not set(train.names) & set(val.names)


def test_camvid_frames_and_label_mapping(camvid):
    root, train = camvid["root"], camvid["train"]
    for index in (0, 200, 366):
        name = train.names[index]
        bgr = cv2.imread(str(root / "train" / f"{name}.png"), cv2.IMREAD_COLOR)
        classes = cv2.imread(str(root / "trainannot" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(train.frames[index], bgr[..., ::-1])
        labels = train.labels[index]
        np.testing.assert_array_equal(labels == FREE, classes == 3)
        np.testing.assert_array_equal(labels == IGNORE, classes == 11)
        np.testing.assert_array_equal(labels == OBSTACLE, (classes != 3) & (classes != 11))
        pavement = camvid["train_pavement"].labels[index]
        np.testing.assert_array_equal(pavement == FREE, (classes == 3) | (classes == 4))
        np.testing.assert_array_equal(pavement == IGNORE, classes == 11)
    assert set(np.unique(train.labels)) == {OBSTACLE, FREE, IGNORE}
    assert (camvid["train_pavement"].labels == FREE).sum() > (train.labels == FREE).sum()


def test_camvid_arrays_are_read_only(camvid):
    with pytest.raises(ValueError):
        camvid["train"].frames[0, 0, 0, 0] = 1
    with pytest.raises(ValueError):
        camvid["train"].labels[0, 0, 0] = 1


def test_camvid_missing_split_names_both_folders(tmp_path, cache):
    write_image(tmp_path / "train" / "a.png", np.zeros((8, 8, 3), np.uint8))
    write_image(tmp_path / "trainannot" / "a.png", np.full((8, 8), 3, np.uint8))
    assert len(load_camvid(tmp_path, "train")) == 1
    with pytest.raises(FsjaxError) as error:
        load_camvid(tmp_path, "test")
    assert problems_of(error) == ["test: missing folder", "testannot: missing folder"]


def test_camvid_bad_annotations_all_reported(tmp_path, cache):
    write_image(tmp_path / "val" / "a.png", np.zeros((8, 8, 3), np.uint8))
    write_image(tmp_path / "val" / "b.png", np.zeros((8, 8, 3), np.uint8))
    write_image(tmp_path / "val" / "c.png", np.zeros((8, 8, 3), np.uint8))
    bad_values = np.full((8, 8), 3, np.uint8)
    bad_values[0, :2] = (12, 200)
    write_image(tmp_path / "valannot" / "a.png", bad_values)
    write_image(tmp_path / "valannot" / "b.png", np.zeros((8, 8, 3), np.uint8) + (0, 0, 9))
    write_image(tmp_path / "valannot" / "c.png", np.full((8, 8), 11, np.uint8))
    with pytest.raises(FsjaxError) as error:
        load_camvid(tmp_path, "val")
    problems = problems_of(error)
    assert len(problems) == 2
    assert problems[0].startswith("valannot/a.png:") and "12, 200" in problems[0]
    assert problems[1].startswith("valannot/b.png:") and "single-channel" in problems[1]


@pytest.mark.parametrize("free", [(11,), (-1,), (3, 42)])
def test_camvid_rejects_bad_free_classes(tmp_path, free):
    with pytest.raises(FsjaxError, match="free class"):
        load_camvid(tmp_path, "train", free)


# --------------------------------------------------------------------------- folder

def test_folder_loads(tmp_path, cache):
    frames, masks = make_folder(tmp_path / "data")
    dataset = load_dataset(f"folder:{tmp_path / 'data'}")
    assert dataset.names == ("f0", "f1", "f2")
    np.testing.assert_array_equal(dataset.frames, frames)
    np.testing.assert_array_equal(dataset.labels, (masks != 0).astype(np.uint8))
    assert dataset.source.startswith("folder:")
    # Without split folders every split reads the same frames.
    np.testing.assert_array_equal(load_dataset(f"folder:{tmp_path / 'data'}", "val").frames,
                                  frames)


def test_folder_of_mixed_sizes_is_resized_to_the_common_size(tmp_path, cache, capsys):
    frames, masks = make_folder(tmp_path, count=3, height=12, width=16)
    rng = np.random.default_rng(1)
    big = rng.integers(0, 256, (24, 20, 3), dtype=np.uint8)
    big_mask = np.zeros((24, 20), np.uint8)
    big_mask[9:] = 255
    write_image(tmp_path / "images" / "f1b.png", big[..., ::-1])
    write_image(tmp_path / "masks" / "f1b.png", big_mask)
    dataset = load_folder(tmp_path)
    assert dataset.names == ("f0", "f1", "f1b", "f2")                  # file order kept
    assert dataset.frames.shape == (4, 12, 16, 3) and not dataset.frames.flags.writeable
    np.testing.assert_array_equal(dataset.frames[[0, 1, 3]], frames)  # common size untouched
    np.testing.assert_array_equal(dataset.frames[2], cv2.resize(big, (16, 12),
                                                                interpolation=cv2.INTER_AREA))
    expected_mask = cv2.resize((big_mask > 0).astype(np.uint8), (16, 12),
                               interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(dataset.labels[2], expected_mask)
    assert set(np.unique(dataset.labels[2])) == {0, 1}
    assert "1 of 4 resized to 16x12" in capsys.readouterr().err


def test_folder_uses_split_subfolders(tmp_path, cache):
    train_frames, _ = make_folder(tmp_path / "train", count=3, seed=1)
    val_frames, _ = make_folder(tmp_path / "val", count=2, seed=2)
    np.testing.assert_array_equal(load_folder(tmp_path, "train").frames, train_frames)
    np.testing.assert_array_equal(load_folder(tmp_path, "val").frames, val_frames)
    with pytest.raises(FsjaxError, match="no 'test' split.*train, val"):
        load_folder(tmp_path, "test")


def test_folder_masks_in_other_formats(tmp_path, cache):
    root = tmp_path / "data"
    write_image(root / "images" / "grey.jpg", np.full((6, 7, 3), 90, np.uint8))
    write_image(root / "masks" / "grey.png", np.tile(np.array([0, 1], np.uint16), (6, 4))[:, :7])
    write_image(root / "images" / "rgb.png", np.zeros((6, 7, 3), np.uint8))
    rgb_mask = np.zeros((6, 7, 3), np.uint8)
    rgb_mask[2:] = 255
    write_image(root / "masks" / "rgb.png", rgb_mask)
    dataset = load_folder(root)
    assert dataset.names == ("grey", "rgb")
    np.testing.assert_array_equal(dataset.labels[0], np.tile([0, 1], (6, 4))[:, :7])
    np.testing.assert_array_equal(dataset.labels[1], rgb_mask[..., 0] // 255)


def test_folder_two_missing_masks_both_named(tmp_path, cache):
    make_folder(tmp_path, count=4)
    (tmp_path / "masks" / "f1.png").unlink()
    (tmp_path / "masks" / "f3.png").unlink()
    with pytest.raises(FsjaxError) as error:
        load_folder(tmp_path)
    assert str(tmp_path) in str(error.value).splitlines()[0]
    assert problems_of(error) == ["images/f1.png: no mask 'f1.*' in masks",
                                  "images/f3.png: no mask 'f3.*' in masks"]


def test_folder_every_kind_of_problem_in_one_error(tmp_path, cache):
    make_folder(tmp_path, count=3, height=12, width=16)
    write_image(tmp_path / "masks" / "orphan.png", np.zeros((12, 16), np.uint8))  # no frame
    write_image(tmp_path / "images" / "small.png", np.zeros((6, 8, 3), np.uint8))  # other size:
    write_image(tmp_path / "masks" / "small.png", np.zeros((6, 8), np.uint8))      # not a problem
    write_image(tmp_path / "masks" / "f0.png", np.zeros((10, 16), np.uint8))  # mask size
    write_image(tmp_path / "masks" / "f1.png", np.arange(12 * 16, dtype=np.uint8).reshape(12, 16))
    (tmp_path / "images" / "f2.png").write_bytes(b"not a png")  # unreadable
    with pytest.raises(FsjaxError) as error:
        load_folder(tmp_path)
    problems = problems_of(error)
    assert str(error.value).splitlines()[0].endswith("4 problems found")
    expected_starts = ["masks/orphan.png: no frame",
                       "masks/f0.png: mask is 10x16 but its frame",
                       "masks/f1.png: mask has 192 distinct values",
                       "images/f2.png: not a readable"]
    for start in expected_starts:
        assert sum(problem.startswith(start) for problem in problems) == 1, (start, problems)


def test_folder_empty_and_missing(tmp_path, cache):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "notes.txt").write_text("not an image")
    with pytest.raises(FsjaxError) as error:
        load_folder(tmp_path)
    problems = problems_of(error)
    assert problems[0].startswith("images: no images")
    assert problems[1] == "masks: missing folder"
    with pytest.raises(FsjaxError, match="missing folder"):
        load_folder(tmp_path / "nowhere")


def test_problem_list_is_capped(tmp_path, cache):
    make_folder(tmp_path, count=MAX_PROBLEM_LINES + 5, height=4, width=4)
    for mask in (tmp_path / "masks").iterdir():
        mask.unlink()
    write_image(tmp_path / "masks" / "x.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(FsjaxError) as error:
        load_folder(tmp_path)
    lines = str(error.value).splitlines()
    assert lines[0].endswith(f"{MAX_PROBLEM_LINES + 6} problems found")
    assert len(lines) == 1 + MAX_PROBLEM_LINES + 1 and lines[-1].strip() == "... and 6 more"


# --------------------------------------------------------------------------- cache

def test_cache_hit_returns_equal_arrays(tmp_path, cache):
    make_folder(tmp_path / "data")
    first = load_folder(tmp_path / "data")
    again = load_folder(tmp_path / "data")
    assert again.frames is first.frames  # in-memory hit
    assert len(list(cache.iterdir())) == 1
    decode.clear_memory_cache()
    from_disk = load_folder(tmp_path / "data")
    assert from_disk.frames is not first.frames
    np.testing.assert_array_equal(from_disk.frames, first.frames)
    np.testing.assert_array_equal(from_disk.labels, first.labels)
    assert not from_disk.frames.flags.writeable


def test_cache_notices_changed_files(tmp_path, cache):
    _, masks = make_folder(tmp_path / "data")
    load_folder(tmp_path / "data")
    mask_path = tmp_path / "data" / "masks" / "f1.png"
    write_image(mask_path, 255 - masks[1])
    os.utime(mask_path, ns=(0, 1))  # a new mtime even on a coarse-clock filesystem
    reloaded = load_folder(tmp_path / "data")
    np.testing.assert_array_equal(reloaded.labels[1], (masks[1] == 0).astype(np.uint8))


def test_cache_can_be_disabled(tmp_path, monkeypatch):
    monkeypatch.setenv(decode.CACHE_ENV, "off")
    decode.clear_memory_cache()
    frames, _ = make_folder(tmp_path / "data")
    np.testing.assert_array_equal(load_folder(tmp_path / "data").frames, frames)
    assert decode.cache_dir() is None and not any(tmp_path.glob("**/*.npy"))
    decode.clear_memory_cache()


def test_damaged_disk_entry_is_rebuilt(tmp_path, cache):
    frames, _ = make_folder(tmp_path / "data")
    load_folder(tmp_path / "data")
    (entry,) = cache.iterdir()
    (entry / "frames.npy").write_bytes(b"garbage")
    decode.clear_memory_cache()
    np.testing.assert_array_equal(load_folder(tmp_path / "data").frames, frames)
    decode.clear_memory_cache()
    np.testing.assert_array_equal(np.load(entry / "frames.npy"), frames)


# --------------------------------------------------------------------------- spec strings

def test_spec_errors(tmp_path):
    with pytest.raises(FsjaxError, match="unknown kind 'imagenet'.*folder:PATH.*camvid:PATH"):
        load_dataset("imagenet:/data")
    with pytest.raises(FsjaxError, match="unknown kind"):
        load_dataset(str(tmp_path))
    with pytest.raises(FsjaxError, match="synthetic: takes no path"):
        load_dataset("synthetic:count=10")
    with pytest.raises(FsjaxError, match="option 'n' must be a positive integer, got '0'"):
        load_dataset("synthetic:?n=0")
    with pytest.raises(FsjaxError, match="unknown option.*count"):
        load_dataset("synthetic:?count=10")
    with pytest.raises(FsjaxError, match="unknown option.*colour"):
        load_dataset(f"camvid:{tmp_path}?colour=red")
    with pytest.raises(FsjaxError, match="free=3,x"):
        load_dataset(f"camvid:{tmp_path}?free=3,x")
    with pytest.raises(FsjaxError, match="unknown option"):
        load_dataset(f"folder:{tmp_path}?free=3")
    with pytest.raises(FsjaxError, match="needs a path"):
        load_dataset("folder:")
    with pytest.raises(FsjaxError, match="split 'validation'"):
        load_dataset(f"folder:{tmp_path}", "validation")
    assert set(SCHEMES) == {"folder", "camvid", "nyu", "synthetic", "teacher", "mix"}


# --------------------------------------------------------------------------- prepare

def tiny_dataset(count=5, height=30, width=20, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (count, height, width, 3), dtype=np.uint8)
    labels = rng.choice(np.array([0, 1, 255], np.uint8), (count, height, width))
    return Dataset(frames, labels, tuple(f"n{i}" for i in range(count)), "test")


def test_prepare_crops_the_top_third():
    dataset = tiny_dataset(height=30, width=20)
    frames, labels = dataset.frames.copy(), dataset.labels.copy()
    frames[:, :10], labels[:, :10] = 255, IGNORE
    frames[:, 10:], labels[:, 10:] = 7, FREE
    images, out_labels = prepare(Dataset(frames, labels, dataset.names, "test"), 16)
    assert images.shape == (5, 16, 16, 3) and images.dtype == np.float32
    assert out_labels.shape == (5, 16, 16) and out_labels.dtype == np.uint8
    assert (images == 7).all() and (out_labels == FREE).all()


def test_prepare_at_crop_size_is_the_crop():
    dataset = tiny_dataset(height=30, width=20)
    assert preprocess.crop_top(30) == 10
    images, labels = prepare(dataset, 20)
    np.testing.assert_array_equal(images, dataset.frames[:, 10:])
    np.testing.assert_array_equal(labels, dataset.labels[:, 10:])


def test_prepare_shrinks_with_the_inference_filter_and_keeps_label_values():
    dataset = tiny_dataset(height=48, width=64)
    images, labels = prepare(dataset, 16)  # crop 32x64 -> 16x16
    np.testing.assert_array_equal(images, np.asarray(preprocess.resize(dataset.frames[:, 16:], 16)))
    # an antialiased shrink: a smooth frame's 2x4 block means, to within a grey level
    ramp = np.broadcast_to(np.linspace(0, 255, 64)[None, None, :, None], (2, 48, 64, 3))
    smooth = Dataset(np.rint(ramp).astype(np.uint8), dataset.labels[:2], ("a", "b"), "test")
    blocks = smooth.frames[:, 16:].astype(np.float64).reshape(2, 16, 2, 16, 4, 3).mean((2, 4))
    assert np.abs(prepare(smooth, 16)[0][:, :, 1:-1] - blocks[:, :, 1:-1]).max() <= 1.0
    assert set(np.unique(labels)) <= {0, 1, 255}
    assert prepare(dataset, 16)[0] is images  # cached


def test_prepare_on_camvid(camvid):
    images, labels = prepare(camvid["val"], 64)
    assert images.shape == (101, 64, 64, 3) and labels.shape == (101, 64, 64)
    assert set(np.unique(labels)) == {0, 1, 255}
    # Road is (all but a few pixels) below the top third, so the crop keeps it in 2/3 of
    # the area.
    full = camvid["val"].labels == FREE
    assert full[:, :120].sum() < 1e-5 * full.sum()
    np.testing.assert_allclose((labels == FREE).mean(),
                               1.5 * full.mean(), rtol=0.02)


def test_training_batches_give_the_network_what_inference_gives_it():
    """One preprocessing path: a frame's model input through prepare + the batcher (no
    augmentation) + the train step's model_inputs equals fsjax.preprocess.preprocess of the
    frame, as eval, infer and the pipeline compute it. Odd sizes, so the crop rounds."""
    dataset = tiny_dataset(count=6, height=91, width=122, seed=3)
    config = ModelConfig(size=32)
    images, labels = prepare(dataset, config.size)
    with random_batches(images, labels, 4, seed=1, prefetch=0) as batches:
        batch_images, _ = next(batches)
    indices = batch_indices(len(images), 4, 1, 0)
    image, aux = jax.jit(train.model_inputs, static_argnums=1)(batch_images, config)
    expected_image, expected_aux = jax.jit(preprocess.preprocess, static_argnums=1)(
        dataset.frames[indices], config.size)
    np.testing.assert_array_equal(np.asarray(image), np.asarray(expected_image))
    np.testing.assert_array_equal(np.asarray(aux), np.asarray(expected_aux))


def test_prepare_rejects_bad_size():
    with pytest.raises(FsjaxError, match="size"):
        prepare(tiny_dataset(), 0)


# --------------------------------------------------------------------------- batches

def small_arrays(count=10, size=4):
    images = np.arange(count * size * size * 3, dtype=np.int64).reshape(count, size, size, 3)
    images = (images % 251).astype(np.uint8)
    labels = np.broadcast_to(np.arange(count, dtype=np.uint8)[:, None, None],
                             (count, size, size)).copy()
    return images, labels


def test_batch_indices_cover_every_epoch():
    stream = np.concatenate([batch_indices(10, 4, seed=3, step=k) for k in range(10)])
    for epoch in range(4):
        assert sorted(stream[epoch * 10:(epoch + 1) * 10]) == list(range(10))
    assert not np.array_equal(stream[:10], stream[10:20])  # a new order each epoch
    big = batch_indices(3, 7, seed=0, step=2)  # a batch larger than the dataset
    assert big.shape == (7,) and set(big) == {0, 1, 2}


def test_random_batches_deterministic_and_resumable():
    images, labels = small_arrays()
    with random_batches(images, labels, 4, seed=5) as run:
        uninterrupted = [next(run) for _ in range(8)]
    with random_batches(images, labels, 4, seed=5) as again:
        repeated = [next(again) for _ in range(8)]
    with random_batches(images, labels, 4, seed=5, start_step=5, prefetch=0) as resumed:
        tail = [next(resumed) for _ in range(3)]
        assert resumed.step == 8
    with random_batches(images, labels, 4, seed=6) as other:
        different = [next(other) for _ in range(8)]
    for k, (batch_images, batch_labels) in enumerate(uninterrupted):
        indices = batch_indices(10, 4, 5, k)
        np.testing.assert_array_equal(batch_images, images[indices])
        np.testing.assert_array_equal(batch_labels, labels[indices])
        np.testing.assert_array_equal(repeated[k][0], batch_images)
    for k in range(3):
        np.testing.assert_array_equal(tail[k][0], uninterrupted[5 + k][0])
        np.testing.assert_array_equal(tail[k][1], uninterrupted[5 + k][1])
    assert any(not np.array_equal(a[1], b[1]) for a, b in zip(uninterrupted, different))
    assert uninterrupted[0][0].shape == (4, 4, 4, 3) and uninterrupted[0][0].dtype == np.uint8


def test_random_batches_close_stops_the_thread():
    images, labels = small_arrays()
    run = random_batches(images, labels, 2, seed=0, prefetch=3)
    next(run)
    run.close()
    assert not run._thread.is_alive()
    with pytest.raises(StopIteration):
        next(run)


@pytest.mark.parametrize("kwargs, field", [({"batch_size": 0}, "field 'batch_size'"),
                                           ({"seed": -1}, "seed"),
                                           ({"start_step": 1.5}, "field 'start_step'")])
def test_random_batches_rejects_bad_arguments(kwargs, field):
    images, labels = small_arrays()
    arguments = {"batch_size": 2, "seed": 0, **kwargs}
    with pytest.raises(FsjaxError, match=field):
        random_batches(images, labels, **arguments)


def test_eval_batches_pad_and_mark_validity():
    images, labels = small_arrays(count=10)
    batches = list(eval_batches(images, labels, 4))
    assert len(batches) == 3
    assert all(b[0].shape == (4, 4, 4, 3) and b[1].shape == (4, 4, 4) for b in batches)
    np.testing.assert_array_equal(batches[2][2], [True, True, False, False])
    valid = np.concatenate([b[1][b[2]] for b in batches])
    np.testing.assert_array_equal(valid, labels)


def test_batches_need_not_the_distributed_layer():
    """fsjax.data.batches sits below fsjax.distributed (which reaches up to fsjax.evaluate)."""
    import os
    import subprocess
    import sys

    code = ("import sys, fsjax.data.batches; "
            "print([m for m in ('fsjax.distributed', 'fsjax.evaluate') if m in sys.modules])")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True)
    assert out.stdout.strip() == "[]"
