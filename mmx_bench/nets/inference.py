"""Inference-time rewrites of the networks: equivalent, faster copies for benchmarks and the robot.

At batch 1 on a CPU these networks are small enough that per-operator overhead, not
arithmetic, sets the latency: MMEN's main gate alone is 4 extractors x 3 layers of
conv + BatchNorm + ReLU (+ pool), each a separate dispatch. :func:`optimize_for_inference`
returns a copy that computes the same function with fewer, cheaper calls:

- ``fold_bn``: BatchNorm (eval statistics) folded into the preceding conv's weight and bias.
- ``presample``: a 1x1 conv with stride s reads one pixel in s x s; it becomes "pad, slice,
  1x1 conv", and on raw camera pixels the slice happens before the uint8 -> float
  conversion, so the gate never converts the full images it does not read.
- ``group_cameras``: three extractors of one architecture applied to the three cameras
  (MMEN's main gate, the fusion networks' camera experts, Three Cameras) run as one grouped
  conv per layer on the 9 stacked camera channels.
- ``channels_last``: NHWC activations and weights.
- ``onednn``: each conv + ReLU as one oneDNN call with the weight reordered once into
  oneDNN's layout. At batch 1 PyTorch sends small convs to its im2col path, which is slower
  for most of these layers.

The original network is left untouched; ``__init__``, parameter names and checkpoints are
not involved. Every rewrite applies to every network that has the pattern, so benchmark
ratios compare like with like.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mmx_bench.nets.base import RawCameraExtractors, pixels
from mmx_bench.nets.extractors import Extractor
from mmx_bench.nets.fusion import FourSensorFeatures
from mmx_bench.nets.gates import MainGate
from mmx_bench.nets.references import ThreeCameras


@dataclass(frozen=True)
class InferenceOptions:
    fold_bn: bool = True
    presample: bool = True
    group_cameras: bool = True
    channels_last: bool = False
    onednn: bool = True

    def label(self) -> str:
        on = [k for k, v in vars(self).items() if v]
        return "+".join(on) if on else "none"


# Where three same-architecture extractors read the three cameras (module class, attribute).
# MMEN's own camera experts are not here: only one of them runs per sample.
CAMERA_SITES: tuple[tuple[type[nn.Module], str], ...] = (
    (MainGate, "cams"),
    (FourSensorFeatures, "cam_experts"),
    (ThreeCameras, "cam_experts"),
)


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of one conv with the eval-mode BatchNorm after it folded in."""
    w = conv.weight.detach()
    b = conv.bias.detach() if conv.bias is not None else torch.zeros(w.shape[0], dtype=w.dtype)
    if bn is None:
        return w.clone(), b.clone()
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    return w * scale[:, None, None, None], bn.bias.detach() + (b - bn.running_mean) * scale


class FusedLayer(nn.Module):
    """conv (+ folded BN) -> ReLU (-> max-pool), with an optional pad-and-slice for a strided 1x1 conv."""

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None, pool: nn.MaxPool2d | None, presample: bool,
                 groups: int = 1, weight: torch.Tensor | None = None, bias: torch.Tensor | None = None,
                 onednn: bool = False) -> None:
        super().__init__()
        w, b = (weight, bias) if weight is not None else fold_conv_bn(conv, bn)
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = nn.Parameter(b, requires_grad=False)
        self.stride, self.padding, self.groups = tuple(conv.stride), tuple(conv.padding), groups
        self.pool = pool
        # A 1x1 conv with stride s is "pad, keep every s-th row and column, 1x1 conv": the slice
        # can then run on the raw input (see presample_raw), before any conversion.
        self.presampled = presample and tuple(conv.kernel_size) == (1, 1) and self.stride != (1, 1)
        # oneDNN's conv with the ReLU fused in: one call instead of two, and oneDNN for every
        # shape (at batch 1 PyTorch sends small convs to its slower im2col path).
        self.onednn = onednn and _has_onednn_conv()
        self._packed: dict[tuple[int, ...], torch.Tensor] = {}

    def _packed_weight(self, shape: torch.Size, padding: tuple[int, int], stride: tuple[int, int]) -> torch.Tensor:
        """The weight reordered once into oneDNN's preferred layout for this input shape (else every call would)."""
        key = tuple(shape)
        if key not in self._packed:
            self._packed[key] = torch.ops.mkldnn._reorder_convolution_weight(
                self.weight.detach(), list(padding), list(stride), [1, 1], self.groups, list(shape))
        return self._packed[key]

    def presample_raw(self, x: torch.Tensor) -> torch.Tensor:
        ph, pw = self.padding
        return F.pad(x, (pw, pw, ph, ph))[..., :: self.stride[0], :: self.stride[1]]

    def forward(self, x: torch.Tensor, already_sampled: bool = False) -> torch.Tensor:
        stride, padding = self.stride, self.padding
        if self.presampled:
            x = x if already_sampled else self.presample_raw(x)
            stride, padding = (1, 1), (0, 0)
        if self.onednn and x.device.type == "cpu" and x.dtype == self.weight.dtype:
            w = self._packed_weight(x.shape, padding, stride)
            x = torch.ops.mkldnn._convolution_pointwise(x, w, self.bias, list(padding), list(stride), [1, 1],
                                                        self.groups, "relu", [], "")
        else:
            x = F.relu_(F.conv2d(x, self.weight, self.bias, stride, padding, groups=self.groups))
        return self.pool(x) if self.pool is not None else x


def _has_onednn_conv() -> bool:
    ops = torch.ops.mkldnn
    return torch.backends.mkldnn.is_available() and all(
        hasattr(ops, op) for op in ("_convolution_pointwise", "_reorder_convolution_weight"))


