"""The network on ONNX Runtime and OpenVINO gives JAX's freespace maps on real CamVid frames;
int8 calibrates from a dataset spec; the runtime flags work on infer / eval / export."""

import importlib
import os
import sys

import numpy as np
import pytest

from fsjax import checkpoint, evaluate, export, model, runtime
from fsjax.cli import main
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError
from helpers import load_experiment, random_variables, write_checkpoint

MODEL = ModelConfig(size=64)
FRAMES = 6


def require_module(name: str):
    """Import ``name``; skip without it, or fail under FSJAX_REQUIRE_ASSETS=1 (as CI sets)."""
    try:
        return importlib.import_module(name)
    except ImportError as error:
        message = f"needs the {name} package ({error}); install it with {runtime.INSTALL}"
        if os.environ.get("FSJAX_REQUIRE_ASSETS") == "1":
            pytest.fail(message + " and FSJAX_REQUIRE_ASSETS=1 is set")
        pytest.skip(message)


@pytest.fixture(scope="module")
def camvid_subset(tmp_path_factory):
    """A CamVid-layout folder linking the first frames (and annotations) of train and val."""
    from conftest import require_shared

    source = require_shared("data", "camvid")
    root = tmp_path_factory.mktemp("camvid")
    for split in ("train", "val"):
        for folder in (split, split + "annot"):
            (root / folder).mkdir()
            for path in sorted((source / folder).iterdir())[:FRAMES]:
                (root / folder / path.name).symlink_to(path)
    return root


@pytest.fixture(scope="module")
def val(camvid_subset):
    from fsjax.data.spec import load_dataset

    return load_dataset(f"camvid:{camvid_subset}", "val")


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory):
    """A `fsjax train --out` folder with random weights (away from init) at size 64, step 7."""
    variables = random_variables(MODEL, noise=0.05, stats_noise=0.2)
    return write_checkpoint(tmp_path_factory.mktemp("run"), MODEL, variables, step=7)


def _maps(predictor, variables, frames):
    predict = evaluate.make_predict_fn(model.FreespaceNet(MODEL), predictor.apply)
    return np.asarray(predict(variables, frames))


@pytest.mark.parametrize("name, precision, minimum", [
    ("onnxruntime", "float32", 0.995), ("openvino", "float32", 0.995),
    ("openvino", "bfloat16", 0.95), ("openvino", "int8", 0.9), ("onnxruntime", "int8", 0.9)])
def test_runtime_freespace_maps_equal_jax_on_camvid(name, precision, minimum, checkpoint_dir,
                                                    camvid_subset, val):
    require_module(name)
    require_module("jax2onnx")
    config, variables, meta = checkpoint.load_for_inference(checkpoint_dir)
    reference = _maps(runtime.jax_predictor(config), variables, val.frames)
    predictor = runtime.build_predictor(name, precision, config, variables, checkpoint_dir,
                                        meta["step"], calibration=f"camvid:{camvid_subset}")
    got = _maps(predictor, variables, val.frames)
    agreement = float((got == reference).mean())
    free = float(reference.mean())
    print(f"\n{name} {precision}: freespace map agrees with jax float32 on {100 * agreement:.3f} % "
          f"of pixels ({len(val.frames)} CamVid val frames, {100 * free:.1f} % free)")
    assert 0.05 < free < 0.95  # the maps are not trivially constant
    assert agreement >= minimum


def test_each_calibration_method_makes_its_own_int8_graph(checkpoint_dir, camvid_subset, val):
    require_module("jax2onnx")
    require_module("onnxruntime")
    import onnx
    from onnx import numpy_helper

    config, variables, meta = checkpoint.load_for_inference(checkpoint_dir)
    float_path = runtime.cached_export(checkpoint_dir, config, variables, meta["step"], "float32")
    frames = export.calibration_frames(f"camvid:{camvid_subset}", 4)
    reference = _maps(runtime.jax_predictor(config), variables, val.frames)
    scales = {}
    for method in export.CALIBRATION_METHODS:
        heard = []
        graph = export.quantize_onnx(float_path.read_bytes(), config, frames, method, progress=heard.append)
        assert heard == [f"int8 calibration: frame {i}/{len(frames)} at 64x64" for i in range(1, len(frames) + 1)]
        got = _maps(runtime.onnx_predictor(graph, config, "onnxruntime", "int8"), variables, val.frames)
        agreement = float((got == reference).mean())
        print(f"\nint8 {method}: agrees with jax float32 on {100 * agreement:.3f} % of pixels")
        assert agreement >= 0.9
        proto = onnx.load_from_string(graph)
        scales[method] = np.concatenate([numpy_helper.to_array(t).ravel() for t in proto.graph.initializer
                                         if t.name.endswith("_scale")])
    # the methods choose different activation ranges (the method reaches the quantizer)
    assert not np.array_equal(scales["minmax"], scales["percentile"])
    with pytest.raises(FsjaxError, match="calibration method"):
        export.quantize_onnx(float_path.read_bytes(), config, frames, "entropy")


