"""The PSM-Net network (Chang & Chen, CVPR 2018) and its fast inference paths; ``psmnet`` loads the
authors' KITTI 2015 weights into it and wraps it as a stereo provider.

The network is the stacked-hourglass variant, written here from the PSM-Net paper and the
checkpoint's parameter names, so that the checkpoint loads with ``strict=True``:

- feature extraction (2D, shared by both views): three 3x3 convs (the first with stride 2),
  residual stages ``layer1``..``layer4`` (32, 64 with stride 2, 128, 128 dilated) and spatial
  pyramid pooling (average pools of 64, 32, 16, 8 on the 1/4-resolution features, each upsampled
  back bilinearly), fused by ``lastconv`` into 32 channels at 1/4 resolution;
- a concatenation cost volume (B, 64, D/4, H/4, W/4) of left features and right features shifted
  by each quarter-resolution disparity;
- 3D aggregation: ``dres0``/``dres1``, three stacked hourglasses ``dres2``..``dres4`` with
  classifiers whose outputs are summed (the third, final output is used at inference);
- trilinear upsampling of the cost to (D, H, W) and soft-argmin regression
  ``d = sum_d d * softmax(-c_d)``. The classifiers output ``-c`` directly, so the softmax is taken
  of the classifier output.

The checkpoint predates PyTorch's change of the ``align_corners`` default; every bilinear and
trilinear upsampling here uses ``align_corners=True`` (with False, EPE on KITTI rises ~3x).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

DEFAULT_MAX_DISPARITY = 192


# --------------------------------------------------------------------------- building blocks


def _conv_bn(cin: int, cout: int, kernel: int, stride: int, dilation: int = 1) -> nn.Sequential:
    """2D conv (no bias, 'same' padding for stride 1) followed by batch norm."""
    pad = dilation * (kernel // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    )


class _Conv3d(nn.Conv3d):
    """nn.Conv3d that runs oneDNN on CPU for every input size.

    PyTorch sends 3D convolutions whose first four dimensions hold fewer than 20480 elements
    (the 1/16-resolution hourglass layers at KITTI size) to a generic im2col path, measured
    2.5x slower here than oneDNN on the same input.
    """

    def _conv_forward(self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if (
            input.device.type == 'cpu'
            and input.dtype == torch.float32
            and self.padding_mode == 'zeros'
            and not torch.is_grad_enabled()
            and torch.backends.mkldnn.is_available()
        ):
            return torch.mkldnn_convolution(input, weight, bias, self.padding, self.stride, self.dilation, self.groups)
        return super()._conv_forward(input, weight, bias)


def _conv_bn_3d(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3x3 conv (no bias) followed by batch norm."""
    return nn.Sequential(_Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout))


def _deconv_bn_3d(cin: int, cout: int) -> nn.Sequential:
    """3x3x3 transposed conv doubling D, H and W (no bias), followed by batch norm."""
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False), nn.BatchNorm3d(cout)
    )


