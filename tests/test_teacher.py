"""The teacher spec: labels are the named classes of the network's own class map, low-confidence
pixels are ignored, labels are cached on disk, and user mistakes are one FsjaxError line."""

import sys

import cv2
import numpy as np
import pytest

from conftest import require_module
from fsjax.data.dataset import FREE, IGNORE, OBSTACLE
from fsjax.data.spec import SCHEMES, _location_and_query, load_dataset
from fsjax.data.teacher import classes, network, split_frames, views
from fsjax.errors import FsjaxError

INT8 = "deeplabv3_mnv2_ade20k_int8.tflite"
UINT8 = "deeplabv3_mnv2_ade20k_uint8.tflite"
FRAME_SIZE = (144, 192)  # (H, W): not square, so the squash to 512x512 and back is exercised


@pytest.fixture
def litert():
    return require_module("ai_edge_litert", "teacher")


@pytest.fixture
def frame_dir(assets_dir, tmp_path):
    """Two 192x144 frames (a room with a cat, and its mirror image) in a folder."""
    bgr = cv2.resize(cv2.imread(str(assets_dir / "cat.bmp")), FRAME_SIZE[::-1],
                     interpolation=cv2.INTER_AREA)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), bgr)
    cv2.imwrite(str(folder / "b.png"), np.ascontiguousarray(bgr[:, ::-1]))
    return folder


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("FSJAX_CACHE", str(folder))
    return folder


def _argmax_at_frame(path, frame):
    """The TFLite graph's own ArgMax output for an RGB frame, resized (nearest) to the frame."""
    from ai_edge_litert.interpreter import Interpreter

    interpreter = Interpreter(model_path=str(path))
    interpreter.allocate_tensors()
    (inp,), (out,) = interpreter.get_input_details(), interpreter.get_output_details()
    square = cv2.resize(frame, tuple(inp["shape"][1:3][::-1]), interpolation=cv2.INTER_AREA)
    scale, zero_point = inp["quantization"]
    info = np.iinfo(inp["dtype"])
    quantized = np.clip(np.round((square / 127.5 - 1.0) / scale + zero_point), info.min, info.max)
    interpreter.set_tensor(inp["index"], quantized.astype(inp["dtype"])[None])
    interpreter.invoke()
    classes_512 = interpreter.get_tensor(out["index"])[0]
    return cv2.resize(classes_512, frame.shape[1::-1], interpolation=cv2.INTER_NEAREST_EXACT)


@pytest.mark.parametrize("filename", [INT8, UINT8])
def test_labels_are_the_named_classes_of_the_graphs_argmax(assets_dir, frame_dir, cache, litert,
                                                           filename):
    spec = (f"teacher:{frame_dir}?model={assets_dir / filename}&free=floor,person"
            f"&ignore=ceiling&min_confidence=0&val=0")
    data = load_dataset(spec, "train")
    assert data.names == ("a", "b") and data.frames.shape == (2, *FRAME_SIZE, 3)
    for frame, labels in zip(data.frames, data.labels):
        argmax = _argmax_at_frame(assets_dir / filename, frame)
        expected = np.where(np.isin(argmax, [4, 13]), FREE, OBSTACLE)
        expected[argmax == 6] = IGNORE
        np.testing.assert_array_equal(labels, expected)
        assert set(np.unique(labels)) == {OBSTACLE, FREE, IGNORE}  # the frame shows all three


