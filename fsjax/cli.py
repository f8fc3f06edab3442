"""The ``fsjax`` command: info, train, eval, infer, bench, export, eval-nav, ros2, demo.

Mistakes a user can make (bad file, bad flag value) print one line naming the file or field
and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from fsjax import collector
from fsjax.argtypes import (add_old_spelling, integer_at_least, model_size, non_negative_int,
                            positive_float, positive_int, row_share)
from fsjax.config import DECODERS, DTYPES, FEATURE_UPSAMPLES
from fsjax.errors import FsjaxError
from fsjax.runtime import add_runtime_arguments

CHECKPOINT_HELP = "a `fsjax train --out` folder, or a shipped model's name: indoor (fsjax.models)"


def _model_config_from_args(args, size: int, recipe: str | None = None):
    """The ModelConfig of the model flags; ``recipe`` (train) sets the decoder flags not given."""
    from fsjax import recipes
    from fsjax.config import ModelConfig
    fields = recipes.model_fields(recipe, decoder=args.decoder, feature_upsample=args.feature_upsample)
    if args.crop_keep is not None:
        fields["keep"] = args.crop_keep
    return ModelConfig(size=size, aux=not args.no_aux and fields.get("decoder") != "deeplab",
                       pyramid=not args.no_pyramid, dtype=args.dtype,
                       relu6_as_relu=args.relu6_as_relu, width=args.width,
                       blocks_per_stage=args.blocks_per_stage, **fields)


def _train_model_config(args):
    """``fsjax train``'s network: the model flags; the decoder flags not given come from the run
    it continues (``--resume``: the output folder; ``--init``: that checkpoint), else from the
    recipe."""
    from fsjax import checkpoint, recipes

    config = _model_config_from_args(args, args.size, args.recipe)
    source = args.out if args.resume else args.init
    saved = checkpoint.saved_model_config(Path(source)) if source else None
    if saved is None:
        return config
    fields = {field: getattr(saved, field) for field in recipes.MODEL_FIELDS
              if getattr(args, field) is None}
    if args.crop_keep is None:
        fields["keep"] = saved.keep
    if fields.get("decoder", config.decoder) == "deeplab":
        fields["aux"] = False  # the DeepLabV3+ network has no aux input
    return dataclasses.replace(config, **fields)


def cmd_info(args) -> int:
    """Print the model configuration, parameter count and FLOPs per frame for each size."""
    from fsjax import info

    configs = [_model_config_from_args(args, size) for size in args.size]
    report = info.report(configs, layers=args.layers or args.time,
                         repeats=args.repeats if args.time else None)
    print(json.dumps(report, indent=2) if args.json else "\n".join(info.format_report(report)))
    return 0


def _check_writable(out: Path) -> None:
    """Fail before any work when the output folder cannot be created or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".fsjax-write-test"
        probe.write_bytes(b"0" * 4096)
        probe.unlink()
    except OSError as error:
        raise FsjaxError(f"{out}: output folder is not writable ({error.strerror or error})") from None


def cmd_train(args) -> int:
    """Train FreespaceNet on a dataset spec, with validation, logs and checkpoints."""
    from fsjax import distributed, runlock

    # Before anything touches a device: a multi-process run (flags, JAX_* env, SLURM) joins up.
    distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                           force=args.distributed)
    import jax

    out = Path(args.out)
    if jax.process_index() != 0:  # process 0 owns the (shared) output folder and its lock
        return _train(args)
    _check_writable(out)
    with runlock.hold(out):  # one run per folder; the kernel drops the lock even on kill -9
        return _train(args)


def _train(args) -> int:
    """cmd_train's work, run while this process holds the output folder's lock."""
    import jax

    from fsjax import train
    from fsjax.config import TrainConfig

    out = Path(args.out)
    if jax.process_index() == 0:
        _check_writable(out)
    train_config = TrainConfig(epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                               batch_size=args.batch_size, learning_rate=args.lr,
                               seed=args.seed, augment=not args.no_augment,
                               checkpoint_every=args.checkpoint_every, keep=args.keep,
                               eval_every=args.eval_every)
    from fsjax import recipes
    train_config, augment_config = recipes.configs_from_args(args, train_config)
    started = time.perf_counter()
    result = train.train_and_evaluate(
        args.data, out, _train_model_config(args), train_config,
        augment_config=augment_config,
        val_data=args.val_data, val_split=args.val_split, pretrained=args.pretrained,
        init=args.init, resume=args.resume, fsdp=args.fsdp, stop_at_step=args.stop_at_step,
        log_every=args.log_every)
    if jax.process_index() == 0:
        print(json.dumps({"out": str(out), "steps": int(result.state.step),
                          "best_val_miou": result.best_miou,
                          "wall_s": round(time.perf_counter() - started, 1)}))
    return 0


