"""FreespaceNet in PyTorch (CPU), layer for layer as fsjax/model.py: the benchmark peer.

Benchmark-only (torch is the optional ``bench`` extra, never a runtime dependency of fsjax).
Module names mirror the Flax parameter tree (``backbone.block_3.depthwise.conv.weight`` ...)
so :func:`load_fsjax` copies fsjax variables in and both networks compute the same function;
tests/test_bench.py checks that on random weights.

Layout NCHW. "SAME" padding as TensorFlow/XLA (a stride-2 3x3 conv on an even input pads
0 before, 1 after); the 8x8/4 transposed conv equals ``lax.conv_transpose(..., "SAME")``
with the kernel flipped (torch's transposed conv is the gradient form).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError
from fsjax.model import BN_EPSILON, FEATURE_BLOCKS, block_settings
from fsjax.ops import same_padding


class SameConv2d(nn.Conv2d):
    """``nn.Conv2d`` with TensorFlow "SAME" padding computed from the input size."""

    def forward(self, x):
        (kh, kw), (s, _), (d, _) = self.kernel_size, self.stride, self.dilation
        top, bottom = same_padding(x.shape[2], kh, s, d)
        left, right = same_padding(x.shape[3], kw, s, d)
        if top == bottom and left == right:  # symmetric: let the conv pad (no copy)
            return F.conv2d(x, self.weight, self.bias, self.stride, (top, left), self.dilation, self.groups)
        x = F.pad(x, (left, right, top, bottom))
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


class ConvBN(nn.Module):
    """Conv (no bias) + batch norm + optional ReLU6; depthwise when ``groups`` = channels."""

    def __init__(self, c_in, c_out, kernel=1, stride=1, groups=1, activation=True):
        super().__init__()
        self.conv = SameConv2d(c_in, c_out, kernel, stride, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=BN_EPSILON)
        self.activation = activation

    def forward(self, x):
        x = self.bn(self.conv(x))
        return F.relu6(x) if self.activation else x


class InvertedResidual(nn.Module):
    def __init__(self, c_in, expansion, c_out, stride):
        super().__init__()
        hidden = c_in * expansion
        self.expand = ConvBN(c_in, hidden) if expansion != 1 else None
        self.depthwise = ConvBN(hidden, hidden, 3, stride, groups=hidden)
        self.project = ConvBN(hidden, c_out, activation=False)
        self.residual = stride == 1 and c_in == c_out

    def forward(self, x):
        h = self.expand(x) if self.expand is not None else x
        h = self.project(self.depthwise(h))
        return h + x if self.residual else h


class Backbone(nn.Module):
    """MobileNetV2 stem + the first 13 inverted residuals."""

    def __init__(self):
        super().__init__()
        self.stem = ConvBN(3, 32, 3, 2)
        c_in = 32
        for i, (expansion, filters, stride) in enumerate(block_settings(FEATURE_BLOCKS)):
            self.add_module(f"block_{i}", InvertedResidual(c_in, expansion, filters, stride))
            c_in = filters

    def forward(self, x):
        x = self.stem(x)
        for i in range(FEATURE_BLOCKS):
            x = getattr(self, f"block_{i}")(x)
        return x


class AtrousPyramid(nn.Module):
    def __init__(self, c_in=256, features=256, rates=(1, 2, 4)):
        super().__init__()
        self.rates = rates
        self.branch_1x1 = SameConv2d(c_in, features, 1)
        for rate in rates:
            self.add_module(f"branch_d{rate}", SameConv2d(c_in, features, 3, dilation=rate))
        self.fuse = SameConv2d(features * (1 + len(rates)), features, 1)

    def forward(self, x):
        branches = [F.relu(self.branch_1x1(x))]
        branches += [F.relu(getattr(self, f"branch_d{r}")(x)) for r in self.rates]
        return F.relu(self.fuse(torch.cat(branches, dim=1)))


def upsample4(c_in, c_out):
    """8x8 stride-4 transposed conv, output 4x the input (the "SAME" rule: padding 2)."""
    return nn.ConvTranspose2d(c_in, c_out, 8, stride=4, padding=2)


class FreespaceNetTorch(nn.Module):
    """``image (B,3,S,S)``, ``aux (B,3,S/2,S/2)`` in [-1, 1] -> logits ``(B,2,S,S)``."""

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        config.require_full_size("the PyTorch transcription")
        if not config.is_paper_decoder:
            raise FsjaxError(f"the PyTorch transcription has the paper's decoder only, not decoder "
                             f"{config.decoder!r} with feature_upsample {config.feature_upsample!r}")
        self.config = config
        self.backbone = Backbone()
        self.head_block_0 = InvertedResidual(96, 6, 160, 1)
        self.head_block_1 = InvertedResidual(160, 6, 160, 1)
        self.head_conv = ConvBN(160, 256)
        self.pyramid = AtrousPyramid() if config.pyramid else None
        self.upsample_features = upsample4(256, 256)
        if config.aux:
            self.aux_conv = SameConv2d(3, 128, 3, 2)
            self.aux_project = SameConv2d(128, 128, 1)
        self.decoder_conv = SameConv2d(384 if config.aux else 256, 256, 3)
        self.classifier = SameConv2d(256, 2, 1)
        self.upsample_logits = upsample4(2, 2)

    def forward(self, image, aux=None):
        x = self.head_conv(self.head_block_1(self.head_block_0(self.backbone(image))))
        if self.pyramid is not None:
            x = self.pyramid(x)
        x = self.upsample_features(x)
        if self.config.aux:
            a = F.relu(self.aux_project(F.relu(self.aux_conv(aux))))
            x = torch.cat([x, a], dim=1)
        x = self.classifier(F.relu(self.decoder_conv(x)))
        return self.upsample_logits(x)


def _flatten(tree, prefix=()):
    for key, value in tree.items():
        if isinstance(value, dict) or hasattr(value, "items"):
            yield from _flatten(value, prefix + (key,))
        else:
            yield prefix + (key,), np.asarray(value, np.float32)


def load_fsjax(net: FreespaceNetTorch, variables) -> FreespaceNetTorch:
    """Copy fsjax ``{'params', 'batch_stats'}`` into ``net`` (in place); every tensor must match."""
    flax = {("params",) + k: v for k, v in _flatten(variables["params"])}
    flax.update({("batch_stats",) + k: v for k, v in _flatten(variables["batch_stats"])})
    modules = dict(net.named_modules())
    state = {}
    for name, tensor in net.state_dict().items():
        *path, leaf = name.split(".")
        module = modules[".".join(path)]
        if leaf == "num_batches_tracked":
            state[name] = tensor
            continue
        if isinstance(module, nn.BatchNorm2d):
            collection, flax_leaf = {"weight": ("params", "scale"), "bias": ("params", "bias"),
                                     "running_mean": ("batch_stats", "mean"),
                                     "running_var": ("batch_stats", "var")}[leaf]
        else:
            collection, flax_leaf = "params", {"weight": "kernel", "bias": "bias"}[leaf]
        value = flax.pop((collection, *path, flax_leaf))
        if leaf == "weight" and isinstance(module, nn.ConvTranspose2d):
            value = value[::-1, ::-1].transpose(2, 3, 0, 1)  # HWIO, flipped -> (in, out, kh, kw)
        elif leaf == "weight" and isinstance(module, nn.Conv2d):
            value = value.transpose(3, 2, 0, 1)  # HWIO -> OIHW (depthwise (3,3,1,C) -> (C,1,3,3))
        if tuple(value.shape) != tuple(tensor.shape):
            raise ValueError(f"{name}: fsjax shape {value.shape} != torch shape {tuple(tensor.shape)}")
        state[name] = torch.from_numpy(np.array(value, np.float32))  # a writable copy
    if flax:
        raise ValueError(f"fsjax variables not used: {sorted('/'.join(k) for k in flax)[:5]}")
    net.load_state_dict(state)
    return net


def from_fsjax(config: ModelConfig, variables) -> FreespaceNetTorch:
    """A :class:`FreespaceNetTorch` in eval mode holding fsjax ``variables``."""
    return load_fsjax(FreespaceNetTorch(config), variables).eval()


def to_nchw(array) -> torch.Tensor:
    """``(B, H, W, C)`` array -> contiguous ``(B, C, H, W)`` float32 tensor."""
    return torch.from_numpy(np.array(np.asarray(array, np.float32).transpose(0, 3, 1, 2), order="C"))


def count_params(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def segmentation_loss(logits, labels):
    """fsjax's default "bce" loss: binary cross-entropy of the softmax vs one-hot (Keras eps)."""
    p = torch.softmax(logits, dim=1).clamp(1e-7, 1 - 1e-7)
    one_hot = F.one_hot(labels.long(), 2).permute(0, 3, 1, 2).float()
    return -(one_hot * torch.log(p) + (1 - one_hot) * torch.log(1 - p)).mean()


