"""The ``fsjax`` command: info (and, as they land: train, eval, infer, bench, demo, export).

Mistakes a user can make (bad file, bad flag value) print one line naming the file or field
and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from fsjax.errors import FsjaxError


def _model_config_from_args(args, size: int):
    from fsjax.config import ModelConfig
    return ModelConfig(size=size, aux=not args.no_aux, pyramid=not args.no_pyramid,
                       dtype=args.dtype, relu6_as_relu=args.relu6_as_relu)


def cmd_info(args) -> int:
    """Print the model configuration, parameter count and FLOPs per frame for each size."""
    import jax

    from fsjax import __version__, model
    from fsjax.config import to_dict

    rows = []
    for size in args.size:
        config = _model_config_from_args(args, size)
        variables = model.abstract_variables(config)
        rows.append({"config": to_dict(config),
                     "parameters": model.count_params(variables["params"]),
                     "flops_per_frame": model.count_flops(config)})
    if args.json:
        print(json.dumps({"fsjax": __version__, "jax": jax.__version__,
                          "devices": [str(d) for d in jax.devices()], "models": rows}, indent=2))
        return 0
    print(f"fsjax {__version__}  jax {jax.__version__}  python {platform.python_version()}")
    print(f"devices: {', '.join(str(d) for d in jax.devices())}")
    for row in rows:
        c = row["config"]
        print(f"\nFreespaceNet  size {c['size']}x{c['size']}  aux {'on' if c['aux'] else 'off'}  "
              f"pyramid {'on' if c['pyramid'] else 'off'}  dtype {c['dtype']}  "
              f"relu6 {'relu(x)-relu(x-6)' if c['relu6_as_relu'] else 'clip'}")
        print(f"  parameters       {row['parameters']:>14,d}  ({row['parameters'] / 1e6:.2f} M)")
        print(f"  FLOPs per frame  {row['flops_per_frame']:>14,d}  ({row['flops_per_frame'] / 1e9:.2f} G"
              f" = {row['flops_per_frame'] / 2e9:.2f} G multiply-adds)")
    return 0


def _progress_bar(total: int, initial: int, description: str):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=description, unit="step", dynamic_ncols=True,
                file=sys.stderr, smoothing=0.1)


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

    from fsjax import checkpoint, distributed, model, pretrained, train
    from fsjax.config import TrainConfig
    from fsjax.data.batches import prepare, random_batches
    from fsjax.data.spec import load_dataset

    out = Path(args.out)
    lead = jax.process_index() == 0  # only the first process prints and writes logs
    mesh = distributed.data_mesh()  # every device of every process, batch split over them
    distributed.check_batch_size(args.batch_size, mesh)
    model_config = _model_config_from_args(args, args.size)
    train_config = TrainConfig(epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                               batch_size=args.batch_size, learning_rate=args.lr, loss=args.loss,
                               seed=args.seed, augment=not args.no_augment,
                               checkpoint_every=args.checkpoint_every, keep=args.keep,
                               eval_every=args.eval_every)
    if args.pretrained and not Path(args.pretrained).is_file():
        raise FsjaxError(f"{args.pretrained}: --pretrained file not found")
    if lead:
        _check_writable(out)
    resuming = args.resume and checkpoint.check_resume(out / checkpoint.LAST, model_config,
                                                       train_config) is not None
    if not args.resume and (out / checkpoint.LAST).is_dir() and any((out / checkpoint.LAST).iterdir()):
        raise FsjaxError(f"{out}: already holds a training run; pass --resume to continue it, "
                         f"or choose another --out")

    train_set = load_dataset(args.data, "train")
    val_spec = args.val_data or args.data
    try:
        val_set = load_dataset(val_spec, args.val_split)
    except FsjaxError as error:
        if args.val_data:
            raise
        print(f"fsjax: warning: no validation set ({error}); training without validation", file=sys.stderr)
        val_set = None
    images, labels = prepare(train_set, model_config.size)

    initial = None
    if not resuming:
        initial = model.init_variables(model_config, jax.random.PRNGKey(args.seed))
        if args.pretrained:
            initial = pretrained.load_into(initial, args.pretrained)
        else:
            print("fsjax: warning: no --pretrained TFLITE given; training the backbone from scratch "
                  "(see README, 'Pretrained weights')", file=sys.stderr)

    print(f"fsjax train: {len(images)} training frames from {args.data}"
          + (f", {len(val_set.frames)} validation frames ({args.val_split})" if val_set else "")
          + f"; {train_config.epochs} epochs x {train_config.steps_per_epoch} steps of "
          f"{train_config.batch_size}; {distributed.describe(mesh)}{', fsdp' if args.fsdp else ''}: "
          f"{', '.join(str(d) for d in jax.local_devices())}"
          + (f" (process {jax.process_index()} of {jax.process_count()})" if jax.process_count() > 1 else ""),
          file=sys.stderr)
    log_path = out / "metrics.jsonl"
    from tensorboardX import SummaryWriter
    board = SummaryWriter(str(out / "tensorboard")) if lead else None
    bar = None
    timing = {"t": time.perf_counter(), "step": None}

    def on_step(step, values):
        nonlocal bar
        if bar is None and lead:
            bar = _progress_bar(train_config.total_steps, step - 1, "train")
        if values["grad_norm"] != values["grad_norm"] or abs(values["grad_norm"]) == float("inf"):
            # raised before this step is saved: the last checkpoint keeps finite parameters
            raise FsjaxError(f"step {step}: the gradient became {values['grad_norm']}; training "
                             f"stopped, the last good checkpoint in {out / checkpoint.LAST} is kept")
        if not lead:
            return
        now = time.perf_counter()
        images_per_s = train_config.batch_size / max(now - timing["t"], 1e-9)
        timing["t"] = now
        bar.update(1)
        bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}", img_s=f"{images_per_s:.1f}")
        record = {"step": step, "epoch": step / train_config.steps_per_epoch, **values,
                  "images_per_s": images_per_s}
        with log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        for key in ("loss", "lr", "grad_norm"):
            board.add_scalar(f"train/{key}", values[key], step)

    def on_epoch(epoch, metrics):
        if not lead:
            return
        line = "  ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k != "n_images")
        (bar.write if bar else print)(f"epoch {epoch}: val {line}")
        with log_path.open("a") as log:
            log.write(json.dumps({"epoch": epoch, "val": metrics}) + "\n")
        for key, value in metrics.items():
            board.add_scalar(f"val/{key}", value, epoch)

    started = time.perf_counter()
    result = train.fit(
        model_config, train_config, images, labels, out,
        batches=lambda start: random_batches(images, labels, train_config.batch_size, train_config.seed,
                                             start_step=start, sharding=distributed.batch_sharding(mesh)),
        val=(val_set.frames, val_set.labels) if val_set else None, initial_variables=initial,
        resume=resuming, meta={"data": args.data, "val_data": val_spec if val_set else None,
                               "pretrained": args.pretrained},
        stop_at_step=args.stop_at_step, on_step=on_step, on_epoch=on_epoch, mesh=mesh, fsdp=args.fsdp)
    if bar is not None:
        bar.close()
    if not lead:
        return 0
    board.close()
    summary = {"out": str(out), "steps": int(result.state.step), "best_val_miou": result.best_miou,
               "wall_s": round(time.perf_counter() - started, 1)}
    print(json.dumps(summary))
    return 0


def cmd_eval(args) -> int:
    """Evaluate a checkpoint on a dataset split at the labels' native resolution."""
    from fsjax import checkpoint, evaluate
    from fsjax.data.spec import load_dataset_by_size
    from fsjax.model import FreespaceNet

    model_config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
    datasets = load_dataset_by_size(args.data, args.split)  # frames of mixed sizes: one per size
    from tqdm import tqdm
    metrics = evaluate.evaluate_by_size(FreespaceNet(model_config), variables, datasets,
                                        batch_size=args.batch_size,
                                        progress=None if args.json else (lambda it: tqdm(it, desc="eval", file=sys.stderr)))
    if args.json:
        print(json.dumps(metrics))
    else:
        for key, value in metrics.items():
            print(f"{key:>15}  {value:.4f}" if isinstance(value, float) else f"{key:>15}  {value}")
    return 0