def cmd_eval(args) -> int:
    """Evaluate a checkpoint on a dataset split at the labels' native resolution."""
    from fsjax import evaluate, runtime

    metrics = evaluate.evaluate_checkpoint(args.checkpoint, args.data, args.split,
                                           runtime.RuntimeOptions.from_fields(args),
                                           batch_size=args.batch_size, tta=args.tta,
                                           ema=not args.trained_weights, progress=not args.json)
    if args.json:
        print(json.dumps(metrics))
    else:
        for key, value in metrics.items():
            print(f"{key:>17}  {value:.4f}" if isinstance(value, float) else f"{key:>17}  {value}")
    return 0


def _note(message: str) -> None:
    print(f"fsjax: {message}", file=sys.stderr)


def cmd_infer(args) -> int:
    """Run a checkpoint on images, a folder, a video or a camera; write overlays, a bird's-eye
    plot, PCD files and/or a rosbag2; print frames per second of the jitted pipeline."""
    import dataclasses

    from fsjax import infer

    options = infer.InferOptions(**{f.name: getattr(args, f.name)
                                    for f in dataclasses.fields(infer.InferOptions)})
    _check_writable(Path(args.out))
    print(infer.run(options)["line"])
    return 0


def cmd_bench(args) -> int:
    """Time inference, training, border + projection and the pipeline; peers in the same run."""
    import os

    from fsjax import bench
    from fsjax.peers import load_peers

    threads = os.cpu_count() or 1
    config = variables = None
    if args.checkpoint:
        from fsjax import export
        config, variables = export.load_variables(Path(args.checkpoint))
    peers, notes = (([], ["peers: off (--no-peers)"]) if args.no_peers
                    else load_peers(threads, args.peers, peer_model=args.peer_model))
    if config is not None:
        notes.append(f"model: {args.checkpoint} (its architecture and weights, at each --size): "
                     + ", ".join(f"{k} {v}" for k, v in vars(config).items() if k != "size"))
    out = sys.stderr if args.json else sys.stdout
    print("\n".join(bench.header_lines(threads, args.repeats) + notes), file=out)
    started = time.perf_counter()
    result = bench.run_suite(sizes=args.size, batches=args.batch_size, dtypes=args.dtype,
                             repeats=args.repeats,
                             train_size=None if args.no_train else args.train_size,
                             train_batch=args.train_batch_size, pipeline=not args.no_pipeline, peers=peers,
                             max_pixels=args.max_pixels, runtimes=() if args.no_runtimes else bench.DEPLOY,
                             config=config, variables=variables,
                             on_result=lambda row: print(bench.format_row(row), file=out, flush=True),
                             on_progress=lambda line: print(
                                 f"fsjax bench [{time.perf_counter() - started:6.0f} s] {line}",
                                 file=sys.stderr, flush=True))
    result["notes"] = notes
    print("\n".join(bench.format_target(check) for check in result["targets"]), file=out)
    if args.json:
        print(json.dumps(result, indent=2))
    return 0


def cmd_export(args) -> int:
    """Export a checkpoint as a StableHLO (jax.export) or ONNX file for deployment."""
    import dataclasses

    from fsjax import export

    config, variables = export.load_variables(Path(args.checkpoint))
    if args.dtype:
        config = dataclasses.replace(config, dtype=args.dtype)
    summary = export.export(config, variables, args.format, Path(args.out), batch=args.batch_size,
                            relu6_as_relu=args.relu6_as_relu, precision=args.precision,
                            calibration=args.calibration)
    print(json.dumps(summary))
    return 0