def test_label_logic_on_a_made_up_class_map():
    names = ("other", "floor", "rug", "mirror")
    table = classes.class_table(names, free=("floor", "2"), ignore=("Mirror",))
    np.testing.assert_array_equal(table, [OBSTACLE, FREE, FREE, IGNORE])
    class_map = np.array([[0, 1, 2, 3],
                          [0, 1, 2, 3]])
    # p(obstacle), p(free) per pixel; the second row is unsure of every label.
    probabilities = np.array([[[0.9, 0.1], [0.2, 0.8], [0.3, 0.7], [0.0, 0.0]],
                              [[0.5, 0.4], [0.5, 0.5], [0.1, 0.3], [0.9, 0.1]]], np.float32)
    np.testing.assert_array_equal(classes.teacher_labels(class_map, probabilities, table, 0.6),
                                  [[OBSTACLE, FREE, FREE, IGNORE], [IGNORE] * 4])
    np.testing.assert_array_equal(classes.teacher_labels(class_map, probabilities, table, 0.0),
                                  [[OBSTACLE, FREE, FREE, IGNORE]] * 2)
    # unsure=obstacle: free only where the teacher is sure; an ignored class stays ignored
    np.testing.assert_array_equal(
        classes.teacher_labels(class_map, probabilities, table, 0.6, unsure=OBSTACLE),
        [[OBSTACLE, FREE, FREE, IGNORE], [OBSTACLE, OBSTACLE, OBSTACLE, IGNORE]])
    np.testing.assert_array_equal(classes.teacher_labels(class_map, None, table, 0.6),
                                  [[OBSTACLE, FREE, FREE, IGNORE]] * 2)


def test_decide_label_takes_the_most_probable_label_not_the_top_class():
    table = np.array([OBSTACLE, OBSTACLE, FREE, IGNORE], np.uint8)  # other, wall, floor, mirror
    # Softmax per pixel over the 4 classes. Pixel 0: floor is the top class at 0.4, but the
    # two obstacle classes sum to 0.55. Pixel 1: floor 0.45 outweighs the obstacles' 0.35.
    # Pixel 2: the ignored class outweighs both labels.
    softmax = np.array([[[0.3, 0.25, 0.4, 0.05], [0.2, 0.15, 0.45, 0.2],
                         [0.2, 0.1, 0.1, 0.6]]], np.float32)
    probabilities = classes.label_probabilities(np.log(softmax), table)
    top_class = softmax.argmax(-1)
    np.testing.assert_array_equal(classes.teacher_labels(top_class, probabilities, table, 0.0),
                                  [[FREE, FREE, IGNORE]])
    np.testing.assert_array_equal(classes.most_probable_labels(probabilities),
                                  [[OBSTACLE, FREE, IGNORE]])
    np.testing.assert_array_equal(classes.teacher_labels(None, probabilities, table, 0.0),
                                  [[OBSTACLE, FREE, IGNORE]])
    # the confidence rule applies to the chosen label: 0.55 and 0.45 are below 0.6
    np.testing.assert_array_equal(classes.teacher_labels(None, probabilities, table, 0.6),
                                  [[IGNORE, IGNORE, IGNORE]])


def test_decide_label_on_the_real_model_is_cached_apart_and_follows_the_probabilities(
        assets_dir, frame_dir, cache, litert):
    spec = f"teacher:{frame_dir}?model={assets_dir / INT8}&free=floor&val=0&min_confidence=0"
    by_class = load_dataset(spec, "train")
    by_label = load_dataset(spec + "&decide=label", "train")
    assert "&decide=label" in by_label.source and "&decide" not in by_class.source
    assert len({p.parent for p in (cache / "teacher").rglob("*.png")}) == 2
    teacher = network.open_teacher(network.read_model(assets_dir / INT8))
    table = classes.class_table(classes.ADE20K_32, ("floor",))
    changed = 0
    for frame, labels, class_labels in zip(by_label.frames, by_label.labels, by_class.labels):
        _, logits = teacher.predict(frame)
        p = teacher.to_frame(classes.label_probabilities(logits, table), FRAME_SIZE)
        np.testing.assert_array_equal(labels == FREE, p[..., 1] > p[..., 0])
        changed += int((labels != class_labels).sum())
    assert changed > 0  # the two decisions differ somewhere on these frames