def _infer_camera(args, width: int, height: int):
    """The camera for ``width x height`` frames: --camera YAML (scaled to the frames when only
    the resolution differs) or the documented default camera; mounting flags override."""
    from fsjax import geometry
    from fsjax.config import CameraConfig

    mounting = {name: getattr(args, name) for name in
                ("height_m", "pitch_deg", "roll_deg", "yaw_deg", "max_range_m")
                if getattr(args, name) is not None}
    if args.camera is None:
        camera = CameraConfig.default_for(width, height, **mounting)
        geometry.check_ground_visible(camera, where="mounting flags")
        print(f"fsjax infer: no --camera given: using the default camera for {width}x{height} "
              f"(fx = fy = {camera.fx:g} px, centred, no distortion, {camera.height_m:g} m high, "
              f"pitched {camera.pitch_deg:g} deg down; see CameraConfig)", file=sys.stderr)
        return camera
    camera = geometry.load_camera_yaml(args.camera, **mounting)
    if (camera.width, camera.height) != (width, height):
        if abs(camera.width * height - camera.height * width) > 0.01 * camera.height * width:
            raise FsjaxError(f"{args.camera}: calibrated for {camera.width}x{camera.height} "
                             f"images but the frames are {width}x{height} (another aspect "
                             f"ratio); calibrate the camera at the frames' size")
        print(f"fsjax infer: {args.camera}: calibration scaled from {camera.width}x"
              f"{camera.height} to the frames' {width}x{height}", file=sys.stderr)
        camera = camera.scaled_to(width, height)
    return camera


