"""ModelConfig.keep, the share of a frame's rows the network sees: evaluation, the pipeline's
points, the robot's freespace image, training data and the command line all follow it."""

import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import evaluate, geometry, pipeline, preprocess
from fsjax.config import DEFAULT_KEEP, CameraConfig, ModelConfig
from fsjax.errors import FsjaxError
from fsjax.model import FreespaceNet

SIZE, HEIGHT, WIDTH = 32, 48, 64
CAMERA = CameraConfig.default_for(WIDTH, HEIGHT, max_range_m=3.0)


def bright_is_free(variables, image, aux=None):
    """A stand-in network: free where the input's red channel is bright."""
    red = image[..., 0].astype(jnp.float32)
    return jnp.stack([-red, red], axis=-1)


def frames_bright_above(row: int) -> np.ndarray:
    """(2, 48, 64, 3) uint8: bright rows above ``row``, dark below."""
    frames = np.zeros((2, HEIGHT, WIDTH, 3), np.uint8)
    frames[:, :row] = 255
    return frames


@pytest.mark.parametrize("keep", [DEFAULT_KEEP, 1.0])
def test_evaluation_crops_and_maps_back_by_the_configs_keep(keep):
    model = FreespaceNet(ModelConfig(size=SIZE, aux=False, keep=keep))
    predict = evaluate.make_predict_fn(model, bright_is_free)
    free = np.asarray(predict(None, frames_bright_above(12)))
    if keep == 1.0:  # the network saw the bright top rows, and they map back to the top rows
        assert free[:, :10].all() and not free[:, 14:].any()
    else:  # the crop starts at row 16: nothing bright is seen, nothing above it is free
        assert preprocess.crop_top(HEIGHT, keep) == 16 and not free.any()


def test_the_pipeline_projects_border_points_through_the_configs_crop():
    frames = frames_bright_above(0)
    frames[:, :30] = 0  # bright (free) floor below row 30
    points = {}
    for keep in (DEFAULT_KEEP, 1.0):
        config = ModelConfig(size=SIZE, aux=False, keep=keep)
        out = pipeline.make_pipeline(config, CAMERA, "vertical", 16, network=bright_is_free)(
            None, frames)
        expected, valid = geometry.model_pixels_to_ground(out.uv, out.border_valid, CAMERA,
                                                          SIZE, keep)
        np.testing.assert_allclose(np.asarray(out.points), np.asarray(expected), atol=1e-5)
        assert np.asarray(valid).any()
        points[keep] = np.asarray(out.points)[np.asarray(out.point_valid)]
    # the same image row is found either way, so the ground points agree across the crops
    np.testing.assert_allclose(np.sort(points[1.0][:, 0]), np.sort(points[DEFAULT_KEEP][:, 0]),
                               atol=0.05)


@pytest.mark.parametrize("keep", [DEFAULT_KEEP, 1.0])
def test_the_robots_freespace_image_follows_the_configs_crop(keep):
    from fsjax.ros.processor import FrameProcessor

    config = ModelConfig(size=SIZE, aux=False, keep=keep)
    processor = FrameProcessor(config, None, n_points=8, network=bright_is_free)
    result = processor.process(frames_bright_above(12)[0], 5, CAMERA, "cam")
    mask = dict(result.messages)["freespace"].fields["data"].reshape(HEIGHT, WIDTH) == 255
    if keep == 1.0:
        assert mask[:10].all() and not mask[14:].any()
    else:
        assert not mask.any()  # never free where the network did not look


def test_training_data_is_cropped_by_the_configs_keep():
    from fsjax.data.batches import prepare
    from fsjax.data.dataset import Dataset

    frames = frames_bright_above(12)
    labels = np.zeros(frames.shape[:3], np.uint8)
    labels[:, :12] = 1
    data = Dataset(frames, labels, ("a", "b"), "made up")
    for keep, free_rows in ((1.0, True), (DEFAULT_KEEP, False)):
        images, masks = prepare(data, SIZE, keep)
        assert masks.shape == (2, SIZE, SIZE)
        assert bool(masks[:, 0].all()) is free_rows and bool(images[:, 0].max() > 200) is free_rows


def test_the_cli_builds_saves_and_keeps_the_crop(tmp_path):
    import jax

    from fsjax import cli, model
    from helpers import write_checkpoint

    parser = cli.build_parser()
    built = lambda *flags: cli._train_model_config(  # noqa: E731
        parser.parse_args(["train", "--data", "x", "--size", "32", "--width", "0.25",
                           "--blocks-per-stage", "1", *flags]))
    assert built("--out", str(tmp_path / "a")).keep == DEFAULT_KEEP
    whole = built("--out", str(tmp_path / "b"), "--crop-keep", "1")
    assert whole.keep == 1.0
    run = write_checkpoint(tmp_path / "whole", whole, model.init_variables(whole, jax.random.PRNGKey(0)))
    assert built("--out", str(tmp_path / "c"), "--init", str(run)).keep == 1.0
    assert built("--out", str(tmp_path / "d"), "--init", str(run), "--crop-keep", "0.5").keep == 0.5
    for bad in ("0", "1.5", "x"):
        with pytest.raises(SystemExit) as error:
            parser.parse_args(["train", "--data", "x", "--out", "o", "--crop-keep", bad])
        assert error.value.code == 2
    with pytest.raises(FsjaxError, match="field 'keep'"):
        ModelConfig(keep=0.0)


def test_training_prepares_its_frames_with_the_configs_keep(tmp_path, monkeypatch):
    from fsjax import train
    from fsjax.config import TrainConfig
    from fsjax.data import batches

    seen = []

    class Stop(Exception):
        pass

    def recording(dataset, size, keep=DEFAULT_KEEP):
        seen.append((size, keep))
        raise Stop

    monkeypatch.setattr(batches, "prepare", recording)
    config = ModelConfig(size=SIZE, width=0.25, blocks_per_stage=1, keep=0.75)
    with pytest.raises(Stop):
        train.train_and_evaluate("synthetic:?n=2&width=64&height=48", tmp_path / "run", config,
                                 TrainConfig(epochs=1, batch_size=1, eval_every=0))
    assert seen == [(SIZE, 0.75)]