@pytest.mark.parametrize("tta", ["flip", "squares"])
def test_tta_gives_a_frame_and_its_mirror_mirrored_labels(assets_dir, frame_dir, cache, litert,
                                                          tta):
    # frame_dir's second frame is the first one mirrored left-right.
    spec = (f"teacher:{frame_dir}?model={assets_dir / INT8}&free=floor&val=0&min_confidence=0.6"
            f"&decide=label")
    plain = load_dataset(spec, "train").labels
    averaged = load_dataset(spec + f"&tta={tta}", "train")
    assert averaged.source.endswith(f"&decide=label&tta={tta} [train]")
    assert len({p.parent for p in (cache / "teacher").rglob("*.png")}) == 2
    assert (plain[1] != plain[0][:, ::-1]).any()  # one pass is not mirror-symmetric
    np.testing.assert_array_equal(averaged.labels[1], averaged.labels[0][:, ::-1])
    assert (averaged.labels[0] != plain[0]).any()


def test_tta_squares_adds_the_end_squares_views_to_flip(assets_dir, frame_dir, cache, litert):
    spec = (f"teacher:{frame_dir}?model={assets_dir / INT8}&free=floor&val=0&min_confidence=0"
            f"&decide=label")
    flipped = load_dataset(spec + "&tta=flip", "train").labels
    squared = load_dataset(spec + "&tta=squares", "train")
    assert (squared.labels != flipped).any()
    teacher = network.open_teacher(network.read_model(assets_dir / INT8))
    table = classes.class_table(classes.ADE20K_32, ("floor",))
    frame = squared.frames[0]
    left = views.mirrored_probabilities(teacher, frame[:, :144], table)
    right = views.mirrored_probabilities(teacher, frame[:, 48:], table)
    whole = views.mirrored_probabilities(teacher, frame, table)
    p = whole / 2  # columns 0-47 are in the left square only, 144-191 in the right one only
    p[:, :48] += left[:, :48] / 2
    p[:, 48:144] += (left[:, 48:] + right[:, :96]) / 4
    p[:, 144:] += right[:, 96:] / 2
    np.testing.assert_allclose(views.squares_probabilities(teacher, frame, table), p, atol=1e-6)
    np.testing.assert_array_equal(squared.labels[0] == FREE, p[..., 1] > p[..., 0])


def test_end_squares_of_wide_tall_and_square_frames():
    assert views.end_squares((144, 192)) == [(slice(0, 144), slice(0, 144)),
                                             (slice(0, 144), slice(48, 192))]
    assert views.end_squares((300, 200)) == [(slice(0, 200), slice(0, 200)),
                                             (slice(100, 300), slice(0, 200))]
    assert views.end_squares((64, 64)) == [(slice(0, 64), slice(0, 64))]


def test_label_probabilities_sum_the_softmax_over_each_labels_classes():
    table = np.array([OBSTACLE, FREE, FREE, IGNORE], np.uint8)
    logits = np.log(np.array([[0.1, 0.2, 0.3, 0.4], [0.25, 0.25, 0.25, 0.25]], np.float32)) + 3.0
    np.testing.assert_allclose(classes.label_probabilities(logits, table),
                               [[0.1, 0.5], [0.25, 0.5]], rtol=1e-6)


@pytest.mark.parametrize("filename", [INT8, UINT8])
def test_the_logits_before_argmax_are_read_and_agree_with_it(assets_dir, frame_dir, litert,
                                                             filename):
    teacher = network.open_teacher(network.read_model(assets_dir / filename))
    assert teacher.graph.logits is not None and teacher.graph.classes == 32
    frame = cv2.cvtColor(cv2.imread(str(frame_dir / "a.png")), cv2.COLOR_BGR2RGB)
    class_map, logits = teacher.predict(frame)
    assert logits.shape == (128, 128, 32)
    # The logits, resampled to the frame along the graph's geometry, pick the graph's classes
    # (ties between quantized logits aside).
    resampled = np.concatenate([teacher.to_frame(np.ascontiguousarray(logits[..., i:i + 4]),
                                                 FRAME_SIZE) for i in range(0, 32, 4)], -1)
    assert (resampled.argmax(-1) == class_map).mean() > 0.97