def _infer_batches(stream, batch_size: int):
    """Lists of up to ``batch_size`` frames; a Ctrl-C ends the stream (a camera's way to stop)."""
    batch = []
    try:
        for frame in stream:
            batch.append(frame)
            if len(batch) == batch_size:
                yield batch
                batch = []
    except KeyboardInterrupt:
        print("fsjax infer: interrupted; finishing the outputs", file=sys.stderr)
    if batch:
        yield batch


class _InferWriters:
    """Everything ``fsjax infer`` writes, per frame: overlays, PCD files, bag, bird's-eye plot."""

    def __init__(self, args, kind: str, out: Path, camera, model_size: int):
        import math

        from fsjax import pointcloud, visualize

        self.out, self.camera, self.size = out, camera, model_size
        self.blur_scale = args.blur_scale
        self.as_video = kind in ("video", "camera")
        self.video = None
        if not self.as_video:
            (out / "overlays").mkdir(exist_ok=True)
        self.pcd = out / "pcd" if args.pcd else None
        if self.pcd:
            self.pcd.mkdir(exist_ok=True)
        self.bag = None
        if args.bag:
            self.bag = pointcloud.BagWriter(out / "points.bag", frame_id=camera.frame_id)
            self.bag.__enter__()
        # LaserScan rays: the polar rays' half-plane, [-pi/2, pi/2] about x forward.
        self.scan = (-math.pi / 2, math.pi / 2, args.points)
        self.birdseye = visualize.BirdsEye.for_camera(camera, model_size)
        self.counts = {"frames": 0, "points": 0}

    def _overlay(self, frame, result, index):
        from fsjax import visualize

        image = visualize.overlay(frame.image, result.free[index], result.uv[index],
                                  result.border_valid[index], result.hit[index], size=self.size)
        if not self.as_video:
            visualize.write_png(self.out / "overlays" / f"{frame.name}.png", image)
            return
        import cv2

        if self.video is None:
            path = self.out / "overlay.mp4"
            self.video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0,
                                         (image.shape[1], image.shape[0]))
            if not self.video.isOpened():
                raise FsjaxError(f"{path}: cannot write video (OpenCV has no mp4v encoder)")
        self.video.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

    def write(self, frames, result, ranges) -> None:
        """One batch: ``frames`` (list of Frame), ``result`` a numpy PipelineOutput (B, ...),
        ``ranges`` (B, n) LaserScan ranges or None."""
        from fsjax import pointcloud

        for i, frame in enumerate(frames):
            points, valid = result.points[i], result.point_valid[i]
            self._overlay(frame, result, i)
            self.birdseye.add(points, valid)
            if self.pcd:
                pointcloud.write_pcd(self.pcd / f"{frame.name}.pcd", points, result.intensity[i],
                                     valid)
            if self.bag:
                self.bag.write_cloud(points, result.intensity[i], valid, frame.stamp_ns)
                if ranges is not None:
                    lo, hi, n = self.scan
                    self.bag.write_scan(ranges[i], lo, hi, pointcloud.scan_increment(lo, hi, n),
                                        frame.stamp_ns, 0.0, self.camera.max_range_m,
                                        float(result.blur[i]) * self.blur_scale)
            self.counts["frames"] += 1
            self.counts["points"] += int(valid.sum())

    def close(self) -> None:
        from fsjax import visualize

        if self.video is not None:
            self.video.release()
        if self.bag is not None:
            self.bag.__exit__(None, None, None)
        visualize.write_png(self.out / "birdseye.png", self.birdseye.image())

    def where(self) -> str:
        parts = [f"overlays -> {self.out / ('overlay.mp4' if self.as_video else 'overlays')}",
                 f"bird's-eye -> {self.out / 'birdseye.png'}"]
        if self.pcd:
            parts.append(f"pcd -> {self.pcd}")
        if self.bag:
            parts.append(f"bag -> {self.out / 'points.bag'}")
        return ", ".join(parts)