def cmd_eval_nav(args) -> int:
    """Navigation accuracy of the border methods on synthetic scenes with exact boundaries."""
    from fsjax import navmetrics

    methods, points = args.methods, args.points
    sources = {"true": lambda frames: frames.free}
    if args.checkpoint:
        sources["model"] = navmetrics.model_mask_fn(args.checkpoint)
    batches = navmetrics.scene_batches(args.scenes, args.seed, args.width, args.height, args.batch_size)
    if not args.json:
        from tqdm import tqdm
        batches = tqdm(batches, total=-(-args.scenes // min(args.batch_size, args.scenes)),
                       desc="eval-nav", unit="batch", file=sys.stderr)
    rows = navmetrics.evaluate_border_methods(batches, methods, points, sources)
    if args.json:
        print(json.dumps({"scenes": args.scenes, "seed": args.seed, "width": args.width,
                          "height": args.height, "rows": rows}))
    else:
        print("\n".join(navmetrics.format_rows(rows)))
    return 0


def cmd_demo(args) -> int:
    """Synthetic scenes -> train -> held-out mIoU -> navigation outputs, then a summary."""
    from fsjax import demo

    _check_writable(Path(args.out))
    print("\n".join(demo.summary_lines(demo.run(args.out, args.quick, args.seed, args.pretrained))))
    return 0


def _add_model_flags(parser: argparse.ArgumentParser, multiple_sizes: bool = False) -> None:
    if multiple_sizes:
        parser.add_argument("--size", type=model_size, nargs="+", default=[224],
                            help="input size(s) in pixels, multiples of 16 (default 224)")
    else:
        parser.add_argument("--size", type=model_size, default=224, help="input size in pixels (default 224)")
    parser.add_argument("--no-aux", action="store_true", help="drop the Sobel/Laplacian input branch")
    parser.add_argument("--no-pyramid", action="store_true", help="drop the atrous pyramid")
    parser.add_argument("--dtype", choices=DTYPES, default="float32",
                        help="compute dtype (default float32)")
    parser.add_argument("--relu6-as-relu", action="store_true",
                        help="write ReLU6 as relu(x) - relu(x - 6) (the paper's TensorRT rewrite)")
    parser.add_argument("--width", type=positive_float, default=1.0,
                        help="MobileNetV2 width multiplier on every layer's channels (default 1.0, "
                             "the paper's; the pretrained files fit only 1.0)")
    parser.add_argument("--blocks-per-stage", type=non_negative_int, default=0,
                        help="at most this many blocks per MobileNetV2 stage and in the head "
                             "(default 0: all, the paper's network)")
    parser.add_argument("--decoder", choices=DECODERS,
                        help="the 3x3 decoder conv: paper (dense) or separable (3x3 depthwise + "
                             "1x1, about 1/9 of its multiply-adds); or deeplab, the whole "
                             "DeepLabV3+ MobileNetV2 network (no aux input; --pretrained with an "
                             "ADE20K DeepLab file loads all of it) (default: train, the "
                             "recipe's (robust: separable, paper: paper); else paper)")
    parser.add_argument("--feature-upsample", choices=FEATURE_UPSAMPLES,
                        help="features to stride 4: transposed (the paper's learned 8x8/4 "
                             "transposed conv) or bilinear (fixed) (default: train, the "
                             "recipe's (robust: bilinear, paper: transposed); else transposed)")
    parser.add_argument("--crop-keep", type=row_share, metavar="SHARE",
                        help="the share of each frame's rows the network sees, from the bottom: "
                             "2/3 (the paper's crop, the default) or up to 1 (the whole frame); "
                             "train: a run it continues keeps its own")


def _add_global_flags(parser: argparse.ArgumentParser, after_command: bool) -> None:
    """``--debug`` and ``--kernels``: before the command, and again after it (there, a flag not
    given leaves the value given before the command)."""
    unset = argparse.SUPPRESS if after_command else None
    parser.add_argument("--debug", action="store_true", default=unset or False,
                        help="show tracebacks for errors")
    parser.add_argument("--kernels", choices=("auto", "fast", "xla"), default=unset,
                        help="convolution kernels: fsjax's CPU-tuned forms (fast), XLA's own (xla), "
                             "or by backend (auto, the default; sets $FSJAX_KERNELS)")


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("fsjax")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        from fsjax import __version__
        return __version__


def _dataset_help(what: str) -> str:
    from fsjax.data import spec

    return f"{what}: {spec.usage()}".replace("%", "%%")


def build_parser() -> argparse.ArgumentParser:
    from fsjax import border, frames, recipes
    from fsjax.peers import PEER_NAMES

    parser = argparse.ArgumentParser(
        prog="fsjax", description="Real-time freespace segmentation (obstacles and drop-offs) in JAX.")
    parser.add_argument("--version", action="version", version=f"fsjax {_version()}")
    _add_global_flags(parser, after_command=False)
    after_command = argparse.ArgumentParser(add_help=False)
    _add_global_flags(after_command, after_command=True)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")


    def add_command(name: str, **kwargs) -> argparse.ArgumentParser:
        """A command's parser; it also takes the global flags after the command's name."""
        return subparsers.add_parser(name, parents=[after_command], **kwargs)

    info = add_command("info", help="model configuration, parameter count and FLOPs")
    _add_model_flags(info, multiple_sizes=True)
    info.add_argument("--layers", action="store_true",
                      help="also a table of every stage (backbone blocks, head, pyramid branches, "
                           "upsampling, aux, decoder, classifier) with its multiply-adds")
    info.add_argument("--time", action="store_true",
                      help="with --layers (implied): also each stage's time, jitted alone on the "
                           "previous stage's output (random weights, batch 1)")
    info.add_argument("--repeats", type=positive_int, default=20,
                      help="--time: timed rounds, median reported (default 20)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=cmd_info)

    tr = add_command("train", help="train on a dataset (checkpoints, logs, validation)")
    tr.add_argument("--data", required=True, help=_dataset_help("dataset spec"))
    tr.add_argument("--out", required=True, help="output folder: checkpoints, metrics.jsonl, tensorboard/")
    tr.add_argument("--val-data", help="validation dataset spec, as --data (default: --data)")
    tr.add_argument("--val-split", default="val", choices=("train", "val", "test"),
                    help="split of the validation spec (default val)")
    tr.add_argument("--epochs", type=positive_int, default=1000, help="epochs E of the poly schedule (paper 1000)")
    tr.add_argument("--samples-per-epoch", type=positive_int, default=200, help="frames per epoch (paper 200)")
    tr.add_argument("--batch-size", type=positive_int, default=16, help="batch size (paper 16)")
    tr.add_argument("--lr", type=float, default=6e-4, help="initial learning rate (paper 0.0006)")
    tr.add_argument("--pretrained", metavar="TFLITE",
                    help="MobileNetV2 .tflite to start from: an ImageNet classifier "
                         "(mobilenet_v2_1.0_224_quant.tflite: the backbone) or DeepLabV3+ ADE20K "
                         "(deeplabv3_mnv2_ade20k_int8.tflite: the backbone and head_block_0)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    tr.add_argument("--seed", type=non_negative_int, default=0, help="seed of init, batch order, augmentation")
    tr.add_argument("--no-augment", action="store_true", help="train without augmentation")
    tr.add_argument("--checkpoint-every", type=non_negative_int, default=0,
                    help="save every N steps (default 0: every epoch)")
    tr.add_argument("--keep", type=positive_int, default=3, help="recent checkpoints kept (default 3)")
    tr.add_argument("--eval-every", type=non_negative_int, default=1, help="validate every N epochs (0: never)")
    tr.add_argument("--init", metavar="CHECKPOINT",
                    help="start from this checkpoint's weights (fine-tune, e.g. synthetic -> real)")
    tr.add_argument("--log-every", type=positive_int, default=10,
                    help="fetch step metrics from the device (log, NaN check) every N steps")
    tr.add_argument("--stop-at-step", type=positive_int, help=argparse.SUPPRESS)
    tr.add_argument("--fsdp", action="store_true",
                    help="shard parameters and optimizer state over the devices (default: replicate)")
    tr.add_argument("--coordinator", metavar="HOST:PORT",
                    help="multi-process run: process 0's address (default: $JAX_COORDINATOR_ADDRESS, "
                         "or found by JAX under SLURM / Open MPI / Cloud TPU)")
    tr.add_argument("--num-processes", type=positive_int, metavar="N",
                    help="multi-process run: number of processes (default: $JAX_NUM_PROCESSES or the launcher's)")
    tr.add_argument("--process-id", type=non_negative_int, metavar="I",
                    help="multi-process run: this process's index (default: $JAX_PROCESS_ID or the launcher's)")
    tr.add_argument("--distributed", action="store_true",
                    help="start jax.distributed even without settings (TPU pods: JAX finds them itself)")
    _add_model_flags(tr)
    recipes.add_recipe_arguments(tr)
    tr.set_defaults(run=cmd_train)

    ev = add_command("eval", help="metrics of a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True, help=CHECKPOINT_HELP)
    ev.add_argument("--data", required=True, help=_dataset_help("dataset spec"))
    ev.add_argument("--split", default="val", choices=("train", "val", "test"), help="split (default val)")
    ev.add_argument("--batch-size", type=positive_int, default=8, help="frames per batch (default 8)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    recipes.add_inference_arguments(ev)
    add_runtime_arguments(ev)
    ev.set_defaults(run=cmd_eval)
    inf = add_command("infer", help="run a checkpoint on images, a video or a camera: "
                              "overlays, bird's-eye plot, PCD, rosbag2, fps")
    inf.add_argument("--checkpoint", required=True, help=CHECKPOINT_HELP)
    inf.add_argument("--input", required=True,
                     help=f"what to run on: {frames.describe_sources()}".replace("%", "%%"))
    inf.add_argument("--out", required=True,
                     help="output folder: overlays/ (or overlay.mp4), birdseye.png, pcd/, points_bag/, grid.*")
    inf.add_argument("--camera", metavar="CALIB.yaml",
                     help="ROS/OpenCV camera_info YAML, optionally with a 'mounting:' mapping "
                          "(default: CameraConfig.default_for the frame size)")
    inf.add_argument("--height-m", type=float, help="camera height above the ground, m (default 0.5)")
    inf.add_argument("--pitch-deg", type=float, help="camera tilt, positive down, deg (default 20)")
    inf.add_argument("--roll-deg", type=float, help="camera roll, deg (default 0)")
    inf.add_argument("--yaw-deg", type=float, help="camera yaw, positive left, deg (default 0)")
    inf.add_argument("--max-range-m", type=float, help="drop ground points farther than this (default 10)")
    inf.add_argument("--border", choices=border.METHODS, default="polar",
                     help="border extraction method (default polar, the paper's choice)")
    inf.add_argument("--points", type=positive_int, default=64, help="border points per frame (default 64)")
    inf.add_argument("--pcd", action="store_true", help="write pcd/<frame>.pcd per frame")
    inf.add_argument("--bag", action="store_true", help="write points_bag/ (rosbag2: PointCloud2 "
                     "per frame, LaserScan for polar, OccupancyGrid with --grid)")
    inf.add_argument("--grid", action="store_true", help="write the fused occupancy grid: "
                     "grid.png, grid.npy, grid.yaml (ROS map_server)")
    inf.add_argument("--batch-size", type=positive_int, default=8, help="frames per batch (default 8)")
    inf.add_argument("--max-frames", type=positive_int, help="stop after N frames (a camera runs until Ctrl-C)")
    inf.add_argument("--max-side", type=positive_int, default=2048,
                     help="shrink frames whose longer side exceeds this on read (default 2048)")
    recipes.add_inference_arguments(inf)
    inf.add_argument("--blur-scale", type=float, default=1.0,
                     help="point intensity = blur factor x this (default 1)")
    add_runtime_arguments(inf)
    inf.set_defaults(run=cmd_infer)
    be = add_command("bench", help="latency and throughput, with PyTorch / ONNX Runtime peers")
    be.add_argument("--size", type=model_size, nargs="+", default=[224, 512, 768],
                    help="inference sizes (default 224 512 768)")
    add_old_spelling(be, "--batch", be.add_argument(
        "--batch-size", type=positive_int, nargs="+", default=[1, 8],
        help="inference batch sizes (default 1 8)"))
    be.add_argument("--dtype", choices=DTYPES, nargs="+", default=list(DTYPES),
                    help=f"compute dtypes (default {' '.join(DTYPES)})")
    be.add_argument("--repeats", type=positive_int, default=10, help="timed runs per figure (default 10)")
    be.add_argument("--train-size", type=model_size, default=224, help="size of the training figure (default 224)")
    add_old_spelling(be, "--train-batch", be.add_argument(
        "--train-batch-size", type=positive_int, default=8,
        help="batch size of the training figure (default 8)"))
    be.add_argument("--no-train", action="store_true", help="skip training throughput")
    be.add_argument("--no-pipeline", action="store_true", help="skip the pipeline and border figures")
    be.add_argument("--no-peers", action="store_true", help="time fsjax only")
    be.add_argument("--no-runtimes", action="store_true",
                    help="skip fsjax on ONNX Runtime / OpenVINO (default: timed at batch 1 with JAX and the peers)")
    be.add_argument("--peers", nargs="+", choices=PEER_NAMES, metavar="NAME",
                    help=f"only these peers: {' '.join(PEER_NAMES)}")
    be.add_argument("--checkpoint", metavar="RUN",
                    help="time this `fsjax train --out` folder's network (its architecture and "
                         "weights, at each --size) instead of random weights of the paper's")
    be.add_argument("--peer-model", metavar="TFLITE",
                    help="the deeplabv3-tflite peer's file (default: deeplabv3_mnv2_ade20k_int8.tflite "
                         "in $FSJAX_ASSETS, ./ or ~/.cache/fsjax/); its input is fixed: timed at "
                         "--size 512, batch 1 only")
    be.add_argument("--max-pixels", type=positive_int, help="skip inference cases with batch*size^2 above this")
    be.add_argument("--json", action="store_true", help="print one JSON object (progress on stderr)")
    be.set_defaults(run=cmd_bench)

    ex = add_command("export", help="export a checkpoint as StableHLO or ONNX")
    ex.add_argument("--checkpoint", required=True, help=CHECKPOINT_HELP)
    ex.add_argument("--format", required=True, choices=("stablehlo", "onnx"), help="artifact format")
    ex.add_argument("--out", required=True, help="output file (.stablehlo / .onnx)")
    add_old_spelling(ex, "--batch", ex.add_argument(
        "--batch-size", type=positive_int, default=1,
        help="batch size baked into the artifact (default 1)"))
    ex.add_argument("--dtype", choices=DTYPES, help="compute dtype (default: the checkpoint's)")
    ex.add_argument("--relu6-as-relu", action="store_true",
                    help="write ReLU6 as relu(x) - relu(x - 6) (the paper's TensorRT rewrite)")
    ex.add_argument("--precision", choices=("float32", "int8"), default="float32",
                    help="int8: calibrated QDQ graph (ONNX; needs --calibration)")
    ex.add_argument("--calibration", metavar="SPEC",
                    help=_dataset_help("int8: dataset spec of the calibration frames"))
    ex.set_defaults(run=cmd_export)

    en = add_command("eval-nav", help="navigation accuracy of border methods on synthetic scenes")
    en.add_argument("--checkpoint", help="also score this `fsjax train --out` model's masks")
    en.add_argument("--scenes", type=positive_int, default=50, help="synthetic test scenes (default 50)")
    en.add_argument("--seed", type=non_negative_int, default=0, help="scene seed: the test split of synthetic:?seed=S")
    en.add_argument("--methods", nargs="+", choices=border.METHODS, default=list(border.METHODS),
                    metavar="METHOD", help=f"border methods (default {' '.join(border.METHODS)})")
    en.add_argument("--points", nargs="+", type=integer_at_least(2), default=[16, 32, 64],
                    metavar="N", help="points per frame, each at least 2 (default 16 32 64)")
    en.add_argument("--width", type=positive_int, default=480, help="frame width (default 480)")
    en.add_argument("--height", type=positive_int, default=360, help="frame height (default 360)")
    en.add_argument("--batch-size", type=positive_int, default=8, help="scenes rendered at once (default 8)")
    en.add_argument("--json", action="store_true", help="print one JSON object")
    en.set_defaults(run=cmd_eval_nav)
    from fsjax import ros
    r2 = add_command("ros2", help="run as a live ROS 2 node: camera in, points/scan/grid out")
    ros.add_arguments(r2)
    r2.set_defaults(run=ros.run)
    dm = add_command("demo", help="the whole system on synthetic scenes, no download")
    dm.add_argument("--out", default="fsjax-demo", help="output folder (default fsjax-demo)")
    dm.add_argument("--quick", action="store_true", help="a smaller run, under 2 minutes on 2 CPU cores")
    dm.add_argument("--pretrained", metavar="TFLITE",
                    help="ImageNet backbone (default: mobilenet_v2_1.0_224_quant.tflite in "
                         "$FSJAX_ASSETS, ./ or ~/.cache/fsjax/, else from scratch)")
    dm.add_argument("--seed", type=non_negative_int, default=0, help="seed of scenes and training")
    dm.set_defaults(run=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    collector.tune()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.kernels:
        import os
        os.environ["FSJAX_KERNELS"] = args.kernels  # read by fsjax.model.select_kernels
    try:
        return args.run(args)
    except FsjaxError as error:
        if args.debug:
            raise
        print(f"fsjax: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fsjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