# --------------------------------------------------------------------------- benchmark peers

def _inference(mode: str):
    """Peer ``make`` for a forward pass: mode "eager", "compile" or "bf16" (eager under
    bfloat16 autocast)."""

    def make(config: ModelConfig, variables, batch: int):
        from fsjax.bench import random_inputs

        net = from_fsjax(config, variables)
        image, aux = random_inputs(config, batch)
        image, aux = to_nchw(image), (to_nchw(aux) if aux is not None else None)
        forward = torch.compile(net) if mode == "compile" else net

        def run():
            with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=mode == "bf16"):
                return forward(image, aux)

        return run

    return make


def _train_make(config: ModelConfig, variables, batch: int):
    """Peer ``make`` for one eager training step: Adam, the same loss, batch-norm in train mode."""
    from fsjax.bench import random_inputs

    net = load_fsjax(FreespaceNetTorch(config), variables).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=6e-4)
    image, aux = random_inputs(config, batch)
    image, aux = to_nchw(image), (to_nchw(aux) if aux is not None else None)
    labels = torch.randint(0, 2, (batch, config.size, config.size))
    return lambda: train_step(net, optimizer, image, aux, labels)


def train_step(net: FreespaceNetTorch, optimizer, image, aux, labels) -> tuple[torch.Tensor, torch.Tensor]:
    """One eager training step, as fsjax's: the loss and the gradient's global norm (both
    before the update; fsjax's step reports the same two), then the optimizer's update."""
    optimizer.zero_grad(set_to_none=True)
    loss = segmentation_loss(net(image, aux), labels)
    loss.backward()
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in net.parameters()]))
    optimizer.step()
    return loss.detach(), norm


def peers(threads: int, **_options):
    """The PyTorch peers, with torch using ``threads`` intra-op threads."""
    from fsjax.bench import Peer

    torch.set_num_threads(threads)
    return [Peer("torch-eager", "inference", "float32", _inference("eager")),
            Peer("torch-compile", "inference", "float32", _inference("compile")),
            Peer("torch-bf16-autocast", "inference", "bfloat16", _inference("bf16")),
            Peer("torch-eager", "train", "float32", _train_make)]