def cmd_infer(args) -> int:
    """Run a checkpoint on images, a folder, a video or a camera; write overlays, a bird's-eye
    plot, PCD files and/or a rosbag2; print frames per second of the jitted pipeline."""
    import itertools

    import jax
    import numpy as np
    from tqdm import tqdm

    from fsjax import checkpoint, frames as frames_lib, pipeline, pointcloud

    model_config, variables, _ = checkpoint.load_for_inference(Path(args.checkpoint))
    kind, stream = frames_lib.open_frames(args.input, max_side=args.max_side,
                                          max_frames=args.max_frames)
    first = next(stream, None)
    if first is None:
        raise FsjaxError(f"{args.input}: no frames to process")
    height, width = first.image.shape[:2]
    camera = _infer_camera(args, width, height)
    undistort = pipeline.undistorter_for(camera)  # frames are undistorted here, on the host
    out = Path(args.out)
    _check_writable(out)
    if args.bag and (out / "points.bag").exists():
        raise FsjaxError(f"{out / 'points.bag'}: already exists; choose another --out or remove it")
    run = pipeline.freeze(pipeline.make_pipeline(model_config, camera, args.border, args.points,
                                                 args.blur_scale), variables)
    total = args.max_frames  # video, camera: length unknown
    if kind in ("image", "folder"):
        count = 1 if kind == "image" else len(frames_lib.image_files(args.input))
        total = count if args.max_frames is None else min(count, args.max_frames)

    writers = _InferWriters(args, kind, out, camera, model_config.size)
    scan = None
    if args.border == "polar" and args.bag:  # polar rays mimic a LIDAR: also a LaserScan
        lo, hi, n = writers.scan
        scan = jax.jit(jax.vmap(lambda p, v: pointcloud.points_to_scan(p, v, lo, hi, n)))
    bar = None
    try:
        started = time.perf_counter()
        shape = jax.ShapeDtypeStruct((args.batch_size, height, width, 3), np.uint8)
        compiled = run.lower(shape).compile()
        compile_s = time.perf_counter() - started
        bar = tqdm(total=total, desc="infer", unit="frame", file=sys.stderr, dynamic_ncols=True)
        pipeline_s = 0.0
        for batch in _infer_batches(itertools.chain([first], stream), args.batch_size):
            images = np.stack([f.image if undistort is None else undistort(f.image) for f in batch])
            if len(batch) < args.batch_size:  # pad, so one compiled shape serves every batch
                images = np.concatenate([images, np.zeros((args.batch_size - len(batch),)
                                                          + images.shape[1:], np.uint8)])
            tic = time.perf_counter()
            result = jax.block_until_ready(compiled(images))
            pipeline_s += time.perf_counter() - tic
            result = jax.tree_util.tree_map(np.asarray, result)
            ranges = None
            if scan is not None:
                ranges = np.asarray(scan(result.points, result.point_valid & result.hit))
            writers.write(batch, result, ranges)
            bar.update(len(batch))
    finally:
        if bar is not None:
            bar.close()
        writers.close()
    frames_done = writers.counts["frames"]
    fps = frames_done / pipeline_s if pipeline_s > 0 else float("nan")
    print(f"fsjax infer: {frames_done} frames, {fps:.1f} fps (pipeline only, batch "
          f"{args.batch_size}, {width}x{height} -> {model_config.size}, on "
          f"{jax.devices()[0].platform}; compile {compile_s:.1f} s), "
          f"{writers.counts['points']} points; {writers.where()}")
    return 0


