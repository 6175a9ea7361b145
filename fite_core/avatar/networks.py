"""Stage-two networks (paper A.1): pose-encoding U-Nets, the decoder D, the correction C.

All modules take float32 tensors. Point-wise networks work channels-last on ``[M, C]`` rows
(``M`` = frames x points) so every layer is one dense matmul. In eval mode the batch norms
are folded into the preceding matmul and the softplus runs in place, which is what makes
inference run near the machine's matmul rate.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fite_core.avatar.config import AvatarConfig
from fite_core.errors import FiteError

POSE_CHANNELS = 16

GEOM_CHANNELS = 64

NUM_VIEWS = 4



def _softplus_(x: torch.Tensor) -> torch.Tensor:
    """In-place softplus for tensors that need no gradient (falls back to a copy)."""
    try:
        return torch._C._nn.softplus(x, 1.0, 20.0, out=x)
    except (AttributeError, TypeError, RuntimeError):
        return F.softplus(x)



class UNet(nn.Module):
    """POP's pose-encoding U-Net (pix2pix style) with ``depth`` stride-2 downsamplings.

    ``[B, in_ch, H, W]`` -> ``[B, out_ch, H, W]``; H and W must be divisible by ``2**depth``.
    Channels per level: ``min(width * 2**i, 8 * width)`` (POP: width 64; FITE: 1/4 -> 16).
    """

    def __init__(self, in_ch: int = 3, out_ch: int = POSE_CHANNELS, width: int = 16,
                 depth: int = 7) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError("U-Net depth must be >= 1")
        self.depth = depth
        chans = [min(width * 2**i, 8 * width) for i in range(depth)]
        self.down = nn.ModuleList()
        prev = in_ch
        for i, c in enumerate(chans):
            layers: list[nn.Module] = []
            if i > 0:
                layers.append(nn.LeakyReLU(0.2))
            layers.append(nn.Conv2d(prev, c, 4, 2, 1, bias=(i == 0 or i == depth - 1)))
            if 0 < i < depth - 1:
                layers.append(nn.BatchNorm2d(c))
            self.down.append(nn.Sequential(*layers))
            prev = c
        self.up = nn.ModuleList()
        for i in reversed(range(depth)):
            c_in = chans[i] if i == depth - 1 else 2 * chans[i]
            if i == 0:
                self.up.append(nn.Sequential(nn.ReLU(), nn.ConvTranspose2d(c_in, out_ch, 4, 2, 1)))
            else:
                self.up.append(nn.Sequential(
                    nn.ReLU(), nn.ConvTranspose2d(c_in, chans[i - 1], 4, 2, 1, bias=False),
                    nn.BatchNorm2d(chans[i - 1])))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for layer in self.down:
            x = layer(x)
            skips.append(x)
        x = self.up[0](skips[-1])
        for j, layer in enumerate(self.up[1:], start=2):
            x = layer(torch.cat([x, skips[-j]], 1))
        return x



class PointMLP(nn.Module):
    """Linear layers with batch norm + softplus on all but the last; rows ``[M, C]``."""

    def __init__(self, dims: list[int]) -> None:
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:],
                                                                      strict=True))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in dims[1:-1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, lin in enumerate(self.linears):
            if i < len(self.norms):
                if self.training or torch.is_grad_enabled():
                    x = F.softplus(self.norms[i](lin(x)))
                else:
                    w, b = fold_bn(lin.weight, lin.bias, self.norms[i])
                    x = _softplus_(torch.addmm(b, x, w.t()))
            else:
                x = lin(x)
        return x



def fold_bn(weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm1d
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight ``[out, in]`` and bias ``[out]`` of ``bn(linear(x))`` in eval mode."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    b = bias if bias is not None else torch.zeros_like(bn.running_mean)
    return weight * scale[:, None], (b - bn.running_mean) * scale + bn.bias



class Decoder(nn.Module):
    """FITE/POP decoder D: ``[M, 131]`` -> ``(offset [M, 3], normal [M, 3])``.

    Layers 256, 256, 256, 256, then 387 -> 256 (skip: the input concatenated), then the two
    heads (256, 256, 3 each). The heads are fused: their first layers form one 256 -> 512
    matmul and their second and third layers one batched matmul over the two heads, which
    computes exactly what two separate heads compute.
    """

    def __init__(self, in_ch: int = NUM_VIEWS * POSE_CHANNELS + GEOM_CHANNELS + 3,
                 width: int = 256) -> None:
        super().__init__()
        self.in_ch = in_ch
        self.trunk = nn.ModuleList([nn.Linear(in_ch, width), nn.Linear(width, width),
                                    nn.Linear(width, width), nn.Linear(width, width),
                                    nn.Linear(width + in_ch, width),
                                    nn.Linear(width, 2 * width)])
        self.trunk_bn = nn.ModuleList(nn.BatchNorm1d(m.out_features) for m in self.trunk)
        self.head_w1 = nn.Parameter(torch.empty(2, width, width))
        self.head_b1 = nn.Parameter(torch.empty(2, 1, width))
        self.head_bn = nn.BatchNorm1d(2 * width)
        self.head_w2 = nn.Parameter(torch.empty(2, width, 3))
        self.head_b2 = nn.Parameter(torch.empty(2, 1, 3))
        self.width = width
        for w, b in ((self.head_w1, self.head_b1), (self.head_w2, self.head_b2)):
            bound = 1.0 / w.shape[1] ** 0.5
            nn.init.uniform_(w, -bound, bound)
            nn.init.uniform_(b, -bound, bound)

    def flops_per_row(self) -> int:
        """Multiply-adds x 2 of one row (the dense work; batch norm and softplus excluded)."""
        macs = sum(m.in_features * m.out_features for m in self.trunk)
        macs += 2 * (self.width * self.width + self.width * 3)
        return 2 * macs

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not (self.training or torch.is_grad_enabled()):
            return self.infer(x)
        inp = x
        for i, (lin, bn) in enumerate(zip(self.trunk, self.trunk_bn, strict=True)):
            if i == 4:
                x = torch.cat([x, inp], 1)
            x = F.softplus(bn(lin(x)))
        m = x.shape[0]
        h = x.view(m, 2, self.width).transpose(0, 1)  # [2, M, W]
        h = torch.baddbmm(self.head_b1, h, self.head_w1)  # [2, M, W]
        h = self.head_bn(h.transpose(0, 1).reshape(m, 2 * self.width))
        h = F.softplus(h).view(m, 2, self.width).transpose(0, 1)
        out = torch.baddbmm(self.head_b2, h, self.head_w2)  # [2, M, 3]
        return out[0], out[1]

    def folded(self, dtype: torch.dtype = torch.float32) -> dict[str, list[torch.Tensor]]:
        """The eval-mode weights with every batch norm folded in, in ``dtype``, made once
        and kept until a parameter or a running statistic changes (their version counters
        are the key). ``trunk``: ``[W_t [in, out], b [out]]`` per layer (the skip layer's
        weight split into the part for the trunk and the part for the input, so the input
        is never concatenated); ``head``: ``[w1 [2, W, W], b1, w2 [2, W, 3], b2]``."""
        tensors = list(self.parameters()) + list(self.buffers())
        key = (dtype, tensors[0].device, tuple(t._version for t in tensors))
        cache = self.__dict__.setdefault("_folded_cache", {})
        if key in cache:
            return cache[key]
        with torch.no_grad():
            trunk = []
            for lin, bn in zip(self.trunk, self.trunk_bn, strict=True):
                w, b = fold_bn(lin.weight, lin.bias, bn)
                trunk += [w.t().contiguous(), b]
            w4 = trunk[8]  # [width + in, out]: the trunk's rows, then the input's
            trunk[8:9] = [w4[: self.width].contiguous(), w4[self.width:].contiguous()]
            bn = self.head_bn
            scale = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).view(2, 1, self.width)
            shift = (bn.bias - bn.running_mean * scale.view(-1)).view(2, 1, self.width)
            head = [self.head_w1 * scale, self.head_b1 * scale + shift, self.head_w2,
                    self.head_b2]
            out = {"trunk": [t.to(dtype) for t in trunk], "head": [t.to(dtype) for t in head]}
        cache.clear()  # one entry: the old weights are not needed again
        cache[key] = out
        return out

    def infer(self, x: torch.Tensor, dtype: torch.dtype = torch.float32
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference on rows ``x [M, in]`` with the folded weights (:meth:`folded`) in
        ``dtype`` (bfloat16: the matmuls run on the CPU's AMX or AVX-512 BF16 units); the
        outputs ``(offset, normal) [M, 3]`` are float32. The layout of ``trunk``: layers 0-3
        at ``[2i, 2i+1]``, the skip layer's ``W_h, W_inp, b`` at 8-10, the last at 11-12."""
        f = self.folded(dtype)
        t = f["trunk"]
        inp = x.to(dtype)
        h = inp
        for i in range(4):
            h = _softplus_(torch.addmm(t[2 * i + 1], h, t[2 * i]))
        # the skip layer: [h, inp] @ W = h @ W_h + inp @ W_inp
        h = _softplus_(torch.addmm(t[10], h, t[8]).addmm_(inp, t[9]))
        h = _softplus_(torch.addmm(t[12], h, t[11]))
        m = h.shape[0]
        w1, b1, w2, b2 = f["head"]
        hh = h.view(m, 2, self.width).transpose(0, 1)  # [2, M, W]
        hh = _softplus_(torch.baddbmm(b1, hh, w1))
        out = torch.baddbmm(b2, hh, w2)  # [2, M, 3]
        return out[0].float(), out[1].float()



