"""Point files and point intensities: PCL PCD v0.7 files and the blur-factor intensity.

Inputs per frame are points ``(N, 3) float32`` in the robot base frame (REP 103: x forward,
y left, z up, metres), their validity ``(N,) bool`` and one scalar intensity, the frame's blur
factor (variance of the absolute Laplacian, docs/DESIGN.md), so sharper frames weigh more in a costmap.

* Pure JAX (jit/vmap-able): :func:`intensity_from_blur`, :func:`blur_weight`.
* Host side (numpy, files): :func:`write_pcd` / :func:`read_pcd` (read by PCL and Open3D).

ROS 2 messages, bags and the live node are in :mod:`fsjax.ros`; the occupancy grid in
:mod:`fsjax.grid`.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.errors import FsjaxError

# ----------------------------------------------------------------------------- intensity


def intensity_from_blur(blur: jax.Array, scale: float = 1.0) -> jax.Array:
    """Point intensity from a frame's blur factor: ``blur * scale``.

    Args:
      blur: ``() or (B,) float32`` blur factor (variance of |Laplacian|, from preprocess).
      scale: configurable factor, so intensities land in the range a costmap expects.
    Returns:
      same shape, float32.
    """
    return jnp.asarray(blur, jnp.float32) * jnp.float32(scale)


def blur_weight(blur: jax.Array, reference: float) -> jax.Array:
    """Blur factor normalised to a frame weight in [0, 1]: ``clip(blur / reference, 0, 1)``.

    ``reference`` is the blur factor of a frame considered fully sharp; sharper frames count
    fully, blurrier ones proportionally less.

    Args:
      blur: ``() or (B,) float32``.
      reference: positive float.
    Returns:
      same shape, float32 in [0, 1].
    """
    if not reference > 0:
        raise FsjaxError(f"blur_weight: 'reference' must be positive, got {reference!r}")
    return jnp.clip(jnp.asarray(blur, jnp.float32) / jnp.float32(reference), 0.0, 1.0)


# ----------------------------------------------------------------------------- PCD files

FIELDS = ("x", "y", "z", "intensity")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8",
              ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def pcd_header(num_points: int, binary: bool = True) -> str:
    """The PCL v0.7 header (as ``pcl::PCDWriter`` writes it) for fields x y z intensity."""
    return ("# .PCD v0.7 - Point Cloud Data file format\n"
            "VERSION 0.7\n"
            "FIELDS x y z intensity\n"
            "SIZE 4 4 4 4\n"
            "TYPE F F F F\n"
            "COUNT 1 1 1 1\n"
            f"WIDTH {num_points}\n"
            "HEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {num_points}\n"
            f"DATA {'binary' if binary else 'ascii'}\n")


def valid_rows(points, intensity, valid, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The valid rows: ``(M, 3) float32`` points and ``(M,) float32`` intensities."""
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise FsjaxError(f"{where}: points must have shape (N, 3), got {points.shape}")
    n = points.shape[0]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n,):
        raise FsjaxError(f"{where}: valid must have shape ({n},), got {valid.shape}")
    intensity = np.asarray(intensity, np.float32)
    if intensity.ndim == 0:
        intensity = np.full(n, intensity, np.float32)
    if intensity.shape != (n,):
        raise FsjaxError(f"{where}: intensity must be a scalar or have shape ({n},), "
                         f"got {intensity.shape}")
    return points[valid], intensity[valid]


def xyzi_records(points: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """``(M,)`` little-endian records of 4 float32 (x, y, z, intensity), 16 bytes each."""
    records = np.empty(points.shape[0], np.dtype([(f, "<f4") for f in FIELDS]))
    records["x"], records["y"], records["z"] = points.T
    records["intensity"] = intensity
    return records


def write_pcd(path, points, intensity, valid=None, binary: bool = True) -> int:
    """Write the valid points to a PCL v0.7 PCD file (fields x y z intensity, float32).

    Args:
      path: output file.
      points: ``(N, 3) float32`` metres.
      intensity: ``() or (N,) float32`` (the frame's blur factor).
      valid: ``(N,) bool`` or None (all valid); only valid points are written.
      binary: ``DATA binary`` (packed little-endian) if True, else ``DATA ascii``.
    Returns:
      the number of points written.
    """
    path = Path(path)
    points, intensity = valid_rows(points, intensity, valid, str(path))
    records = xyzi_records(points, intensity)
    header = pcd_header(len(records), binary).encode("ascii")
    if binary:
        body = records.tobytes()
    else:
        # 9 significant digits round-trip float32 exactly.
        rows = np.stack([points[:, 0], points[:, 1], points[:, 2], intensity], axis=1)
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows).encode("ascii")
    try:
        path.write_bytes(header + body)
    except OSError as e:
        raise FsjaxError(f"{path}: cannot write PCD file ({e.strerror})") from None
    return len(records)


def _parse_pcd_header(raw: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    """Header entries (keyword -> values) and the byte offset where the data starts."""
    header: dict[str, list[str]] = {}
    offset = 0
    while offset < len(raw):
        end = raw.find(b"\n", offset)
        end = len(raw) if end < 0 else end
        line = raw[offset:end].decode("ascii", "replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset
    raise FsjaxError(f"{path}: not a PCD file (no DATA line in the header)")


def read_pcd(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PCD file (``DATA ascii`` or ``binary``) with at least fields x y z.

    Args:
      path: a ``.pcd`` file.
    Returns:
      points ``(M, 3) float32`` and intensity ``(M,) float32`` (zeros if the file has no
      ``intensity`` field).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise FsjaxError(f"{path}: cannot read PCD file ({e.strerror})") from None
    header, offset = _parse_pcd_header(raw, path)
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        num_points = int(header["POINTS"][0])
        data = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        raise FsjaxError(f"{path}: malformed PCD header ({e!r})") from None
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise FsjaxError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    missing = [f for f in ("x", "y", "z") if f not in names]
    if missing:
        raise FsjaxError(f"{path}: PCD file has no field(s) {', '.join(missing)}")

    if data == "ascii":
        columns = sum(counts)
        text = raw[offset:].decode("ascii", "replace").split()
        if len(text) < num_points * columns:
            raise FsjaxError(f"{path}: PCD data truncated ({len(text)} values, expected "
                             f"{num_points * columns})")
        table = np.asarray(text[:num_points * columns], np.float64).reshape(num_points, columns)
        starts = np.cumsum([0] + counts[:-1])
        column = {name: table[:, start] for name, start in zip(names, starts)}
    elif data == "binary":
        try:
            dtype = np.dtype([(name, _PCD_TYPES[(t.upper(), s)], (c,))
                              for name, t, s, c in zip(names, types, sizes, counts)])
        except KeyError:
            raise FsjaxError(f"{path}: unsupported PCD TYPE/SIZE {types}/{sizes}") from None
        if len(raw) - offset < num_points * dtype.itemsize:
            raise FsjaxError(f"{path}: PCD data truncated ({len(raw) - offset} bytes, expected "
                             f"{num_points * dtype.itemsize})")
        records = np.frombuffer(raw, dtype, count=num_points, offset=offset)
        column = {name: records[name][:, 0] for name in names}
    else:
        raise FsjaxError(f"{path}: PCD 'DATA {data}' is not supported (use ascii or binary)")

    points = np.stack([column["x"], column["y"], column["z"]], axis=1).astype(np.float32)
    intensity = column.get("intensity", np.zeros(num_points)).astype(np.float32)
    return points, intensity