class FusedExtractor(nn.Module):
    """One :class:`Extractor`, or ``k`` of one architecture run as grouped convs, BN folded.

    Input ``[B, k * C, H, W]`` float (the k inputs stacked on channels); output ``[B, out_dim]``
    for k = 1, ``[B, k, out_dim]`` for k > 1 (each extractor's flattened output, in order).
    """

    def __init__(self, extractors: list[Extractor], opts: InferenceOptions) -> None:
        super().__init__()
        k = len(extractors)
        specs = {ex.spec for ex in extractors}
        if len(specs) != 1:
            raise ValueError(f"grouping needs one architecture, got {sorted(s.name for s in specs)}")
        if k > 1 and extractors[0].linear is not None:
            raise ValueError(f"{extractors[0].spec.name}: grouping an extractor with a final linear layer")
        bodies = [_conv_bn_pool(ex) for ex in extractors]
        layers = []
        for i, (conv, bn, pool) in enumerate(bodies[0]):
            if opts.fold_bn:
                folded = [fold_conv_bn(body[i][0], body[i][1]) for body in bodies]
                w, b = torch.cat([f[0] for f in folded]), torch.cat([f[1] for f in folded])
                layers.append(FusedLayer(conv, None, pool, opts.presample, groups=k, weight=w, bias=b,
                                         onednn=opts.onednn))
            else:
                if k > 1:
                    raise ValueError("group_cameras needs fold_bn")
                layers.append(_Unfolded(conv, bn, pool))
        self.layers = nn.ModuleList(layers)
        self.k = k
        self.channels_last = opts.channels_last
        self.linear = copy.deepcopy(extractors[0].linear) if k == 1 else None
        if self.channels_last:
            for layer in self.layers:
                if isinstance(layer, FusedLayer):
                    layer.weight.data = layer.weight.data.contiguous(memory_format=torch.channels_last)

    @property
    def presampled(self) -> bool:
        first = self.layers[0]
        return isinstance(first, FusedLayer) and first.presampled

    def forward(self, x: torch.Tensor, already_sampled: bool = False) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        for i, layer in enumerate(self.layers):
            x = layer(x, already_sampled) if i == 0 and isinstance(layer, FusedLayer) else layer(x)
        x = x.contiguous()  # flatten in (C, H, W) order, as the eager extractor does
        if self.k > 1:
            return x.view(x.shape[0], self.k, -1)
        x = x.flatten(1)
        return self.linear(x) if self.linear is not None else x


class _Unfolded(nn.Module):
    """conv -> BN -> ReLU (-> pool) as eager runs it (the ``fold_bn=False`` ablation)."""

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d, pool: nn.MaxPool2d | None) -> None:
        super().__init__()
        self.conv, self.bn, self.pool = conv, bn, pool

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu_(self.bn(self.conv(x)))
        return self.pool(x) if self.pool is not None else x


class GroupedCameras(RawCameraExtractors):
    """Three camera extractors as one grouped extractor on the raw ``uint8 [B, 3, 3, H, W]`` cams.

    Where the first layer is a strided 1x1 conv (the main gate's camera extractor reads one
    pixel in 10 x 10), only the pixels it reads are converted to float.
    """

    def __init__(self, extractors: list[Extractor], opts: InferenceOptions) -> None:
        super().__init__()
        self.fused = FusedExtractor(list(extractors), opts)

    def forward(self, cams: torch.Tensor) -> torch.Tensor:
        x = cams.flatten(1, 2)  # [B, 9, H, W], camera-major: group i = camera i
        if self.fused.presampled:
            x = self.fused.layers[0].presample_raw(x)
            return self.fused(pixels(x), already_sampled=True)
        return self.fused(pixels(x))


def _conv_bn_pool(ex: Extractor) -> list[tuple[nn.Conv2d, nn.BatchNorm2d, nn.MaxPool2d | None]]:
    """The (conv, BN, pool) of each appendix row, from the extractor's Sequential body."""
    mods = list(ex.body)
    out = []
    i = 0
    while i < len(mods):
        conv, bn, relu = mods[i : i + 3]
        if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and isinstance(relu, nn.ReLU)):
            raise ValueError(f"{ex.spec.name}: unexpected layer order at {i}: {mods[i : i + 3]}")
        i += 3
        pool = None
        if i < len(mods) and isinstance(mods[i], nn.MaxPool2d):
            pool = mods[i]
            i += 1
        out.append((conv, bn, pool))
    return out


def optimize_for_inference(net: nn.Module, opts: InferenceOptions | None = None) -> nn.Module:
    """An eval-mode copy of ``net`` computing the same outputs with fewer, fused operators.

    The copy keeps ``net``'s class and forward code (routing included); only its extractors
    are replaced. It is for inference only: its parameters do not train.
    """
    opts = opts or InferenceOptions()
    out = copy.deepcopy(net).eval()
    for p in out.parameters():
        p.requires_grad_(False)
    if opts.group_cameras:
        for mod in list(out.modules()):
            for cls, attr in CAMERA_SITES:
                if isinstance(mod, cls) and isinstance(getattr(mod, attr), nn.ModuleList):
                    setattr(mod, attr, GroupedCameras(list(getattr(mod, attr)), opts))
    _replace_extractors(out, opts)
    return out


def _replace_extractors(module: nn.Module, opts: InferenceOptions) -> None:
    for name, child in module.named_children():
        if isinstance(child, Extractor):
            setattr(module, name, FusedExtractor([child], opts))
        elif not isinstance(child, FusedExtractor):
            _replace_extractors(child, opts)
