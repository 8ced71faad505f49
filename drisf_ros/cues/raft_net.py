"""The RAFT network (Teed & Deng, ECCV 2020); ``raft`` loads the authors' checkpoints into it and
wraps it as a flow provider.

The network is written here from the RAFT paper and the checkpoints' parameter names, so that
each checkpoint loads with ``strict=True``:

- feature encoder ``fnet`` and context encoder ``cnet``: a 7x7 stride-2 convolution and three
  residual stages (strides 1, 2, 2) to 1/8 resolution, then a 1x1 projection. The full model
  uses two-conv residual blocks (widths 64, 96, 128; 256 output channels; instance norm in
  ``fnet``, batch norm in ``cnet``); the small model uses bottleneck blocks (widths 32, 64, 96;
  128 feature channels; ``cnet`` without normalisation);
- the context output splits into the GRU's initial hidden state (tanh) and its constant input
  (ReLU): 128 + 128 channels (full), 96 + 64 (small);
- an all-pairs correlation volume (dot products of the 1/8-resolution features / sqrt(C)),
  average-pooled over the second image's axes into a 4-level pyramid, and a lookup of the
  (2r + 1)^2 values around the current match at every level (bilinear, zero outside), r = 4
  (full) or 3 (small);
- the motion encoder (correlation and flow branches merged, the flow appended), a ConvGRU
  (full: separable 1x5 then 5x1 gates; small: 3x3 gates), and the flow head predicting a residual
  flow at 1/8 resolution each iteration;
- upsampling to full resolution: full model, a convex combination of the 3x3 coarse neighbours
  with weights from the learned mask head (softmax over the 9 neighbours for each of the 8x8
  sub-pixels); small model, bilinear upsampling of 8x the flow.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

CORR_LEVELS = 4
DEFAULT_ITERATIONS = 12


# --------------------------------------------------------------------------- building blocks


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == 'instance':
        return nn.InstanceNorm2d(channels)
    if kind == 'batch':
        return nn.BatchNorm2d(channels)
    return nn.Identity()


class _ResidualBlock(nn.Module):
    """Two 3x3 conv + norm + ReLU, plus the input (1x1 conv + norm when strided); ReLU of the sum."""

    def __init__(self, cin: int, cout: int, norm: str, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1 = _norm(norm, cout)
        self.norm2 = _norm(norm, cout)
        self.downsample: nn.Module | None = None
        if stride != 1:
            # The same norm module is registered twice (as in the checkpoints' names).
            self.norm3 = _norm(norm, cout)
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(skip + y)


class _BottleneckBlock(nn.Module):
    """1x1 (to a quarter width), 3x3 (strided), 1x1 back, each + norm + ReLU; plus the input; ReLU."""

    def __init__(self, cin: int, cout: int, norm: str, stride: int) -> None:
        super().__init__()
        mid = cout // 4
        self.conv1 = nn.Conv2d(cin, mid, 1)
        self.conv2 = nn.Conv2d(mid, mid, 3, stride=stride, padding=1)
        self.conv3 = nn.Conv2d(mid, cout, 1)
        self.norm1 = _norm(norm, mid)
        self.norm2 = _norm(norm, mid)
        self.norm3 = _norm(norm, cout)
        self.downsample: nn.Module | None = None
        if stride != 1:
            self.norm4 = _norm(norm, cout)
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), self.norm4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        y = F.relu(self.norm3(self.conv3(y)))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(skip + y)


class _Encoder(nn.Module):
    """(B, 3, H, W) -> (B, out, H/8, W/8): 7x7/2 conv, three 2-block stages (strides 1, 2, 2), 1x1 conv."""

    def __init__(self, block: type[nn.Module], widths: tuple[int, int, int, int], out: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, widths[0], 7, stride=2, padding=3)
        self.norm1 = _norm(norm, widths[0])
        stages = []
        for cin, cout, stride in zip(widths[:-1], widths[1:], (1, 2, 2), strict=True):
            stages.append(nn.Sequential(block(cin, cout, norm, stride), block(cout, cout, norm, 1)))
        self.layer1, self.layer2, self.layer3 = stages
        self.conv2 = nn.Conv2d(widths[-1], out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.norm1(self.conv1(x)))
        return self.conv2(self.layer3(self.layer2(self.layer1(x))))


# --------------------------------------------------------------------------- correlation


def correlation_pyramid(fmap1: torch.Tensor, fmap2: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """All-pairs correlation of (B, C, h, w) features -> ``levels`` maps (B*h*w, 1, h/2^l, w/2^l).

    Row ``b*h*w + y*w + x`` holds the dot products (/ sqrt(C)) of pixel (x, y) of image 1 with
    every pixel of image 2, average-pooled by 2 per level (floor, as trained).
    """
    b, c, h, w = fmap1.shape
    corr = torch.bmm(fmap1.flatten(2).transpose(1, 2), fmap2.flatten(2)).div_(math.sqrt(c))
    pyramid = [corr.view(b * h * w, 1, h, w)]
    for _ in range(levels - 1):
        pyramid.append(F.avg_pool2d(pyramid[-1], 2, stride=2))
    return pyramid


def lookup_correlation(pyramid: list[torch.Tensor], coords: torch.Tensor, radius: int) -> torch.Tensor:
    """Correlation around ``coords`` (B, 2, h, w) (x, y at 1/8 resolution) -> (B, levels*(2r+1)^2, h, w).

    At level l the (2r+1)^2 integer offsets around coords / 2^l are sampled bilinearly, zero
    outside the map. Channel order, as the checkpoints were trained: level, then x offset, then
    y offset (``l*(2r+1)^2 + (dx+r)*(2r+1) + (dy+r)``).
    """
    b, _, h, w = coords.shape
    n = 2 * radius + 1
    offsets = torch.arange(-radius, radius + 1, dtype=coords.dtype, device=coords.device)
    # delta[i, j] = (x offset i, y offset j): grid_sample's output (n, n) is then x-major.
    delta = torch.stack([offsets.view(n, 1).expand(n, n), offsets.view(1, n).expand(n, n)], dim=-1)
    centre = coords.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 2)
    out = []
    for level, corr in enumerate(pyramid):
        size = torch.tensor([corr.shape[-1], corr.shape[-2]], dtype=coords.dtype, device=coords.device)
        # Pixel p = centre / 2^l + delta to grid_sample's align_corners=False frame, (2p + 1) / size - 1
        # (valid for any size, even 1), with one full-size add.
        grid = (centre * (2 / (2**level * size))) + ((2 * delta + 1) / size - 1)
        sampled = F.grid_sample(corr, grid, mode='bilinear', padding_mode='zeros', align_corners=False)
        out.append(sampled.view(b, h, w, n * n))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


# --------------------------------------------------------------------------- update operator


class _MotionEncoder(nn.Module):
    """Correlation and current flow -> motion features (``out`` channels, the last two the flow itself)."""

    def __init__(self, corr_channels: int, corr_widths: tuple[int, ...], flow_widths: tuple[int, int], out: int) -> None:
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, corr_widths[0], 1)
        self.convc2 = nn.Conv2d(corr_widths[0], corr_widths[1], 3, padding=1) if len(corr_widths) > 1 else None
        self.convf1 = nn.Conv2d(2, flow_widths[0], 7, padding=3)
        self.convf2 = nn.Conv2d(flow_widths[0], flow_widths[1], 3, padding=1)
        self.conv = nn.Conv2d(corr_widths[-1] + flow_widths[1], out - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.convc1(corr))
        if self.convc2 is not None:
            c = F.relu(self.convc2(c))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        return torch.cat([F.relu(self.conv(torch.cat([c, f], dim=1))), flow], dim=1)


def _gru_step(h: torch.Tensor, x: torch.Tensor, convz: nn.Conv2d, convr: nn.Conv2d, convq: nn.Conv2d) -> torch.Tensor:
    """One convolutional GRU update of hidden state ``h`` with input ``x``."""
    hx = torch.cat([h, x], dim=1)
    z = torch.sigmoid(convz(hx))
    r = torch.sigmoid(convr(hx))
    q = torch.tanh(convq(torch.cat([r * h, x], dim=1)))
    return (1 - z) * h + z * q


class _ConvGRU(nn.Module):
    """GRU with 3x3 convolutional gates (small model)."""

    def __init__(self, hidden: int, inputs: int) -> None:
        super().__init__()
        self.convz = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return _gru_step(h, x, self.convz, self.convr, self.convq)


class _SepConvGRU(nn.Module):
    """Two GRU updates: 1x5 (horizontal) gates, then 5x1 (vertical) gates (full model)."""

    def __init__(self, hidden: int, inputs: int) -> None:
        super().__init__()
        c = hidden + inputs
        self.convz1 = nn.Conv2d(c, hidden, (1, 5), padding=(0, 2))
        self.convr1 = nn.Conv2d(c, hidden, (1, 5), padding=(0, 2))
        self.convq1 = nn.Conv2d(c, hidden, (1, 5), padding=(0, 2))
        self.convz2 = nn.Conv2d(c, hidden, (5, 1), padding=(2, 0))
        self.convr2 = nn.Conv2d(c, hidden, (5, 1), padding=(2, 0))
        self.convq2 = nn.Conv2d(c, hidden, (5, 1), padding=(2, 0))

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = _gru_step(h, x, self.convz1, self.convr1, self.convq1)
        return _gru_step(h, x, self.convz2, self.convr2, self.convq2)


class _FlowHead(nn.Module):
    def __init__(self, hidden: int, mid: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, mid, 3, padding=1)
        self.conv2 = nn.Conv2d(mid, 2, 3, padding=1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(h)))


class _UpdateBlock(nn.Module):
    """Motion encoder + GRU + flow head; with ``mask`` the convex-upsampling mask head (full model)."""

    def __init__(self, encoder: _MotionEncoder, gru: nn.Module, flow_head: _FlowHead, mask: nn.Module | None) -> None:
        super().__init__()
        self.encoder = encoder
        self.gru = gru
        self.flow_head = flow_head
        self.mask = mask

    def forward(self, net: torch.Tensor, inp: torch.Tensor, corr: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (new hidden state, residual flow at 1/8 resolution)."""
        net = self.gru(net, torch.cat([inp, self.encoder(flow, corr)], dim=1))
        return net, self.flow_head(net)


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int = 8) -> torch.Tensor:
    """(B, 2, h, w) flow and (B, 9*f*f, h, w) mask logits -> (B, 2, f*h, f*w) flow in full-resolution px.

    Each sub-pixel (i, j) of a coarse cell is the softmax-weighted mean of f times the flow at the
    cell's 3x3 neighbourhood (zero beyond the border); mask channel ``k*f*f + i*f + j`` weighs
    neighbour k (row-major in the 3x3 window).
    """
    b, _, h, w = flow.shape
    weights = mask.view(b, 1, 9, factor, factor, h, w).softmax(dim=2)
    neighbours = F.unfold(factor * flow, 3, padding=1).view(b, 2, 9, 1, 1, h, w)
    up = (weights * neighbours).sum(dim=2)  # (B, 2, f, f, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, factor * h, factor * w)


