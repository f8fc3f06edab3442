"""The benchmark suite runs and reports every figure (tiny sizes; times are never asserted),
and the PyTorch peer computes the same function as fsjax."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import require_module
from helpers import drawn_variables, float64_network
from fsjax import bench, cli, model
from fsjax.config import ModelConfig


def _numpy_peer(config, variables, batch):
    x = np.ones((batch, config.size, config.size, 8), np.float32)
    return lambda: x @ np.ones((8, 8), np.float32)


def _broken_peer(config, variables, batch):
    raise bench.PeerUnavailable("compiler missing")


def test_time_fn_counts_runs_and_separates_the_first_call():
    calls = []
    timing = bench.time_fn(lambda: calls.append(1) or jax.numpy.ones(3), repeats=3, warmup=2)
    assert len(calls) == 1 + 1 + 3
    assert timing.runs == 3 and timing.compile_s > 0 and 0 < timing.min_s <= timing.median_s
    with pytest.raises(ValueError):
        bench.time_fn(lambda: None, repeats=0)


def test_time_fns_interleaves_the_functions_round_by_round():
    calls = []
    fns = {name: (lambda name=name: calls.append(name) or jax.numpy.ones(2)) for name in "abc"}
    timings = bench.time_fns(fns, repeats=3)
    assert set(timings) == set("abc") and all(t.runs == 3 for t in timings.values())
    first, rounds = calls[:3], calls[3::2]  # rounds: an untimed call before each timed one
    assert first == list("abc") and calls[3::2] == calls[4::2]
    assert [sorted(rounds[i:i + 3]) for i in range(0, 9, 3)] == [list("abc")] * 3
    assert rounds[:3] != rounds[3:6]  # the order rotates, so no function always runs first


def test_suite_reports_every_figure_with_peer_ratios():
    peers = [bench.Peer("numpy", "inference", "float32", _numpy_peer),
             bench.Peer("broken", "inference", "float32", _broken_peer),
             bench.Peer("numpy", "train", "float32", _numpy_peer)]
    seen = []
    from helpers import SMALL  # the suite's machinery, not the network, is under test

    result = bench.run_suite(sizes=(32,), batches=(1,), dtypes=("float32",), repeats=2, train_size=None,
                             peers=peers, on_result=seen.append, config=SMALL)
    assert set(result) == {"machine", "settings", "results", "targets"}
    assert result["machine"]["cores"] >= 1 and result["machine"]["versions"]["jax"] == jax.__version__
    rows = {(r["task"], r["impl"]): r for r in result["results"]}
    assert seen == result["results"]
    assert set(rows) == {("inference", "fsjax"), ("inference", "numpy"), ("inference", "broken"),
                         ("pipeline", "fsjax"), ("border+projection", "fsjax")}
    for key in (("inference", "fsjax"), ("pipeline", "fsjax")):
        row = rows[key]
        assert row["median_ms"] > 0 and row["compile_s"] > 0 and row["runs"] == 2 and row["per_s"] > 0
    ours, peer = rows[("inference", "fsjax")], rows[("inference", "numpy")]
    assert peer["ratio"] == pytest.approx(ours["median_ms"] / peer["median_ms"])
    assert "compiler missing" in rows[("inference", "broken")]["skipped"]
    assert rows[("border+projection", "fsjax")]["per_frame_ms"] > 0
    assert all(isinstance(bench.format_row(r), str) for r in result["results"])
    json.dumps(result)  # the CLI prints it as JSON


def test_targets_are_checked_against_the_allowed_ratios():
    rows = [{"task": "inference", "impl": "fsjax", "size": 224, "batch": 1, "dtype": "float32", "median_ms": 30.0},
            {"task": "inference", "impl": "torch-eager", "size": 224, "batch": 1, "dtype": "float32", "median_ms": 40.0},
            {"task": "inference", "impl": "onnxruntime", "size": 224, "batch": 1, "dtype": "float32", "median_ms": 25.0}]
    bench.add_ratios(rows)
    checks = {c["peer"]: c for c in bench.check_targets(rows)}
    assert checks["torch-eager"]["ratio"] == pytest.approx(0.75) and checks["torch-eager"]["met"]
    assert checks["onnxruntime"]["ratio"] == pytest.approx(1.2) and not checks["onnxruntime"]["met"]


def test_cli_bench_json(tmp_path, capsys):
    from helpers import SMALL, random_variables, write_checkpoint

    folder = write_checkpoint(tmp_path / "run", SMALL, random_variables(SMALL))  # the CLI, not the network
    code = cli.main(["bench", "--checkpoint", str(folder), "--size", "32", "--batch-size", "2", "--dtype",
                     "bfloat16", "--repeats", "2", "--no-train", "--no-pipeline", "--no-peers", "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    (row,) = result["results"]
    assert (row["task"], row["size"], row["batch"], row["dtype"]) == ("inference", 32, 2, "bfloat16")


@pytest.fixture(scope="module")
def torch_peer():
    torch = require_module("torch", extra="bench")
    torch.set_num_threads(1)  # tiny tensors: threads only contend with other work
    from fsjax.peers import torch_freespace
    return torch_freespace


def test_torch_transcription_refuses_a_smaller_network(torch_peer):
    from fsjax.errors import FsjaxError

    with pytest.raises(FsjaxError, match="full-size network only"):
        torch_peer.FreespaceNetTorch(ModelConfig(size=32, blocks_per_stage=1))
    with pytest.raises(FsjaxError, match="paper's decoder only, not decoder 'separable'"):
        torch_peer.FreespaceNetTorch(ModelConfig(size=32, decoder="separable"))


def test_torch_transcription_has_the_same_parameters(torch_peer):
    net = torch_peer.FreespaceNetTorch(ModelConfig(size=224))
    assert torch_peer.count_params(net) == 8_258_116
    assert torch_peer.count_params(net) == model.count_params(model.abstract_variables(ModelConfig())["params"])


CONFIGS = [(True, True), (False, True), (True, False), (False, False)]


@pytest.mark.parametrize("aux,pyramid", CONFIGS)
def test_torch_transcription_computes_the_same_function(torch_peer, aux, pyramid):
    import torch

    config = ModelConfig(size=32, aux=aux, pyramid=pyramid)
    variables = drawn_variables(config, seed=1)  # every weight and statistic its own value
    image, aux_input = bench.random_inputs(config, 2)
    expected = np.asarray(jax.jit(model.FreespaceNet(config).apply)(variables, image, aux_input))
    net = torch_peer.from_fsjax(config, variables)
    with torch.no_grad():
        got = net(torch_peer.to_nchw(image), torch_peer.to_nchw(aux_input) if aux else None)
    got = got.numpy().transpose(0, 2, 3, 1)
    assert np.abs(expected).max() > 0.1
    np.testing.assert_allclose(got, expected, atol=1e-4 * np.abs(expected).max(), rtol=1e-4)


@pytest.mark.parametrize("aux,pyramid", CONFIGS)
def test_torch_train_step_equals_fsjax_train_step(torch_peer, aux, pyramid):
    """The peer behind the README's training ratio: same weights, same batch -> the same loss as
    fsjax's jitted train step (batch norm in train mode, the bce loss), and the same gradient.

    The gradient is compared in float64 (both frameworks; on fsjax's side the fast forms that
    its train step runs, which test_model scores against XLA's own convolutions in float64,
    and which run a float64 program in 1 CPU-s where XLA's own transposed convolution, compiled
    as the test session compiles, takes 9): in float32 this network's gradient
    at initialisation is ill-conditioned (conftest.float64_network), so two correct float32
    implementations differ by up to ~1 % in its norm; each float32 norm must still be within
    2 % of the float64 one."""
    import torch

    from fsjax import train
    from fsjax.config import TrainConfig

    config = ModelConfig(size=32, aux=aux, pyramid=pyramid)
    train_config = TrainConfig(batch_size=2, augment=False, learning_rate=6e-4)
    variables = drawn_variables(config, seed=3)
    rng = np.random.default_rng(4)
    images = rng.integers(0, 256, (2, 32, 32, 3)).astype(np.uint8)
    labels = (rng.random((2, 32, 32)) < 0.5).astype(np.uint8)
    state = train.create_train_state(config, train_config, jax.device_put(variables))
    _, metrics = train.make_train_step(config, train_config)(state, images, labels)
    image, aux_input = jax.jit(train.model_inputs, static_argnums=1)(images.astype(np.float32), config)

    def torch_step(dtype):
        net = torch_peer.load_fsjax(torch_peer.FreespaceNetTorch(config), variables).train().to(dtype)
        inputs = [torch_peer.to_nchw(x).to(dtype) if x is not None else None
                  for x in (image, aux_input if aux else None)]
        loss, norm = torch_peer.train_step(net, torch.optim.Adam(net.parameters(), lr=6e-4), *inputs,
                                           torch.from_numpy(labels.astype(np.int64)))
        return float(loss), float(norm)

    with float64_network():  # one jitted program: no eager float64 op compiles on its own
        as64 = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), tree)

        def norm_of_grad64(params, stats, image, aux_input):
            def loss64(params):
                logits, _ = model.FreespaceNet(config, kernels="fast").apply(
                    {"params": params, "batch_stats": stats}, image, aux_input, train=True,
                    mutable=["batch_stats"])
                return train.segmentation_loss(logits, jnp.asarray(labels), train_config.loss)
            return train._global_norm(jax.grad(loss64)(params))

        norm64 = float(jax.jit(norm_of_grad64)(as64(variables["params"]), as64(variables["batch_stats"]),
                                               as64(image), as64(aux_input) if aux else None))

    loss32, norm32 = torch_step(torch.float32)
    _, torch_norm64 = torch_step(torch.float64)
    assert float(metrics["grad_norm"]) > 1e-3
    np.testing.assert_allclose(loss32, float(metrics["loss"]), rtol=1e-5)
    np.testing.assert_allclose(torch_norm64, norm64, rtol=1e-6)
    for norm in (norm32, float(metrics["grad_norm"])):
        np.testing.assert_allclose(norm, norm64, rtol=0.02)


def test_deeplab_tflite_peer_runs_one_frame_at_its_own_size(assets_dir):
    require_module("ai_edge_litert")
    from fsjax.errors import FsjaxError
    from fsjax.peers import PEER_NAMES, deeplab_tflite

    (peer,) = deeplab_tflite.peers(2, peer_model=assets_dir / deeplab_tflite.MODEL_NAME)
    assert peer.name in PEER_NAMES and peer.network
    classes = peer.make(ModelConfig(size=512), None, 1)()
    assert classes.shape == (1, 512, 512) and classes.dtype == np.int32
    assert 0 <= classes.min() and classes.max() < 32  # ADE20K's 32 classes
    with pytest.raises(bench.PeerUnavailable, match="size 512, batch 1 only"):
        peer.make(ModelConfig(size=224), None, 1)
    with pytest.raises(FsjaxError, match="--peer-model"):
        deeplab_tflite.peers(2, peer_model=assets_dir / "absent.tflite")


def test_another_networks_peer_gets_no_ratio_and_no_target():
    rows = [{"task": "inference", "impl": "fsjax", "size": 512, "batch": 1, "dtype": "int8", "median_ms": 30.0,
             "runtime": "jax"},
            {"task": "inference", "impl": "fsjax-onnxruntime", "size": 512, "batch": 1, "dtype": "int8",
             "median_ms": 20.0, "runtime": "onnxruntime"},
            {"task": "inference", "impl": "deeplabv3-tflite", "size": 512, "batch": 1, "dtype": "int8",
             "median_ms": 10.0, "per_s": 100.0, "compile_s": 1.0, "network": "DeepLab"}]
    bench.add_ratios(rows)
    assert "ratio" not in rows[2] and "another network: DeepLab" in bench.format_row(rows[2])
    assert not [c for c in bench.check_targets(rows) if "deeplab" in c["peer"]]


def test_cli_bench_times_a_checkpoints_own_network_and_says_which_case(tmp_path, capsys, monkeypatch):
    from helpers import SMALL, random_variables, write_checkpoint

    variables = random_variables(SMALL, seed=4)
    folder = write_checkpoint(tmp_path / "run", SMALL, variables)
    seen = []
    runner = bench.inference_runner
    monkeypatch.setattr(bench, "inference_runner",
                        lambda config, weights, batch: seen.append((config, weights)) or runner(config, weights, batch))
    assert cli.main(["bench", "--checkpoint", str(folder), "--size", "32", "--batch-size", "1", "--dtype",
                     "float32", "--repeats", "2", "--no-train", "--no-pipeline", "--no-peers", "--no-runtimes",
                     "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["settings"]["model"]["width"] == SMALL.width and result["settings"]["weights"] == "given"
    ((config, weights),) = seen
    assert config == SMALL
    np.testing.assert_array_equal(np.asarray(weights["params"]["classifier"]["kernel"]),
                                  variables["params"]["classifier"]["kernel"])
    assert "inference 32 b1 float32" in captured.err and "fsjax bench [" in captured.err


def test_bench_int8_models_say_what_they_do(tmp_path):
    require_module("jax2onnx", extra="bench")
    require_module("onnxruntime", extra="bench")
    from helpers import SMALL

    heard = []
    variables = model.init_variables(SMALL, jax.random.PRNGKey(0))
    paths, skipped = bench.runtime_models(SMALL, variables, [("onnxruntime", "int8")], str(tmp_path),
                                          progress=heard.append)
    assert not skipped and paths[("onnxruntime", "int8")].exists()
    assert heard == ["size 32: exporting ONNX", "size 32: int8 quantization, calibrated on 1 random frame(s)",
                     "int8 calibration: frame 1/1 at 32x32"]
