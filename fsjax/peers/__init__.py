"""Benchmark peers of fsjax: the same network in PyTorch, ONNX Runtime on fsjax's export,
OpenVINO on the PyTorch export, and the public DeepLab scene-parsing model on TensorFlow Lite.

Imported only by ``fsjax bench``; their packages come with the bench extra
(``pip install "fsjax[bench]"``). :func:`load_peers` returns the :class:`fsjax.bench.Peer`
objects whose packages are installed and a note for each group that is not.
"""

from __future__ import annotations

import importlib

# Each peer module and the names of the peers it gives (``--peers`` picks among these).
PEERS = {"torch_freespace": ("torch-eager", "torch-compile", "torch-bf16-autocast"),
         "onnx_runtime": ("onnxruntime",),
         "openvino_peer": ("openvino-nchw",),
         "deeplab_tflite": ("deeplabv3-tflite",)}
PEER_NAMES = tuple(name for names in PEERS.values() for name in names)


def load_peers(threads: int, wanted=None, **options) -> tuple[list, list[str]]:
    """(peers, notes): every available peer (only those named in ``wanted`` if given), using
    ``threads`` threads; why others are missing. ``options`` (``peer_model=PATH``) go to every
    peer module, each taking those it uses."""
    peers, notes = [], []
    for module in PEERS:
        try:
            peers += importlib.import_module(f"{__name__}.{module}").peers(threads, **options)
        except ImportError as error:
            notes.append(f"{module}: unavailable ({error}; pip install \"fsjax[bench]\")")
    if wanted is not None:
        peers = [p for p in peers if p.name in wanted]
    return peers, notes