class RAFT(nn.Module):
    """RAFT (``small=False``) or RAFT-small; parameter names match the authors' checkpoints (less ``module.``).

    ``forward(image1, image2, iterations)``: (B, 3, H, W) RGB in [-1, 1], H and W multiples of 8
    (at least 64) -> (B, 2, H, W) flow image1 -> image2 in px (du, dv). ``bidirectional=True``
    also returns the backward flows: (2B, 2, H, W), forward first; the features of each image
    are computed once.
    """

    def __init__(self, small: bool = False) -> None:
        super().__init__()
        self.small = small
        if small:
            self.hidden_dim, self.context_dim, self.radius = 96, 64, 3
            self.fnet = _Encoder(_BottleneckBlock, (32, 32, 64, 96), 128, 'instance')
            self.cnet = _Encoder(_BottleneckBlock, (32, 32, 64, 96), 96 + 64, 'none')
            corr_channels = CORR_LEVELS * (2 * self.radius + 1) ** 2
            self.update_block = _UpdateBlock(
                _MotionEncoder(corr_channels, (96,), (64, 32), 82), _ConvGRU(96, 82 + 64), _FlowHead(96, 128), None
            )
        else:
            self.hidden_dim, self.context_dim, self.radius = 128, 128, 4
            self.fnet = _Encoder(_ResidualBlock, (64, 64, 96, 128), 256, 'instance')
            self.cnet = _Encoder(_ResidualBlock, (64, 64, 96, 128), 128 + 128, 'batch')
            corr_channels = CORR_LEVELS * (2 * self.radius + 1) ** 2
            mask = nn.Sequential(nn.Conv2d(128, 256, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(256, 64 * 9, 1))
            self.update_block = _UpdateBlock(
                _MotionEncoder(corr_channels, (256, 192), (128, 64), 128), _SepConvGRU(128, 128 + 128), _FlowHead(128, 256), mask
            )

    def forward(self, image1: torch.Tensor, image2: torch.Tensor, iterations: int = DEFAULT_ITERATIONS,
                bidirectional: bool = False) -> torch.Tensor:
        fmap1, fmap2 = self.fnet(torch.cat([image1, image2], dim=0)).chunk(2, dim=0)
        if bidirectional:
            fmap1, fmap2 = torch.cat([fmap1, fmap2], dim=0), torch.cat([fmap2, fmap1], dim=0)
            image1 = torch.cat([image1, image2], dim=0)
        # The correlation volume in float32 even under fp16 autocast.
        with torch.autocast(image1.device.type, enabled=False):
            pyramid = correlation_pyramid(fmap1.float(), fmap2.float(), CORR_LEVELS)
        net, inp = self.cnet(image1).split([self.hidden_dim, self.context_dim], dim=1)
        net, inp = torch.tanh(net), torch.relu(inp)

        b, _, h, w = fmap1.shape
        ys, xs = torch.meshgrid(torch.arange(h, device=fmap1.device), torch.arange(w, device=fmap1.device), indexing='ij')
        coords0 = torch.stack([xs, ys]).float()[None].expand(b, 2, h, w)
        coords1 = coords0.clone()
        for _ in range(iterations):
            corr = lookup_correlation(pyramid, coords1, self.radius)
            net, delta = self.update_block(net, inp, corr.to(net.dtype), (coords1 - coords0).to(net.dtype))
            coords1 = coords1 + delta.float()
        flow = coords1 - coords0
        if self.update_block.mask is None:
            return 8 * F.interpolate(flow, size=(8 * h, 8 * w), mode='bilinear', align_corners=True)
        # The mask head runs once, on the final hidden state (only the last upsampling is used).
        mask = 0.25 * self.update_block.mask(net).float()
        return convex_upsample(flow, mask)