def test_export_is_cached_by_step_size_and_precision(checkpoint_dir):
    require_module("jax2onnx")
    require_module("onnxruntime")
    config, variables, meta = checkpoint.load_for_inference(checkpoint_dir)
    path = runtime.cached_export(checkpoint_dir, config, variables, meta["step"], "bfloat16")
    assert path == checkpoint_dir / "export" / "freespacenet-step7-64-float32.onnx"
    stamp = path.stat().st_mtime_ns
    assert runtime.cached_export(checkpoint_dir, config, variables, 7, "float32") == path
    assert path.stat().st_mtime_ns == stamp  # reused, not exported again
    assert runtime.cache_path(checkpoint_dir, 8, 64, "int8").name == "freespacenet-step8-64-int8.onnx"


def test_the_cached_export_has_transposes_only_at_the_graph_ends(checkpoint_dir):
    require_module("jax2onnx")
    require_module("onnxruntime")
    import onnx

    config, variables, _ = checkpoint.load_for_inference(checkpoint_dir)
    path = runtime.cached_export(checkpoint_dir, config, variables, 7, "float32")
    ops = [node.op_type for node in onnx.load(str(path)).graph.node]
    # jax2onnx wraps each of the 57 convolutions in a Transpose pair; laid out, only the
    # image and aux inputs and the logits output are transposed
    assert ops.count("Conv") + ops.count("ConvTranspose") == 57 and ops.count("Transpose") == 3


def test_infer_on_openvino_bfloat16_writes_what_jax_writes(tmp_path, checkpoint_dir, camvid_subset,
                                                           capsys):
    require_module("openvino")
    require_module("jax2onnx")
    outputs = {}
    for name, precision in (("jax", "float32"), ("openvino", "bfloat16")):
        out = tmp_path / name
        code = main(["infer", "--checkpoint", str(checkpoint_dir), "--input",
                     str(camvid_subset / "val"), "--out", str(out), "--pcd", "--bag",
                     "--batch-size", "2", "--runtime", name, "--precision", precision])
        assert code == 0
        assert f"network on {name}-{precision}" in capsys.readouterr().out
        outputs[name] = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert outputs["openvino"] == outputs["jax"] and len(outputs["jax"]) >= 2 * FRAMES


def test_eval_and_int8_export_from_the_command_line(tmp_path, checkpoint_dir, camvid_subset, capsys):
    require_module("onnxruntime")
    require_module("jax2onnx")
    import json

    results = {}
    for name in ("jax", "onnxruntime"):
        assert main(["eval", "--checkpoint", str(checkpoint_dir), "--data", f"camvid:{camvid_subset}",
                     "--runtime", name, "--json"]) == 0
        results[name] = json.loads(capsys.readouterr().out)
    assert results["onnxruntime"]["runtime"] == "onnxruntime"
    assert abs(results["onnxruntime"]["miou"] - results["jax"]["miou"]) < 0.005
    out = tmp_path / "int8.onnx"
    assert main(["export", "--checkpoint", str(checkpoint_dir), "--format", "onnx", "--out", str(out),
                 "--precision", "int8", "--calibration", f"camvid:{camvid_subset}"]) == 0
    summary = json.loads(capsys.readouterr().out)
    import onnx

    ops = {node.op_type for node in onnx.load(str(out)).graph.node}
    assert summary["precision"] == "int8" and {"QuantizeLinear", "DequantizeLinear"} <= ops


