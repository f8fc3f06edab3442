"""The teacher network: a TensorFlow Lite scene-parsing graph run on one frame (host side).

The graph takes the whole frame squashed to its square input (``(1, S, S, 3)``, area filter,
[0, 255] scaled to [-1, 1] and quantized as the input tensor says) and ends in ``ARG_MAX`` over
class logits. Its class map is resized back to the frame by nearest neighbour. The logits are
read from the graph's intermediate tensors (``experimental_preserve_all_tensors``) where the
file has them: the input of ``ARG_MAX``, or, when that is a ``RESIZE_BILINEAR`` of them, the
smaller map before it (16x fewer values to put through a softmax), resampled to the frame
bilinearly along the same geometry as the graph's own resize.

Needs ``ai-edge-litert`` (``pip install "fsjax[teacher]"``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from fsjax.errors import FsjaxError

INSTALL = 'pip install "fsjax[teacher]"'


@dataclasses.dataclass(frozen=True)
class Graph:
    """What is read of a teacher file: tensor indices and the logits' geometry.

    Attributes:
      input: the ``(1, S, S, 3)`` image input tensor.
      argmax: the class-map output tensor (``ARG_MAX``, ``(1, S, S)``).
      logits: the logits tensor (``(1, h, w, C)``) the class map is the argmax of, directly or
        through a bilinear resize; None when the file has none.
      classes: ``C``, the number of classes.
      align_corners, half_pixel_centers: the options of the resize from ``logits`` to the
        input size (both False when ``logits`` is the argmax's own input).
    """

    input: int
    argmax: int
    logits: Optional[int]
    classes: int
    align_corners: bool = False
    half_pixel_centers: bool = False


def read_graph(data: bytes, where: str) -> Graph:
    """The :class:`Graph` of a TensorFlow Lite file's bytes; FsjaxError (naming ``where``) when
    it is not one, or has no single image input and ``ARG_MAX`` class-map output."""
    import tflite

    try:
        if len(data) < 8 or data[4:8] != b"TFL3":
            raise ValueError("no TFL3 identifier")
        model = tflite.Model.GetRootAs(data, 0)
        graph = model.Subgraphs(0)
        ops = [graph.Operators(k) for k in range(graph.OperatorsLength())]
        codes = [max(model.OperatorCodes(op.OpcodeIndex()).BuiltinCode(),
                     model.OperatorCodes(op.OpcodeIndex()).DeprecatedBuiltinCode()) for op in ops]
        inputs = [graph.Inputs(i) for i in range(graph.InputsLength())]
        outputs = [graph.Outputs(i) for i in range(graph.OutputsLength())]
    except Exception as error:  # a damaged flatbuffer raises anything from struct to IndexError
        raise FsjaxError(f"{where}: not a TensorFlow Lite model ({error})") from None
    argmax = [op for op, code in zip(ops, codes) if code == tflite.BuiltinOperator.ARG_MAX
              and op.Outputs(0) in outputs]
    shape = graph.Tensors(inputs[0]).ShapeAsNumpy().tolist() if len(inputs) == 1 else None
    if len(argmax) != 1 or shape is None or len(shape) != 4 or shape[0] != 1 or shape[3] != 3:
        raise FsjaxError(f"{where}: expected a scene-parsing model with one (1, H, W, 3) image "
                         f"input and an ARG_MAX class-map output")
    scores = argmax[0].Inputs(0)
    classes = int(graph.Tensors(scores).ShapeAsNumpy()[-1])
    producer = [(op, code) for op, code in zip(ops, codes) if op.Outputs(0) == scores]
    if producer and producer[0][1] == tflite.BuiltinOperator.RESIZE_BILINEAR:
        op = producer[0][0]
        options = tflite.ResizeBilinearOptions()
        table = op.BuiltinOptions()
        options.Init(table.Bytes, table.Pos)
        return Graph(inputs[0], argmax[0].Outputs(0), op.Inputs(0), classes,
                     bool(options.AlignCorners()), bool(options.HalfPixelCenters()))
    return Graph(inputs[0], argmax[0].Outputs(0), scores, classes)


class Teacher:
    """A teacher file with its interpreter: :meth:`predict` a frame's class map and logits.

    Attributes:
      model: the :class:`ModelFile`.
      graph: its :class:`Graph`.
      input_size: ``(S, S)``, the graph's input size.
    """

    def __init__(self, model: ModelFile, interpreter):
        self.model = model
        self.graph = graph = model.graph
        self._interpreter = interpreter
        details = {d["index"]: d for d in interpreter.get_tensor_details()}
        self.input_size = tuple(int(v) for v in details[graph.input]["shape"][1:3])
        scale, zero_point = details[graph.input]["quantization"]
        dtype = details[graph.input]["dtype"]
        normalized = (np.arange(256, dtype=np.float64) - 127.5) / 127.5
        if scale:
            info = np.iinfo(dtype)
            normalized = np.clip(np.round(normalized / scale + zero_point), info.min, info.max)
        self._input_table = normalized.astype(dtype)
        self._logits_quantization = (details[graph.logits]["quantization"]
                                     if graph.logits is not None else None)

    def predict(self, frame: np.ndarray) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """Run the graph on one frame.

        Args:
          frame: ``(H, W, 3) uint8`` RGB.

        Returns:
          ``(classes (H, W) int32`` at the frame's size, ``logits (h, w, C) float32`` on the
          graph's logits grid, or None when the file has none).
        """
        height, width = frame.shape[:2]
        size = self.input_size
        square = cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        self._interpreter.set_tensor(self.graph.input, self._input_table[square][None])
        self._interpreter.invoke()
        classes = self._interpreter.get_tensor(self.graph.argmax)[0].astype(np.int32)
        classes = cv2.resize(classes, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
        if self.graph.logits is None:
            return classes, None
        raw = self._interpreter.get_tensor(self.graph.logits)[0]
        scale, zero_point = self._logits_quantization
        logits = (raw.astype(np.float32) - zero_point) * scale if scale else raw.astype(np.float32)
        return classes, logits

    def to_frame(self, values: np.ndarray, frame_size: tuple[int, int]) -> np.ndarray:
        """Values on the logits grid, resampled bilinearly to the frame.

        Args:
          values: ``(h, w, K) float32``, K <= 4 (e.g. class-group probabilities).
          frame_size: ``(H, W)``.

        Returns:
          ``(H, W, K) float32``.
        """
        matrix = frame_to_grid(frame_size, self.input_size, values.shape[:2], self.graph)
        height, width = frame_size
        out = cv2.warpAffine(values, matrix, (width, height),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(height, width, values.shape[-1])


def frame_to_grid(frame_size: tuple[int, int], input_size: tuple[int, int],
                  grid_size: tuple[int, int], graph: Graph) -> np.ndarray:
    """``(2, 3) float64``: the affine map from frame pixel ``(x, y)`` to logits-grid coordinates.

    Frame to input is the squash (pixel centres at ``(i + 0.5) * S / H - 0.5``); input to grid
    is the graph's resize run backwards (TensorFlow's rules: ``align_corners`` maps corner
    pixels onto each other, ``half_pixel_centers`` maps centres, neither maps ``u`` to
    ``u * h / S``).
    """
    rows = []
    for axis in (1, 0):  # x, then y
        frame, square, grid = frame_size[axis], input_size[axis], grid_size[axis]
        scale_in, shift_in = square / frame, 0.5 * square / frame - 0.5
        if graph.align_corners and square > 1:
            scale_out, shift_out = (grid - 1) / (square - 1), 0.0
        elif graph.half_pixel_centers:
            scale_out, shift_out = grid / square, 0.5 * grid / square - 0.5
        else:
            scale_out, shift_out = grid / square, 0.0
        row = [0.0, 0.0, scale_out * shift_in + shift_out]
        row[1 - axis] = scale_out * scale_in
        rows.append(row)
    return np.array(rows, np.float64)


@dataclasses.dataclass(frozen=True, eq=False)
class ModelFile:
    """A teacher file read and checked, its interpreter not yet built.

    Attributes:
      path: where it was read.
      data: its bytes.
      sha256: their hex digest (what labels are cached by).
      graph: its :class:`Graph`.
    """

    path: Path
    data: bytes
    sha256: str
    graph: Graph


def read_model(path: str | Path, field: str = "teacher: option 'model'") -> ModelFile:
    """Read and check a teacher file; FsjaxError naming ``field`` when it is missing,
    unreadable, or not a TensorFlow Lite scene-parsing model."""
    path = Path(path).expanduser()
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FsjaxError(f"{field}: {str(path)!r} not found") from None
    except IsADirectoryError:
        raise FsjaxError(f"{field}: {str(path)!r} is a folder, not a .tflite file") from None
    except OSError as error:
        raise FsjaxError(f"{field}: cannot read {str(path)!r} ({error.strerror})") from None
    graph = read_graph(data, f"{field}: {str(path)!r}")
    return ModelFile(path, data, hashlib.sha256(data).hexdigest(), graph)


def open_teacher(model: ModelFile, field: str = "teacher: option 'model'") -> Teacher:
    """The interpreter for a :class:`ModelFile`, ready to :meth:`Teacher.predict`.

    Raises:
      FsjaxError: naming ``field``: the interpreter (``ai-edge-litert``) is not installed, or
        cannot load the file.
    """
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as error:
        raise FsjaxError(f"{field}: the teacher needs the TFLite interpreter ai-edge-litert: "
                         f"{INSTALL} ({error})") from None
    import warnings

    with warnings.catch_warnings():  # its note that keeping every tensor costs memory
        warnings.simplefilter("ignore", UserWarning)
        try:
            interpreter = Interpreter(model_content=model.data,
                                      experimental_preserve_all_tensors=True,
                                      num_threads=os.cpu_count() or 1)
            interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as error:
            raise FsjaxError(f"{field}: {str(model.path)!r}: the TFLite interpreter cannot "
                             f"load it ({str(error).splitlines()[0]})") from None
    return Teacher(model, interpreter)