def test_low_confidence_pixels_of_the_real_model_are_ignored(assets_dir, frame_dir, cache,
                                                             litert):
    spec = f"teacher:{frame_dir}?model={assets_dir / INT8}&val=0&min_confidence="
    every = load_dataset(spec + "0", "train").labels
    sure = load_dataset(spec + "0.6", "train").labels
    surest = load_dataset(spec + "0.95", "train").labels
    kept = sure != IGNORE
    np.testing.assert_array_equal(sure[kept], every[kept])  # kept labels are unchanged
    # unsure=obstacle: the same labels where sure, obstacle where not (cached apart)
    safe = load_dataset(spec + "0.6&unsure=obstacle", "train")
    np.testing.assert_array_equal(safe.labels[kept], every[kept])
    assert (safe.labels[~kept] == OBSTACLE).all() and (safe.labels != IGNORE).all()
    assert "unsure=obstacle" in safe.source and (load_dataset(spec + "0.6", "train").labels == sure).all()
    assert (every == IGNORE).sum() == 0  # nothing ignored by default names at 0
    assert 0 < (sure == IGNORE).sum() < (surest == IGNORE).sum() < sure.size


def test_a_second_load_reads_the_cache_without_the_interpreter(assets_dir, frame_dir, cache,
                                                               litert, monkeypatch):
    spec = f"teacher:{frame_dir}?model={assets_dir / INT8}&val=0"
    first = load_dataset(spec, "train")
    assert len(list((cache / "teacher").rglob("*.png"))) == 2

    def no_interpreter(*_):
        raise AssertionError("the interpreter was built although every label is cached")

    monkeypatch.setattr(network, "open_teacher", no_interpreter)
    again = load_dataset(spec, "train")
    np.testing.assert_array_equal(again.labels, first.labels)
    with pytest.raises(AssertionError, match="interpreter was built"):  # another mapping
        load_dataset(spec + "&free=floor", "train")


def test_a_folder_splits_into_train_and_a_val_block_at_its_end(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((32, 32, 3), 40 * i, np.uint8))
    assert split_frames(str(folder), "train", 0.4)[1] == ("0", "1", "2")
    assert split_frames(str(folder), "val", 0.4)[1] == ("3", "4")
    assert split_frames(str(folder), "train", None)[1] == ("0", "1", "2", "3", "4")
    with pytest.raises(FsjaxError, match="no test split"):
        split_frames(str(folder), "test", 0.4)
    with pytest.raises(FsjaxError, match=r"option 'val=0\.1': the val split .* is empty"):
        split_frames(str(folder), "val", 0.1)


def test_a_video_gives_its_frames_in_order(tmp_path):
    path = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(4):
        writer.write(np.full((48, 64, 3), 60 * i, np.uint8))
    writer.release()
    frames, names = split_frames(str(path), "val", 0.5)
    assert names == ("frame_000002", "frame_000003") and frames.shape == (2, 48, 64, 3)
    assert abs(int(frames[1].mean()) - 180) < 8  # the last frame, JPEG-compressed