class _ResidualBlock(nn.Module):
    """Two 3x3 conv+BN (ReLU between), plus the input (1x1 conv+BN when the shape changes); no final ReLU."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn(cin, cout, 3, stride, dilation), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn(cout, cout, 3, 1, dilation)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)).add_(skip)


def _stage(cin: int, cout: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    layers = [_ResidualBlock(cin, cout, stride, dilation)]
    layers += [_ResidualBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class _PyramidPool(nn.Module):
    """Average pooling with a square ``size`` window and stride, clipped to the map when it is smaller.

    For maps at least ``size`` wide and high this is exactly the trained pooling (floor mode: the
    remainder rows and columns fall outside every window, as in training). For smaller inputs
    the window shrinks to the whole extent, i.e. the global mean along that axis, instead of failing.
    """

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        kernel = (min(self.size, x.shape[-2]), min(self.size, x.shape[-1]))
        return F.avg_pool2d(x, kernel, stride=kernel)


class _FeatureExtraction(nn.Module):
    """(B, 3, H, W) normalised RGB -> (B, 32, H/4, W/4) matching features (CNN + SPP module)."""

    def __init__(self) -> None:
        super().__init__()
        self.firstconv = nn.Sequential(
            _conv_bn(3, 32, 3, 2), nn.ReLU(inplace=True),
            _conv_bn(32, 32, 3, 1), nn.ReLU(inplace=True),
            _conv_bn(32, 32, 3, 1), nn.ReLU(inplace=True),
        )  # fmt: skip
        self.layer1 = _stage(32, 32, 3, 1, 1)
        self.layer2 = _stage(32, 64, 16, 2, 1)
        self.layer3 = _stage(64, 128, 3, 1, 1)
        self.layer4 = _stage(128, 128, 3, 1, 2)
        # Pool sizes 64, 32, 16, 8 for branch1..branch4 (paper Table 1).
        self.branch1 = self._branch(64)
        self.branch2 = self._branch(32)
        self.branch3 = self._branch(16)
        self.branch4 = self._branch(8)
        self.lastconv = nn.Sequential(
            _conv_bn(320, 128, 3, 1), nn.ReLU(inplace=True), nn.Conv2d(128, 32, 1, bias=False)
        )

    @staticmethod
    def _branch(size: int) -> nn.Sequential:
        return nn.Sequential(_PyramidPool(size), _conv_bn(128, 32, 1, 1), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raw = self.layer2(self.layer1(self.firstconv(x)))
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[-2:]
        # Concatenation order of the trained weights: conv2_16, conv4_3, then the finest pool first.
        pooled = [
            F.interpolate(branch(skip), size=size, mode='bilinear', align_corners=True)
            for branch in (self.branch4, self.branch3, self.branch2, self.branch1)
        ]
        return self.lastconv(torch.cat([raw, skip, *pooled], dim=1))


class _Hourglass(nn.Module):
    """3D encoder-decoder (1/4 -> 1/8 -> 1/16 -> 1/8 -> 1/4) with skips to the previous hourglass."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        wide = 2 * channels
        self.conv1 = nn.Sequential(_conv_bn_3d(channels, wide, stride=2), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn_3d(wide, wide)
        self.conv3 = nn.Sequential(_conv_bn_3d(wide, wide, stride=2), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(_conv_bn_3d(wide, wide), nn.ReLU(inplace=True))
        self.conv5 = _deconv_bn_3d(wide, wide)
        self.conv6 = _deconv_bn_3d(wide, channels)

    def forward(
        self, x: torch.Tensor, presqu: torch.Tensor | None, postsqu: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (B, C, D/4, H/4, W/4) -> (residual out at 1/4, pre at 1/8, post at 1/8)."""
        pre = self.conv2(self.conv1(x))
        if postsqu is not None:
            pre.add_(postsqu)
        pre.relu_()
        post = self.conv5(self.conv4(self.conv3(pre)))
        # PyTorch's small-input transposed conv answers NCDHW even for channels-last input;
        # a mixed-layout sum is slower than this copy.
        if pre.is_contiguous(memory_format=torch.channels_last_3d):
            post = post.contiguous(memory_format=torch.channels_last_3d)
        post.add_(pre if presqu is None else presqu).relu_()
        return self.conv6(post), pre, post


def _classifier() -> nn.Sequential:
    return nn.Sequential(_conv_bn_3d(32, 32), nn.ReLU(inplace=True), nn.Conv3d(32, 1, 3, padding=1, bias=False))


def build_cost_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """Concatenation volume: (B, C, h, w) x 2 -> (B, 2C, levels, h, w).

    ``volume[:, :C, d, :, x] = left[..., x]`` and ``volume[:, C:, d, :, x] = right[..., x - d]``
    for ``x >= d``; zero where ``x < d`` (no right pixel to match).
    """
    b, c, h, w = left.shape
    volume = left.new_zeros(b, 2 * c, levels, h, w)
    for d in range(min(levels, w)):
        volume[:, :c, d, :, d:] = left[..., d:]
        volume[:, c:, d, :, d:] = right[..., : w - d]
    return volume


class PSMNet(nn.Module):
    """Stacked-hourglass PSM-Net; parameter names match the authors' checkpoint (less ``module.``).

    ``forward(left, right)``: normalised (B, 3, H, W) images, H and W multiples of 16 ->
    (B, H, W) disparity in pixels (left view), in [0, max_disparity - 1].

    ``fast`` (default True) computes three steps in exact, cheaper forms (same function up to
    float rounding; the tests compare both): the first 3D layer from 2D convolutions of the
    features (no cost volume), the three classifiers' 32->1 output convolutions as one matrix
    product plus shifted sums, and the regression band by band. ``fast = False`` runs the
    literal formulation.
    """

    def __init__(self, max_disparity: int = DEFAULT_MAX_DISPARITY) -> None:
        super().__init__()
        if max_disparity <= 0 or max_disparity % 4:
            msg = f'max_disparity must be a positive multiple of 4 (volumes are at 1/4 resolution), got {max_disparity}'
            raise ValueError(msg)
        self.max_disparity = max_disparity
        self.fast = True
        # Memory layout of the 3D volumes; see channels_last_volumes_().
        self.volume_format = torch.contiguous_format
        self.feature_extraction = _FeatureExtraction()
        self.dres0 = nn.Sequential(
            _conv_bn_3d(64, 32), nn.ReLU(inplace=True), _conv_bn_3d(32, 32), nn.ReLU(inplace=True)
        )
        self.dres1 = nn.Sequential(_conv_bn_3d(32, 32), nn.ReLU(inplace=True), _conv_bn_3d(32, 32))
        self.dres2 = _Hourglass(32)
        self.dres3 = _Hourglass(32)
        self.dres4 = _Hourglass(32)
        self.classif1 = _classifier()
        self.classif2 = _classifier()
        self.classif3 = _classifier()

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        h, w = left.shape[-2:]
        # One batch of two: the feature extractor is shared by both views.
        feat_l, feat_r = self.feature_extraction(torch.cat([left, right], dim=0)).chunk(2, dim=0)
        levels = self.max_disparity // 4
        if self.fast:
            cost0 = first_volume_layer(self.dres0[0], feat_l, feat_r, levels)
        else:
            volume = build_cost_volume(feat_l, feat_r, levels).contiguous(memory_format=self.volume_format)
            cost0 = self.dres0[0](volume)
        cost0 = cost0.contiguous(memory_format=self.volume_format)
        cost0 = self.dres0[1:](cost0)
        cost0 = self.dres1(cost0).add_(cost0)
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1.add_(cost0)
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2.add_(cost0)
        out3, _, _ = self.dres4(out2, pre1, post2)
        out3.add_(cost0)
        # Each classifier refines the previous one's output; the third sum is the final cost.
        heads = (self.classif1, self.classif2, self.classif3)
        if self.fast:
            hidden = [head[:-1](out) for head, out in zip(heads, (out1, out2, out3), strict=True)]
            cost = sum_single_channel_convs([head[-1] for head in heads], hidden)
            return regress_disparity(cost[:, 0].float(), self.max_disparity, h, w)
        cost = self.classif1(out1) + self.classif2(out2) + self.classif3(out3)
        return self.regress(cost.float(), (self.max_disparity, h, w))

    def channels_last_volumes_(self) -> PSMNet:
        """Keep the 3D volumes and 3D kernels channels-last (NDHWC), oneDNN's native layout.

        Measured on CPU at KITTI size: 3.6 % less time per pair (1 thread). The same for the 2D
        features gained nothing and is not done.
        """
        for param in self.parameters():
            if param.dim() == 5:
                param.data = param.data.contiguous(memory_format=torch.channels_last_3d)
        self.volume_format = torch.channels_last_3d
        return self

    @staticmethod
    def regress(cost: torch.Tensor, size: tuple[int, int, int]) -> torch.Tensor:
        """(B, 1, D/4, H/4, W/4) negated cost -> (B, H, W) soft-argmin disparity at full resolution."""
        cost = F.interpolate(cost, size=size, mode='trilinear', align_corners=True).squeeze(1)
        prob = torch.softmax(cost, dim=1)
        levels = torch.arange(size[0], dtype=prob.dtype, device=prob.device).view(1, -1, 1, 1)
        return (prob * levels).sum(dim=1)


def _shift_slices(offset: int, n: int) -> tuple[slice, slice]:
    """(destination, source) index ranges for ``dst[i] += src[i + offset]`` with zeros outside [0, n)."""
    return slice(max(0, -offset), n - max(0, offset)), slice(max(0, offset), n - max(0, -offset))


def sum_single_channel_convs(convs: list[nn.Conv3d], inputs: list[torch.Tensor]) -> torch.Tensor:
    """``sum_i convs[i](inputs[i])`` for 3x3x3, stride 1, padding 1 convolutions with one output channel.

    A conv with a single output channel runs far below the machine's speed (measured ~4x slower
    than this on CPU). Here every input's 27 taps are one matrix product, accumulated over the
    inputs, and the taps are then summed at their offsets. inputs: (B, C, D, H, W) -> (B, 1, D, H, W).
    """
    b, _, d, h, w = inputs[0].shape
    out = inputs[0].new_zeros(b, 1, d, h, w)
    for i in range(b):
        taps = None
        for conv, x in zip(convs, inputs, strict=True):
            assert conv.out_channels == 1 and conv.kernel_size == (3, 3, 3) and conv.padding == (1, 1, 1)
            # (27, C): row (kd, ky, kx) holds the weights that tap applies to every input channel.
            weight = conv.weight[0].permute(1, 2, 3, 0).reshape(27, -1).to(x.dtype)
            xi = x[i]
            # (C, N) view of either memory layout (channels-last gives a transposed view).
            if xi.is_contiguous():
                flat = xi.reshape(xi.shape[0], -1)
            else:
                flat = xi.permute(1, 2, 3, 0).reshape(-1, xi.shape[0]).T
            taps = weight @ flat if taps is None else taps.addmm_(weight, flat)
            if conv.bias is not None:
                out[i] += conv.bias.to(x.dtype)
        assert taps is not None
        taps = taps.view(3, 3, 3, d, h, w)
        dst = out[i, 0]
        for kd in range(3):
            dd, sd = _shift_slices(kd - 1, d)
            for ky in range(3):
                dy, sy = _shift_slices(ky - 1, h)
                for kx in range(3):
                    dx, sx = _shift_slices(kx - 1, w)
                    dst[dd, dy, dx] += taps[kd, ky, kx, sd, sy, sx]
    return out


def _linear_upsampling_matrix(n_out: int, n_in: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(n_out, n_in) matrix of 1D linear interpolation with align_corners=True."""
    pos = torch.arange(n_out, dtype=torch.float64) * ((n_in - 1) / (n_out - 1) if n_out > 1 else 0.0)
    lo = pos.floor().long().clamp(max=n_in - 1)
    hi = (lo + 1).clamp(max=n_in - 1)
    frac = pos - lo
    mat = torch.zeros(n_out, n_in, dtype=torch.float64)
    rows = torch.arange(n_out)
    mat.index_put_((rows, lo), 1 - frac, accumulate=True)
    mat.index_put_((rows, hi), frac, accumulate=True)
    return mat.to(dtype=dtype, device=device)


def regress_disparity(cost: torch.Tensor, max_disparity: int, height: int, width: int, rows: int = 8) -> torch.Tensor:
    """Soft-argmin on the trilinearly upsampled cost, without materialising the full-resolution volume.

    cost: (B, D/4, H/4, W/4) negated matching cost (the classifier output) -> (B, H, W) disparity
    ``sum_d d * softmax_d(up(cost))``. Trilinear interpolation (align_corners=True) is separable:
    H and W are upsampled bilinearly at D/4 levels, then D by a (D, D/4) matrix one band of
    ``rows`` image rows at a time, so each band's softmax stays in cache. Measured at KITTI size
    on CPU: 0.6 s instead of 2.7 s for the literal form (1 thread).
    """
    if torch.is_autocast_enabled(cost.device.type):
        # The softmax and its weighted sum need float32 (a 1/100 px answer from ~200 terms).
        with torch.autocast(cost.device.type, enabled=False):
            return regress_disparity(cost.float(), max_disparity, height, width, rows)
    b, levels = cost.shape[:2]
    plane = F.interpolate(cost, size=(height, width), mode='bilinear', align_corners=True)  # (B, D/4, H, W)
    up = _linear_upsampling_matrix(max_disparity, levels, cost.dtype, cost.device)  # (D, D/4)
    disp = torch.arange(max_disparity, dtype=cost.dtype, device=cost.device)
    out = cost.new_empty(b, height, width)
    for i in range(b):
        for y0 in range(0, height, rows):
            band = plane[i, :, y0 : y0 + rows].reshape(levels, -1)  # (D/4, rows*W)
            # The upsampled values are convex combinations of the band's, so its max bounds them.
            logits = up @ (band - band.amax(dim=0, keepdim=True))  # (D, rows*W)
            weights = logits.exp_()
            num = disp @ weights
            out[i, y0 : y0 + rows] = (num / weights.sum(dim=0)).view(-1, width)
    return out


def first_volume_layer(layer: nn.Sequential, left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """``layer(build_cost_volume(left, right, levels))`` for a (Conv3d 3x3x3, norm) layer, by 2D convolutions.

    The concatenation volume repeats each feature map at every disparity (left: masked to
    x >= d; right: shifted by d), so its 3x3x3 convolution is a sum of 2D convolutions of the two
    feature maps, one per (depth tap, column tap), shifted and masked per disparity. That costs
    18 small 2D convolutions and slice additions instead of a 64-channel 3D convolution over
    the whole volume. left, right: (B, C, h, w) -> (B, C_out, levels, h, w).
    """
    conv, norm = layer[0], layer[1]
    assert isinstance(conv, nn.Conv3d) and conv.kernel_size == (3, 3, 3) and conv.padding == (1, 1, 1)
    b, c, h, w = left.shape
    weight = conv.weight  # (C_out, 2C, kd, ky, kx)
    c_out = weight.shape[0]
    # Per (kd, kx): (C_out, C, 3, 1) kernels over rows, stacked along the output channels.
    w_left = weight[:, :c].permute(2, 4, 0, 1, 3).reshape(9 * c_out, c, 3, 1)
    w_right = weight[:, c:].permute(2, 4, 0, 1, 3).reshape(9 * c_out, c, 3, 1)
    # (B, 9, C_out, h, w): tap (kd, kx) of each feature map, evaluated at the tap's own column.
    taps_l = F.conv2d(left, w_left, padding=(1, 0)).view(b, 3, 3, c_out, h, w)
    taps_r = F.conv2d(right, w_right, padding=(1, 0)).view(b, 3, 3, c_out, h, w)
    # Contiguous NCDHW: the slice additions run ~2x slower on a channels-last volume.
    out = taps_l.new_zeros(b, c_out, levels, h, w)
    for d in range(levels):
        for kd in range(3):
            src = d + kd - 1  # disparity level the tap reads
            if not 0 <= src < levels:
                continue
            for kx in range(3):
                # Output column x reads column x + kx - 1, which must lie in [src, w).
                x0, x1 = max(src - kx + 1, 0), min(w - kx + 1, w)
                if x0 >= x1:
                    continue
                s0 = x0 + kx - 1
                dst = out[:, :, d, :, x0:x1]
                dst += taps_l[:, kd, kx, :, :, s0 : s0 + x1 - x0]
                dst += taps_r[:, kd, kx, :, :, s0 - src : s0 - src + x1 - x0]
    if conv.bias is not None:
        out += conv.bias.view(1, -1, 1, 1, 1)
    return norm(out)
