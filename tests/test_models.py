"""Shipped models by name: the packed file gives back the run's network (bfloat16 weights,
float32 statistics), every loader accepts the name, and a user's folder of that name wins."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsjax import checkpoint, models
from fsjax.api import load_predictor
from fsjax.errors import FsjaxError
from helpers import SMALL, random_variables, write_checkpoint


@pytest.fixture
def shipped_folder(tmp_path, monkeypatch):
    folder = tmp_path / "weights"
    monkeypatch.setattr(models, "FOLDER", folder)
    return folder


def test_a_packed_run_loads_by_name_with_bfloat16_weights_and_exact_statistics(
        tmp_path, shipped_folder, monkeypatch):
    variables = random_variables(SMALL, seed=3, stats_noise=0.1)
    run = write_checkpoint(tmp_path / "run", SMALL, variables)
    path = models.write(run, "tiny", {"data": "random weights"})
    assert path.parent == shipped_folder and models.names() == ("tiny",)
    monkeypatch.chdir(tmp_path)

    config, loaded, meta = checkpoint.load_for_inference("tiny")
    assert config == SMALL and checkpoint.saved_model_config("tiny") == SMALL
    assert meta["provenance"]["data"] == "random weights" and meta["weights"].startswith("shipped")
    flat, flat_loaded = models._flatten(variables), models._flatten(loaded)
    assert flat.keys() == flat_loaded.keys()
    for key, value in flat.items():
        if key.startswith("batch_stats"):
            np.testing.assert_array_equal(flat_loaded[key], value, err_msg=key)
        else:  # bfloat16 keeps 8 significant bits: relative error at most 2**-8
            np.testing.assert_allclose(flat_loaded[key], value, rtol=2.0 ** -8, atol=0, err_msg=key)
            assert flat_loaded[key].dtype == np.float32

    frames = np.random.default_rng(0).integers(0, 255, (2, 40, 48, 3), np.uint8)
    free = np.asarray(load_predictor("tiny")(frames))
    reference = np.asarray(load_predictor(run)(frames))
    assert free.shape == (2, 40, 48) and (free == reference).mean() > 0.95


def test_a_folder_of_the_same_name_wins_and_unknown_names_list_the_shipped_ones(
        tmp_path, shipped_folder, monkeypatch):
    run = write_checkpoint(tmp_path / "run", SMALL, random_variables(SMALL))
    models.write(run, "tiny", {})
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny").mkdir()
    with pytest.raises(FsjaxError, match="tiny: no checkpoint found"):
        checkpoint.load_for_inference("tiny")
    with pytest.raises(FsjaxError, match="shipped model's name: tiny"):
        checkpoint.load_for_inference("nothing-here")


def test_the_indoor_model_ships_compact_with_its_provenance_and_sees_rendered_floors():
    from fsjax.data.spec import load_dataset
    from fsjax.evaluate import confusion_matrix, metrics_from_confusion
    from fsjax.ros.params import TABLE

    assert "indoor" in models.names()
    path = models.FOLDER / "indoor.npz"
    assert path.stat().st_size <= 20e6
    config, variables, meta = checkpoint.load_for_inference("indoor")
    for field in ("data", "teacher", "licences", "command", "commit"):
        assert meta["provenance"][field], field
    assert next(p.default for p in TABLE if p.name == "checkpoint") == "indoor"
    # rooms rendered with other seeds than any training frame; the exact masks score it
    rooms = load_dataset("synthetic:?seed=7&n=4&width=320&height=240", "test")
    free = np.asarray(load_predictor("indoor")(rooms.frames))
    metrics = metrics_from_confusion(confusion_matrix(free, rooms.labels))
    assert metrics["iou_free"] >= 0.8 and metrics["false_free"] <= 0.08, metrics


def test_a_shipped_models_onnx_exports_go_to_the_cache_not_the_package(
        tmp_path, shipped_folder, monkeypatch):
    from fsjax import runtime

    run = write_checkpoint(tmp_path / "run", SMALL, random_variables(SMALL))
    models.write(run, "tiny", {})
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FSJAX_CACHE", str(tmp_path / "cache"))
    path = runtime.cache_path(Path("tiny"), 1, 32, "int8")
    assert path.parent.parent == tmp_path / "cache" / "shipped"
    assert path.parent.name.startswith("tiny-") and path.name.endswith("-int8.onnx")
    assert runtime.cache_path(run, 1, 32, "int8").parent == run / "export"


@pytest.mark.parametrize("args, message", [
    (["no-such-run", "tiny"], "no-such-run"),
    (["RUN", "tiny", "--describe", "{not json"], "--describe: not JSON"),
    (["RUN", "tiny", "--describe", "[1, 2]"], "--describe: a JSON object is expected"),
])
def test_the_packing_command_names_the_mistake_in_one_line_and_exits_2(
        tmp_path, shipped_folder, capsys, args, message):
    run = write_checkpoint(tmp_path / "run", SMALL, random_variables(SMALL))
    args = [str(run) if a == "RUN" else str(tmp_path / a) if a == "no-such-run" else a for a in args]
    with pytest.raises(SystemExit) as exited:
        models.main(args)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not shipped_folder.exists() or models.names() == ()