def _load_peers(threads: int, wanted):
    """Peers from the source checkout's experiments/peers (benchmark-only; not installed)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "experiments" / "peers").is_dir():
        return [], ["peers: experiments/peers not found (run from a source checkout)"]
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from experiments.peers import load_peers
    peers, notes = load_peers(threads)
    if wanted is not None:
        peers = [p for p in peers if p.name in wanted]
    return peers, notes


def cmd_bench(args) -> int:
    """Time inference, training, border + projection and the pipeline; peers in the same run."""
    import os

    from fsjax import bench

    threads = os.cpu_count() or 1
    peers, notes = ([], ["peers: off (--no-peers)"]) if args.no_peers else _load_peers(threads, args.peers)
    out = sys.stderr if args.json else sys.stdout
    machine = bench.machine_info()
    print(f"fsjax bench on {machine['cpu']} ({machine['cores']} cores; {' '.join(machine['cpu_features'])})",
          file=out)
    print("versions: " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items()), file=out)
    print(f"threads: XLA uses all {threads} cores; torch.set_num_threads({threads}); onnxruntime "
          f"intra_op_num_threads={threads}. Median of {args.repeats} runs after a first (compile) call; "
          f"ratio = fsjax time / peer time (below 1: fsjax faster)", file=out)
    for note in notes:
        print(note, file=out)
    result = bench.run_suite(sizes=args.size, batches=args.batch, dtypes=args.dtype, repeats=args.repeats,
                             train_size=None if args.no_train else args.train_size,
                             train_batch=args.train_batch, pipeline=not args.no_pipeline, peers=peers,
                             max_pixels=args.max_pixels,
                             on_result=lambda row: print(bench.format_row(row), file=out, flush=True))
    result["notes"] = notes
    for check in result["targets"]:
        print(f"target {check['task']} {check['dtype']} {check['size']} b{check['batch']} vs {check['peer']}: "
              f"{check['ratio']:.2f}x (limit {check['limit']:.1f}x) {'met' if check['met'] else 'NOT met'}",
              file=out)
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
    summary = export.export(config, variables, args.format, Path(args.out), batch=args.batch,
                            relu6_as_relu=args.relu6_as_relu)
    print(json.dumps(summary))
    return 0


def cmd_eval_nav(args) -> int:
    """Navigation accuracy of the border methods on synthetic scenes with exact boundaries."""
    from fsjax import border, navmetrics

    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in border.METHODS]
    if not methods or unknown:
        raise FsjaxError(f"--methods: must be a comma-separated list of {', '.join(border.METHODS)}, "
                         f"got {args.methods!r}")
    try:
        points = [int(p) for p in args.points.split(",") if p]
    except ValueError:
        points = []
    if not points or min(points) < 2:
        raise FsjaxError(f"--points: must be comma-separated integers >= 2, got {args.points!r}")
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
        return 0
    print(f"{'masks':<6} {'method':<9} {'points':>6} {'coverage@5cm':>13} {'median cm':>10} "
          f"{'p95 cm':>8} {'false free':>11} {'scored':>7}")
    for r in rows:
        print(f"{r['masks']:<6} {r['method']:<9} {r['points_per_frame']:>6} {100 * r['coverage']:>12.1f}% "
              f"{r['error_median_cm']:>10.1f} {r['error_p95_cm']:>8.1f} {100 * r['false_free']:>10.2f}% "
              f"{r['points']:>7}")
    return 0


# `fsjax demo`: the whole system on synthetic scenes, no download. Each preset keeps its stage
# inside the time the README promises on 2 CPU cores (quick <= 2 min, full <= 10 min).
DEMO_PRESETS = {
    "quick": {"size": 64, "width": 192, "height": 144, "train": 48, "test": 8, "epochs": 6,
              "batch": 8},
    "full": {"size": 128, "width": 320, "height": 240, "train": 384, "test": 32, "epochs": 8,
             "batch": 8},
}
PRETRAINED_NAME = "mobilenet_v2_1.0_224_quant.tflite"


def _find_pretrained(explicit: str | None) -> Path | None:
    """The ImageNet TFLite file: --pretrained, $FSJAX_PRETRAINED, ./, ~/.cache/fsjax/, or the
    ../shared/assets folder beside a source checkout; None when there is none."""
    import os

    if explicit:
        if not Path(explicit).is_file():
            raise FsjaxError(f"{explicit}: --pretrained file not found")
        return Path(explicit)
    candidates = [os.environ.get("FSJAX_PRETRAINED"), PRETRAINED_NAME,
                  Path.home() / ".cache" / "fsjax" / PRETRAINED_NAME,
                  Path(__file__).resolve().parents[2] / "shared" / "assets" / PRETRAINED_NAME]
    return next((Path(c) for c in candidates if c and Path(c).is_file()), None)


def _run_stage(title: str, argv: list[str]) -> str:
    """Run one `fsjax` command in-process; its stdout is returned, its failure is ours."""
    import contextlib
    import io

    print(f"\n== {title}: fsjax {' '.join(argv)}", file=sys.stderr)
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        args = build_parser().parse_args(argv)
        rc = args.run(args)
    if rc != 0:
        raise FsjaxError(f"demo stage '{title}' failed (exit {rc})")
    return captured.getvalue()


def cmd_demo(args) -> int:
    """Synthetic scenes -> train -> held-out mIoU -> navigation outputs, then a summary."""
    import shutil

    from fsjax.data import synthetic

    preset = DEMO_PRESETS["quick" if args.quick else "full"]
    out = Path(args.out)
    _check_writable(out)
    run_dir = out / "model"
    if run_dir.exists():  # a demo always starts over
        shutil.rmtree(run_dir)
    for stale in (out / "navigation",):
        shutil.rmtree(stale, ignore_errors=True)
    started = time.perf_counter()
    scenes = (f"synthetic:?seed={args.seed}&width={preset['width']}&height={preset['height']}")
    pretrained = _find_pretrained(args.pretrained)
    print(f"fsjax demo ({'quick' if args.quick else 'full'}): {preset['train']} training scenes "
          f"{preset['width']}x{preset['height']}, model {preset['size']}x{preset['size']}, "
          f"backbone {'ImageNet from ' + str(pretrained) if pretrained else 'from scratch (no TFLite file found)'}",
          file=sys.stderr)

    train_argv = ["train", "--data", f"{scenes}&n={preset['train']}", "--out", str(run_dir),
                  "--val-data", f"{scenes}&n={preset['test']}", "--epochs", str(preset["epochs"]),
                  "--samples-per-epoch", str(preset["train"]), "--batch-size", str(preset["batch"]),
                  "--size", str(preset["size"]), "--seed", str(args.seed), "--eval-every", "0"]
    if pretrained:
        train_argv += ["--pretrained", str(pretrained)]
    else:
        train_argv += ["--lr", "1e-3"]
    _run_stage("train", train_argv)

    # Held-out scenes (the test split: seeds no training scene uses), scored like CamVid.
    held_out = f"{scenes}&n={preset['test']}&fixed_camera=1"
    metrics = json.loads(_run_stage("evaluate", ["eval", "--checkpoint", str(run_dir), "--data",
                                                 held_out, "--split", "test", "--json"]))
    frames_dir = synthetic.write_folder(out / "scenes", split="test", seed=args.seed,
                                        n=preset["test"], width=preset["width"],
                                        height=preset["height"], fixed_camera=True)
    navigation = out / "navigation"
    infer_line = _run_stage("navigate", ["infer", "--checkpoint", str(run_dir), "--input",
                                         str(frames_dir / "images"), "--out", str(navigation),
                                         "--pcd", "--bag"]).strip().splitlines()[-1]
    from fsjax import visualize
    from fsjax.data.spec import load_dataset

    first = load_dataset(held_out, "test").frames[0]
    visualize.write_png(out / "inputs.png", visualize.input_panels(first, labels=True))
    summary = {"out": str(out), "wall_s": round(time.perf_counter() - started, 1),
               "held_out_scenes": metrics["n_images"], "miou": metrics["miou"],
               "iou_free": metrics["iou_free"], "pretrained": str(pretrained) if pretrained else None,
               "checkpoint": str(run_dir), "overlays": str(navigation / "overlays"),
               "pcd": str(navigation / "pcd"), "bag": str(navigation / "points.bag"),
               "birdseye": str(navigation / "birdseye.png"), "inputs": str(out / "inputs.png"),
               "scenes": str(frames_dir)}
    checkpoint_json = out / "summary.json"
    from fsjax.checkpoint import write_json
    write_json(checkpoint_json, summary)
    print(f"\nfsjax demo finished in {summary['wall_s']:.0f} s")
    print(f"  held-out synthetic scenes: {metrics['n_images']}, mIoU {metrics['miou']:.3f}, "
          f"freespace IoU {metrics['iou_free']:.3f}")
    print(f"  navigation: {infer_line.removeprefix('fsjax infer: ')}")
    for key in ("checkpoint", "scenes", "overlays", "birdseye", "pcd", "bag", "inputs"):
        print(f"  {key:<11} {summary[key]}")
    print(f"  summary     {checkpoint_json}")
    return 0


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _size(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be an integer, got {text!r}") from None
    if value < 32 or value % 16:
        raise argparse.ArgumentTypeError(f"--size must be a multiple of 16 and at least 32, got {value}")
    return value


def _add_model_flags(parser: argparse.ArgumentParser, multiple_sizes: bool = False) -> None:
    if multiple_sizes:
        parser.add_argument("--size", type=_size, nargs="+", default=[224],
                            help="input size(s) in pixels, multiples of 16 (default 224)")
    else:
        parser.add_argument("--size", type=_size, default=224, help="input size in pixels (default 224)")
    parser.add_argument("--no-aux", action="store_true", help="drop the Sobel/Laplacian input branch")
    parser.add_argument("--no-pyramid", action="store_true", help="drop the atrous pyramid")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                        help="compute dtype (default float32)")
    parser.add_argument("--relu6-as-relu", action="store_true",
                        help="write ReLU6 as relu(x) - relu(x - 6) (the paper's TensorRT rewrite)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fsjax", description="Real-time freespace segmentation (obstacles and drop-offs) in JAX.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = commands.add_parser("info", help="model configuration, parameter count and FLOPs")
    _add_model_flags(info, multiple_sizes=True)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=cmd_info)

    tr = commands.add_parser("train", help="train on a dataset (checkpoints, logs, validation)")
    tr.add_argument("--data", required=True, help="dataset spec: folder:PATH, camvid:PATH[?free=3,4]")
    tr.add_argument("--out", required=True, help="output folder: checkpoints, metrics.jsonl, tensorboard/")
    tr.add_argument("--val-data", help="validation dataset spec (default: --data)")
    tr.add_argument("--val-split", default="val", choices=("train", "val", "test"),
                    help="split of the validation spec (default val)")
    tr.add_argument("--epochs", type=_positive, default=1000, help="epochs E of the poly schedule (paper 1000)")
    tr.add_argument("--samples-per-epoch", type=_positive, default=200, help="frames per epoch (paper 200)")
    tr.add_argument("--batch-size", type=_positive, default=16, help="batch size (paper 16)")
    tr.add_argument("--lr", type=float, default=6e-4, help="initial learning rate (paper 0.0006)")
    tr.add_argument("--loss", choices=("bce", "softmax_ce"), default="bce", help="loss (paper: bce)")
    tr.add_argument("--pretrained", metavar="TFLITE", help="ImageNet MobileNetV2 .tflite for the backbone")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    tr.add_argument("--seed", type=_non_negative, default=0, help="seed of init, batch order, augmentation")
    tr.add_argument("--no-augment", action="store_true", help="train without augmentation")
    tr.add_argument("--checkpoint-every", type=_non_negative, default=0,
                    help="save every N steps (default 0: every epoch)")
    tr.add_argument("--keep", type=_positive, default=3, help="recent checkpoints kept (default 3)")
    tr.add_argument("--eval-every", type=_non_negative, default=1, help="validate every N epochs (0: never)")
    tr.add_argument("--stop-at-step", type=_positive, help=argparse.SUPPRESS)
    tr.add_argument("--fsdp", action="store_true",
                    help="shard parameters and optimizer state over the devices (default: replicate)")
    tr.add_argument("--coordinator", metavar="HOST:PORT",
                    help="multi-process run: process 0's address (default: $JAX_COORDINATOR_ADDRESS, "
                         "or found by JAX under SLURM / Open MPI / Cloud TPU)")
    tr.add_argument("--num-processes", type=_positive, metavar="N",
                    help="multi-process run: number of processes (default: $JAX_NUM_PROCESSES or the launcher's)")
    tr.add_argument("--process-id", type=_non_negative, metavar="I",
                    help="multi-process run: this process's index (default: $JAX_PROCESS_ID or the launcher's)")
    tr.add_argument("--distributed", action="store_true",
                    help="start jax.distributed even without settings (TPU pods: JAX finds them itself)")
    _add_model_flags(tr)
    tr.set_defaults(run=cmd_train)

    ev = commands.add_parser("eval", help="metrics of a checkpoint on a dataset split")
    ev.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder")
    ev.add_argument("--data", required=True, help="dataset spec")
    ev.add_argument("--split", default="val", choices=("train", "val", "test"), help="split (default val)")
    ev.add_argument("--batch-size", type=_positive, default=8, help="frames per batch (default 8)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(run=cmd_eval)
    inf = commands.add_parser("infer", help="run a checkpoint on images, a video or a camera: "
                              "overlays, bird's-eye plot, PCD, rosbag2, fps")
    inf.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder")
    inf.add_argument("--input", required=True,
                     help="an image, a folder of images, a video file, or a camera index (0)")
    inf.add_argument("--out", required=True,
                     help="output folder: overlays/ (or overlay.mp4), birdseye.png, pcd/, points.bag")
    inf.add_argument("--camera", metavar="CALIB.yaml",
                     help="ROS/OpenCV camera_info YAML, optionally with a 'mounting:' mapping "
                          "(default: CameraConfig.default_for the frame size)")
    inf.add_argument("--height-m", type=float, help="camera height above the ground, m (default 0.5)")
    inf.add_argument("--pitch-deg", type=float, help="camera tilt, positive down, deg (default 20)")
    inf.add_argument("--roll-deg", type=float, help="camera roll, deg (default 0)")
    inf.add_argument("--yaw-deg", type=float, help="camera yaw, positive left, deg (default 0)")
    inf.add_argument("--max-range-m", type=float, help="drop ground points farther than this (default 10)")
    inf.add_argument("--border", choices=("polar", "vertical", "contour"), default="polar",
                     help="border extraction method (default polar, the paper's choice)")
    inf.add_argument("--points", type=_positive, default=64, help="border points per frame (default 64)")
    inf.add_argument("--pcd", action="store_true", help="write pcd/<frame>.pcd per frame")
    inf.add_argument("--bag", action="store_true",
                     help="write points.bag (rosbag2: PointCloud2 per frame, LaserScan for polar)")
    inf.add_argument("--batch-size", type=_positive, default=8, help="frames per batch (default 8)")
    inf.add_argument("--max-frames", type=_positive, help="stop after N frames (a camera runs until Ctrl-C)")
    inf.add_argument("--max-side", type=_positive, default=2048,
                     help="shrink frames whose longer side exceeds this on read (default 2048)")
    inf.add_argument("--blur-scale", type=float, default=1.0,
                     help="point intensity = blur factor x this (default 1)")
    inf.set_defaults(run=cmd_infer)
    be = commands.add_parser("bench", help="latency and throughput, with PyTorch / ONNX Runtime peers")
    be.add_argument("--size", type=_size, nargs="+", default=[224, 512, 768],
                    help="inference sizes (default 224 512 768)")
    be.add_argument("--batch", type=_positive, nargs="+", default=[1, 8], help="batch sizes (default 1 8)")
    be.add_argument("--dtype", choices=("float32", "bfloat16"), nargs="+", default=["float32", "bfloat16"],
                    help="compute dtypes (default both)")
    be.add_argument("--repeats", type=_positive, default=10, help="timed runs per figure (default 10)")
    be.add_argument("--train-size", type=_size, default=224, help="size of the training figure (default 224)")
    be.add_argument("--train-batch", type=_positive, default=8, help="batch of the training figure (default 8)")
    be.add_argument("--no-train", action="store_true", help="skip training throughput")
    be.add_argument("--no-pipeline", action="store_true", help="skip the pipeline and border figures")
    be.add_argument("--no-peers", action="store_true", help="time fsjax only")
    be.add_argument("--peers", nargs="+", metavar="NAME",
                    help="only these peers: torch-eager torch-compile torch-bf16-autocast onnxruntime")
    be.add_argument("--max-pixels", type=_positive, help="skip inference cases with batch*size^2 above this")
    be.add_argument("--json", action="store_true", help="print one JSON object (progress on stderr)")
    be.set_defaults(run=cmd_bench)

    ex = commands.add_parser("export", help="export a checkpoint as StableHLO or ONNX")
    ex.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder")
    ex.add_argument("--format", required=True, choices=("stablehlo", "onnx"), help="artifact format")
    ex.add_argument("--out", required=True, help="output file (.stablehlo / .onnx)")
    ex.add_argument("--batch", type=_positive, default=1, help="batch size baked into the artifact (default 1)")
    ex.add_argument("--dtype", choices=("float32", "bfloat16"), help="compute dtype (default: the checkpoint's)")
    ex.add_argument("--relu6-as-relu", action="store_true",
                    help="write ReLU6 as relu(x) - relu(x - 6) (the paper's TensorRT rewrite)")
    ex.set_defaults(run=cmd_export)

    en = commands.add_parser("eval-nav", help="navigation accuracy of border methods on synthetic scenes")
    en.add_argument("--checkpoint", help="also score this `fsjax train --out` model's masks")
    en.add_argument("--scenes", type=_positive, default=50, help="synthetic test scenes (default 50)")
    en.add_argument("--seed", type=_non_negative, default=0, help="scene seed: the test split of synthetic:?seed=S")
    en.add_argument("--methods", default="vertical,polar,contour", help="comma-separated border methods")
    en.add_argument("--points", default="16,32,64", help="comma-separated points per frame (default 16,32,64)")
    en.add_argument("--width", type=_positive, default=480, help="frame width (default 480)")
    en.add_argument("--height", type=_positive, default=360, help="frame height (default 360)")
    en.add_argument("--batch-size", type=_positive, default=8, help="scenes rendered at once (default 8)")
    en.add_argument("--json", action="store_true", help="print one JSON object")
    en.set_defaults(run=cmd_eval_nav)
    dm = commands.add_parser("demo", help="the whole system on synthetic scenes, no download")
    dm.add_argument("--out", default="fsjax-demo", help="output folder (default fsjax-demo)")
    dm.add_argument("--quick", action="store_true", help="a smaller run, under 2 minutes on 2 CPU cores")
    dm.add_argument("--pretrained", metavar="TFLITE",
                    help=f"ImageNet backbone (default: $FSJAX_PRETRAINED, ./{PRETRAINED_NAME}, "
                         f"~/.cache/fsjax/, else from scratch)")
    dm.add_argument("--seed", type=_non_negative, default=0, help="seed of scenes and training")
    dm.set_defaults(run=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