@pytest.mark.parametrize("argv, message", [
    (["--runtime", "jax", "--precision", "int8"], "runs on runtime openvino or onnxruntime"),
    (["--runtime", "onnxruntime", "--precision", "bfloat16"], "no bfloat16"),
    (["--runtime", "openvino", "--precision", "int8"], "give field 'calibration'"),
])
def test_runtime_mistakes_exit_2_with_one_line(argv, message, tmp_path, checkpoint_dir, camvid_subset,
                                               capsys):
    if "openvino" in argv:
        require_module("openvino")
    code = main(["eval", "--checkpoint", str(checkpoint_dir), "--data", f"camvid:{camvid_subset}",
                 "--export-cache", str(tmp_path), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and message in err[-1]


def test_a_missing_runtime_package_exits_2_with_the_install_line(monkeypatch, checkpoint_dir,
                                                                 camvid_subset, capsys):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino now raises ImportError
    with pytest.raises(FsjaxError, match=r"pip install -e '\.\[deploy\]'"):
        runtime.check_choice("openvino", "float32")
    code = main(["eval", "--checkpoint", str(checkpoint_dir), "--data", f"camvid:{camvid_subset}",
                 "--runtime", "openvino"])
    assert code == 2 and "pip install -e '.[deploy]'" in capsys.readouterr().err


def test_int8_calibration_script_scores_each_method(checkpoint_dir, camvid_subset, tmp_path, capsys):
    require_module("jax2onnx")
    require_module("onnxruntime")
    script = load_experiment("int8_calibration")
    assert script.main(["--checkpoint", str(checkpoint_dir), "--data", f"camvid:{camvid_subset}",
                        "--export-cache", str(tmp_path), "--frames", "2", "--runtime-threads", "1"]) == 0
    rows = [line.split("|") for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert [r[1].strip() + " " + r[2].strip() for r in rows[1:]] == [
        "float32 —", "int8 minmax", "int8 percentile"]
    assert all(0.0 <= float(r[4]) <= 1.0 for r in rows[1:])
    assert float(rows[1][5]) == 0.0  # the float32 row is the reference
    assert sorted(p.name for p in tmp_path.glob("*int8*")) == [
        "freespacenet-step7-64-float32-int8-minmax-2.onnx",
        "freespacenet-step7-64-float32-int8-percentile-2.onnx"]
    assert script.main(["--checkpoint", str(tmp_path / "none"), "--data", "camvid:/none",
                        "--export-cache", str(tmp_path)]) == 2


def test_bfloat16_on_a_cpu_without_bfloat16_arithmetic_says_what_it_becomes(monkeypatch):
    """bfloat16 on a CPU without AVX512-BF16 / AMX: one line saying JAX emulates it (slower than
    float32) or OpenVINO runs it as float32; nothing where the CPU has it, the flags cannot be
    read, or float32 was asked for."""
    config = ModelConfig(size=32)
    for flags, precision, expected in (({"avx2", "fma"}, "bfloat16", 1), ({"avx2", "amx_bf16"}, "bfloat16", 0),
                                       ({"avx512_bf16"}, "bfloat16", 0), (None, "bfloat16", 0),
                                       ({"avx2"}, "float32", 0)):
        monkeypatch.setattr(runtime, "cpu_flags", lambda _flags=flags: _flags)
        lines = []
        runtime.build_predictor("jax", precision, config, log=lines.append)
        assert len(lines) == expected, (flags, precision, lines)
    monkeypatch.setattr(runtime, "cpu_flags", lambda: {"avx2"})
    assert "emulated" in runtime.bfloat16_warning("jax", "bfloat16")
    assert "run as float32" in runtime.bfloat16_warning("openvino", "bfloat16")


def test_runtime_options_hold_the_flags_fields_and_errors_name_fields():
    import argparse

    parser = argparse.ArgumentParser()
    runtime.add_runtime_arguments(parser)
    options = runtime.RuntimeOptions.from_fields(parser.parse_args(["--runtime-threads", "2"]))
    assert options == runtime.RuntimeOptions(runtime_threads=2)
    with pytest.raises(FsjaxError, match="^runtime options: field 'precision' int8 runs on"):
        runtime.predictor_for(runtime.RuntimeOptions(precision="int8"), ModelConfig(size=32), None)
    with pytest.raises(FsjaxError, match="^runtime options: field 'runtime' must be one of"):
        runtime.predictor_for(runtime.RuntimeOptions(runtime="tvm"), ModelConfig(size=32), None)