class Correction(PointMLP):
    """Template correction C: geometric features ``[M, 64]`` -> ``[M, 3]`` (64, 64, 64, 3)."""

    def __init__(self, in_ch: int = GEOM_CHANNELS) -> None:
        super().__init__([in_ch, 64, 64, 64, 3])



class AvatarNets(nn.Module):
    """The networks shared by all subjects of a model: four U-Nets, D and C."""

    def __init__(self, unet_width: int = 16, unet_depth: int = 7,
                 decoder_width: int = 256) -> None:
        super().__init__()
        self.unets = nn.ModuleList(UNet(3, POSE_CHANNELS, unet_width, unet_depth)
                                   for _ in range(NUM_VIEWS))
        self.decoder = Decoder(NUM_VIEWS * POSE_CHANNELS + GEOM_CHANNELS + 3, decoder_width)
        self.correction = Correction(GEOM_CHANNELS)

    def pose_features(self, posmaps: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Per-point pose features ``[B, N, 64]``.

        Args:
            posmaps: ``[B, 4, 3, H, W]``.
            uv: ``[4, N, 2]`` projected pixel coordinates (grid_sample convention).
        """
        b = posmaps.shape[0]
        feats = []
        for k, unet in enumerate(self.unets):
            fmap = unet(posmaps[:, k])  # [B,16,H,W]
            grid = uv[k][None, None].expand(b, 1, -1, -1)
            feats.append(F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border",
                                       align_corners=False)[:, :, 0])  # [B,16,N]
        return torch.cat(feats, 1).transpose(1, 2)



def make_nets(config: AvatarConfig) -> AvatarNets:
    res = int(config.resolution)
    if res % (2 ** config.unet_depth):
        raise FiteError("posmap resolution must be divisible by 2**unet_depth",
                        field="resolution", expected=f"a multiple of {2 ** config.unet_depth}",
                        found=str(res))
    return AvatarNets(config.unet_width, config.unet_depth, config.decoder_width)