def test_a_wrapped_spec_gives_its_frames_and_keeps_its_options(tmp_path):
    for sub in ("images", "masks"):
        (tmp_path / "data" / sub).mkdir(parents=True)
    for name in ("x", "y"):
        cv2.imwrite(str(tmp_path / "data" / "images" / f"{name}.png"), np.zeros((32, 40, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "data" / "masks" / f"{name}.png"), np.zeros((32, 40), np.uint8))
    frames, names = split_frames(f"folder:{tmp_path / 'data'}", "val", None)
    assert frames.shape == (2, 32, 40, 3) and names == ("x", "y")
    with pytest.raises(FsjaxError, match="option 'val' is for a folder or a video"):
        split_frames(f"folder:{tmp_path / 'data'}", "val", 0.1)
    teacher, camvid = SCHEMES["teacher"], SCHEMES["camvid"]
    assert _location_and_query("nyu:/d?n=50?model=m.tflite", teacher) == ("nyu:/d?n=50",
                                                                          "model=m.tflite")
    assert _location_and_query("/frames", teacher) == ("/frames", "")
    assert _location_and_query("/d?free=3?x", camvid) == ("/d", "free=3?x")


def test_the_built_in_class_names_are_the_label_file(assets_dir):
    assert classes.read_class_names(assets_dir / "ade20k_32_labels.txt") == classes.ADE20K_32


@pytest.mark.parametrize("options, message", [
    ("model=MISSING.tflite", r"^teacher: option 'model': '.*missing\.tflite' not found$"),
    ("model=LABELS", r"^teacher: option 'model': '.*ade20k_32_labels\.txt': not a TensorFlow "
                     r"Lite model"),
    ("model=MODEL&free=flor", r"^teacher: option 'free': unknown class 'flor'; the teacher's "
                              r"classes are 0 other, 1 wall,"),
    ("model=MODEL&ignore=floor", r"^teacher: class 'floor' is in both 'free' and 'ignore'$"),
    ("model=MODEL&min_confidence=1.5", r"^teacher: option 'min_confidence' must be a number "
                                       r"from 0 to 1, got '1\.5'$"),
    ("model=MODEL&unsure=free", r"^teacher: option 'unsure' must be one of ignore, obstacle, got "
                                r"'free'$"),
    ("model=MODEL&decide=vote", r"^teacher: option 'decide' must be one of class, label, got "
                                r"'vote'$"),
    ("model=MODEL&tta=scale", r"^teacher: option 'tta' must be one of none, flip, squares, got "
                              r"'scale'$"),
    ("model=MODEL&tta=flip", r"^teacher: option 'tta=flip' averages the labels' probabilities "
                             r"and needs decide=label$"),
    ("free=floor", r"^teacher: needs option 'model=PATH\.tflite'"),
    ("model=MODEL&n=5", r"^teacher: unknown option\(s\) n; known: model,"),
])
def test_mistakes_are_one_line_naming_the_option(assets_dir, frame_dir, options, message):
    options = (options.replace("MISSING", str(frame_dir / "missing"))
               .replace("LABELS", str(assets_dir / "ade20k_32_labels.txt"))
               .replace("MODEL", str(assets_dir / INT8)))
    with pytest.raises(FsjaxError, match=message) as error:
        load_dataset(f"teacher:{frame_dir}?{options}", "train")
    assert "\n" not in str(error.value)


def test_an_empty_or_missing_frame_source_is_one_line(assets_dir, tmp_path):
    model = assets_dir / INT8
    (tmp_path / "empty").mkdir()
    with pytest.raises(FsjaxError, match=r"^teacher: frames: .*empty: no image files"):
        load_dataset(f"teacher:{tmp_path / 'empty'}?model={model}", "train")
    with pytest.raises(FsjaxError, match=r"^teacher: frames '.*nowhere': no such folder or "
                                         r"video, nor a dataset spec"):
        load_dataset(f"teacher:{tmp_path / 'nowhere'}?model={model}", "train")


def test_a_missing_interpreter_names_the_install_line(assets_dir, frame_dir, cache, monkeypatch):
    monkeypatch.setitem(sys.modules, "ai_edge_litert.interpreter", None)  # import fails
    with pytest.raises(FsjaxError, match=r"^teacher: option 'model': the teacher needs the TFLite "
                                         r"interpreter ai-edge-litert: pip install "
                                         r"\"fsjax\[teacher\]\""):
        load_dataset(f"teacher:{frame_dir}?model={assets_dir / INT8}&val=0", "train")
