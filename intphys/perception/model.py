"""A pixelNeRF-style image-conditioned radiance field (Yu et al. 2021; the paper's 3.1).

Shapes: B frames (scenes), V input views, H x W images, P query points per frame.
Every input view is encoded once by a ResNet-34 (``SpatialEncoder``); a point is
projected into each view with that view's camera, its features sampled bilinearly and
combined with the point's positional encoding in a fully connected ResNet; the views are
mean-pooled after ``combine_block`` blocks. The model predicts colour, density and label
logits (a label head, trained on the colour masks, gives each 3D point its label).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from intphys.config import PerceptionParams, PerceptionSizeParams

QUERY_ELEMENTS = 1 << 21
"""Activations (views x points x width) of one slice of a query without autograd: 4 MB
in bfloat16, about what a core's L2 cache holds. Each pass over a 6-view, 512-wide
paper-size query's activations otherwise runs at memory speed (the ReLUs and residual
adds took half its time); the slices give the same values, bit for bit."""

N_LABELS = 8
"""Label classes of the field: 0 background, 1 fluid, 2 granular, 3 shapes, 4 + k cube k."""


def label_to_class(labels: torch.Tensor) -> torch.Tensor:
    """Contract labels (0, 1, 2, 3, 10 + k) -> field classes (0 .. N_LABELS - 1)."""
    return torch.where(labels >= 10, labels - 6, labels).long()


def class_to_label(classes: torch.Tensor) -> torch.Tensor:
    """Inverse of ``label_to_class``."""
    return torch.where(classes >= 4, classes + 6, classes)


class SpatialEncoder(nn.Module):
    """ResNet-34 features before each of its first four poolings (the stem's output and
    layers 1-3), upsampled bilinearly to the stem's resolution (H/2) and concatenated:
    512 channels, as pixelNeRF."""

    channels = 64 + 64 + 128 + 256

    def __init__(self, weights: str | Path | None = None) -> None:
        super().__init__()
        import torchvision

        net = torchvision.models.resnet34(weights=None)  # never downloads
        if weights:
            path = Path(weights)
            if not path.is_file():
                raise FileNotFoundError(f"perception.encoder_weights: no such file {path}")
            net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu)
        self.pool = net.maxpool
        self.layer1, self.layer2, self.layer3 = net.layer1, net.layer2, net.layer3

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (N, 3, H, W) in [0, 1] -> features (N, 512, H/2, W/2)."""
        x = self.stem(images * 2.0 - 1.0)
        feats = [x]
        x = self.layer1(self.pool(x))
        feats.append(x)
        x = self.layer2(x)
        feats.append(x)
        x = self.layer3(x)
        feats.append(x)
        size = feats[0].shape[-2:]
        up = [feats[0]] + [F.interpolate(f, size=size, mode="bilinear", align_corners=False) for f in feats[1:]]
        return torch.cat(up, 1)


def positional_encoding(x: torch.Tensor, frequencies: int, scale: float) -> torch.Tensor:
    """(..., 3) -> (..., 3 + 6 * frequencies): x and sin/cos of x * scale * 2^k * pi."""
    if frequencies == 0:
        return x
    freqs = scale * math.pi * 2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)
    ang = x[..., None, :] * freqs[:, None]  # (..., F, 3)
    return torch.cat([x, torch.sin(ang).flatten(-2), torch.cos(ang).flatten(-2)], -1)


def camera_frame(points: torch.Tensor, world_to_camera: torch.Tensor) -> torch.Tensor:
    """points (B, P, 3) and cameras (V, 4, 4) -> the points in each camera's frame (B, V,
    P, 3), the contract's (OpenGL) axes: x right, y up, the camera looking down -z."""
    return torch.einsum("vij,bpj->bvpi", world_to_camera[:, :3, :3], points) + world_to_camera[None, :, None, :3, 3]


def project_points(points: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """points (B, P, 3), cameras (V, 4, 4) and (V, 3, 3) -> pixel coordinates (B, V, P, 2)
    as (column, row) and depth (B, V, P), in the data contract's convention."""
    q = camera_frame(points, world_to_camera)
    x, y, z = q[..., 0], -q[..., 1], -q[..., 2]
    zs = z.clamp_min(1e-6)
    col = K[None, :, None, 0, 0] * x / zs + K[None, :, None, 0, 2]
    row = K[None, :, None, 1, 1] * y / zs + K[None, :, None, 1, 2]
    return torch.stack([col, row], -1), z


def _bilinear_corners(uv: torch.Tensor, h: int, w: int, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices (..., 4) into an h x w map and bilinear weights (..., 4) of pixel
    coordinates uv (..., 2) of a width x height image, clamped to the border."""
    x = (uv[..., 0] * (w / width) - 0.5).clamp(0, w - 1)
    y = (uv[..., 1] * (h / height) - 0.5).clamp(0, h - 1)
    x0, y0 = x.floor().clamp(max=max(w - 2, 0)), y.floor().clamp(max=max(h - 2, 0))
    fx, fy = x - x0, y - y0
    dx, dy = min(1, w - 1), min(1, h - 1) * w
    i00 = y0.long() * w + x0.long()
    idx = torch.stack([i00, i00 + dx, i00 + dy, i00 + dy + dx], -1)
    wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return idx, wts


def sample_features(feats: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear features at pixel coordinates: channel-last maps feats (B, V, h, w, C) of
    images W x H, uv (B, V, P, 2) in image pixels -> (B, V, P, C). Pixel (column c, row
    r) has its centre at c + 0.5, r + 0.5; outside the image the border value is used.

    An ``embedding_bag`` over the four corners: on the CPU its backward (a scatter of
    rows) is about twice as fast as ``grid_sample``'s, which was a third of a training
    step; ``sample_features_naive`` is the ``grid_sample`` reference."""
    b, v, h, w, c = feats.shape
    idx, wts = _bilinear_corners(uv, h, w, width, height)
    idx = idx + (torch.arange(b * v, device=uv.device) * (h * w)).reshape(b, v, 1, 1)
    out = F.embedding_bag(idx.reshape(-1, 4), feats.reshape(-1, c), per_sample_weights=wts.reshape(-1, 4).to(feats),
                          mode="sum")  # fmt: skip
    return out.reshape(b, v, -1, c)


def sample_features_naive(feats: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """``sample_features`` by ``grid_sample`` (reference)."""
    b, v, h, w, c = feats.shape
    grid = torch.stack([uv[..., 0] / width * 2.0 - 1.0, uv[..., 1] / height * 2.0 - 1.0], -1)
    out = F.grid_sample(
        feats.permute(0, 1, 4, 2, 3).reshape(b * v, c, h, w), grid.reshape(b * v, -1, 1, 2), mode="bilinear",
        padding_mode="border", align_corners=False,
    )  # fmt: skip
    return out.reshape(b, v, c, -1).permute(0, 1, 3, 2)


def relu_(x: torch.Tensor) -> torch.Tensor:
    """ReLU in place; a bfloat16 tensor's as a clamp of its bits read as int16, which
    is the same map (a bfloat16 with the sign bit set is a negative int16, and +0 is 0)
    and 7x faster here than torch's bfloat16 ReLU, which widens every element to float32
    and back. A NaN with the sign bit set (x86's default NaN) becomes 0 there, as it
    would through torch's ReLU on some backends; the float32 positions stay NaN."""
    if x.dtype == torch.bfloat16:
        x.view(torch.int16).clamp_min_(0)
        return x
    return x.relu_()


class ResnetBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc0, self.fc1 = nn.Linear(width, width), nn.Linear(width, width)
        nn.init.zeros_(self.fc1.weight)  # each block starts as the identity (pixelNeRF)
        nn.init.zeros_(self.fc1.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc1(F.relu(self.fc0(F.relu(x))))

    def forward_(self, x: torch.Tensor) -> torch.Tensor:
        """``forward`` with ``x`` overwritten by the result (no autograd): the same
        values, bit for bit, without two of its passes over the activations."""
        return x.add_(self.fc1(relu_(self.fc0(relu_(x.clone())))))


def compute_autocast(device_type: str, dtype: torch.dtype) -> torch.autocast:
    """A model's compute precision for the ops autocast lowers (a no-op in float32)."""
    return torch.autocast(device_type, dtype=dtype, enabled=dtype != torch.float32)


class PixelNeRF(nn.Module):
    def __init__(
        self, width: int, blocks: int, combine_block: int, pe_frequencies: int, pe_scale: float,
        encoder_weights: str | None = None, carve_above: float | None = None,
        compute_dtype: torch.dtype = torch.float32, view_frame: bool = False,
    ) -> None:  # fmt: skip
        super().__init__()
        self.carve_above = carve_above
        # bfloat16: the convolutions and products under autocast (AMX units run them
        # several times faster than float32 here), the feature maps and the MLP's
        # activations kept in bfloat16; weights, outputs, compositing and losses float32
        self.compute_dtype = compute_dtype
        self.encoder = SpatialEncoder(encoder_weights)
        self.pe_frequencies, self.pe_scale, self.combine_block = pe_frequencies, pe_scale, combine_block
        d_in = 3 + 6 * pe_frequencies
        self.lin_in = nn.Linear(d_in, width)
        # pixelNeRF encodes the point in each input view's camera frame: a view's branch
        # then knows the point's depth along that camera's ray, which its pixel's feature
        # (the first surface the ray meets) alone does not say. The world-frame code
        # stays beside it (the cameras are fixed; it places the table and the walls).
        self.lin_view = nn.Linear(d_in, width) if view_frame else None
        # Image features enter each block before the views are pooled (pixelNeRF's lin_z).
        # A linear map commutes with bilinear sampling (its weights sum to one), so it is
        # applied to the feature maps, as a 1x1 convolution, before sampling: the same
        # model at a fraction of the cost of mapping every sampled point's 512 features.
        self.width = width
        self.lin_z = nn.Conv2d(SpatialEncoder.channels, width * combine_block, 1)
        # The encoder's finest map has half the image's resolution, too coarse for the
        # edges of a 64-pixel view; the input pixels themselves (colour and the one-hot
        # colour-prior mask) enter through a second map at full resolution.
        self.lin_pixel = nn.Conv2d(3 + N_LABELS, width * combine_block, 1)
        self.blocks = nn.ModuleList(ResnetBlock(width) for _ in range(blocks))
        self.head = nn.Linear(width, 4 + N_LABELS)
        self.background = nn.Parameter(torch.zeros(3))  # colour (logit) of rays that leave the volume empty

    def encode(self, images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """images (B, V, 3, H, W) in [0, 1], masks (B, V, H, W) contract labels -> the
        per-block feature inputs of every pixel, channel-last (B, V, H, W, combine_block
        * width): the encoder's maps upsampled bilinearly to full resolution plus the
        pixels' own term."""
        b, v, _, h, w = images.shape
        x = images.flatten(0, 1)
        with self.autocast():
            f = F.interpolate(self.lin_z(self.encoder(x)), size=(h, w), mode="bilinear", align_corners=False)
            onehot = F.one_hot(label_to_class(masks.flatten(0, 1)), N_LABELS).permute(0, 3, 1, 2).to(x)
            pixel = self.lin_pixel(torch.cat([x * 2.0 - 1.0, onehot], 1))
            # in place without autograd: the map is (V, width * combine_block, H, W), 75 MB at the paper's size
            f = f.to(self.compute_dtype)
            f = f + pixel if torch.is_grad_enabled() else f.add_(pixel)
        if self.carve_above is not None:
            # the masks' foreground, dilated by a pixel, rides along as a last channel (0 or 1: exact in bfloat16)
            fg = F.max_pool2d((masks.flatten(0, 1) > 0).to(x)[:, None], 3, stride=1, padding=1)
            f = torch.cat([f, fg.to(f.dtype)], 1)
        return f.permute(0, 2, 3, 1).reshape(b, v, h, w, -1)

    def autocast(self) -> torch.autocast:
        return compute_autocast(self.background.device.type, self.compute_dtype)

    def encode_frame(self, rgb: np.ndarray, masks: np.ndarray) -> torch.Tensor:
        """``encode`` of one frame's views as stored: rgb (V, H, W, 3) and masks (V, H, W)
        uint8 -> (1, V, H, W, C) on the model's device."""
        dev = self.background.device
        x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float()[None].to(dev) / 255.0
        return self.encode(x, torch.from_numpy(masks).long()[None].to(dev))

    def query(
        self, feats: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
        points: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
        """points (B, P, 3) -> colour (B, P, 3) in [0, 1], density (B, P) >= 0 per scene
        unit, label logits (B, P, N_LABELS)."""
        width, height = image_size
        uv, _ = project_points(points, world_to_camera, K)
        z = sample_features(feats, uv, width, height)  # (B, V, P, combine_block * W)
        q = camera_frame(points, world_to_camera) if self.lin_view is not None else None
        if torch.is_grad_enabled():
            out = self._mlp(points, z, q)
        else:  # the same rows, fewer at a time: a slice's activations stay in the core's cache
            rows = max(64, QUERY_ELEMENTS // (z.shape[1] * self.width))
            out = torch.cat([self._mlp(points[:, s : s + rows], z[:, :, s : s + rows],
                                       None if q is None else q[:, :, s : s + rows])
                             for s in range(0, points.shape[1], rows)], 1)  # fmt: skip
        sigma = F.softplus(out[..., 3] - 1.0)
        if self.carve_above is not None:
            # visual hull: above the table, a point on the background of any input view is empty
            hull = z[..., -1].amin(1).clamp(0.0, 1.0)
            sigma = sigma * torch.where(points[..., 2] > self.carve_above, hull, torch.ones_like(hull))
        return torch.sigmoid(out[..., :3]), sigma, out[..., 4:]

    def _mlp(self, points: torch.Tensor, z: torch.Tensor, q: torch.Tensor | None = None) -> torch.Tensor:
        """The fully connected ResNet: points (B, P, 3), their sampled features z (B, V,
        P, C) and, with ``view_frame``, the points in each view's camera frame q (B, V, P,
        3) -> the head's outputs (B, P, 4 + N_LABELS), float32. Without autograd the
        blocks work in place (``ResnetBlock.forward_``: the same values)."""
        grad = torch.is_grad_enabled()
        with self.autocast():
            h = self.lin_in(positional_encoding(points, self.pe_frequencies, self.pe_scale))[:, None]  # (B, 1, P, W)
            if self.lin_view is not None:
                h = h + self.lin_view(positional_encoding(q, self.pe_frequencies, self.pe_scale))  # (B, V, P, W)
            for i, block in enumerate(self.blocks):
                if i == self.combine_block:
                    h = h.mean(1)  # pool the views
                if i < self.combine_block:
                    zi = z[..., i * self.width : (i + 1) * self.width]
                    h = h + zi if grad or i == 0 else h.add_(zi)  # block 0's h is broadcast over the views
                h = block(h) if grad else block.forward_(h)
            if self.combine_block == len(self.blocks):
                h = h.mean(1)  # pool the views
            return self.head(F.relu(h) if grad else relu_(h)).float()


CARVE_ABOVE = 0.02
"""Mask carving leaves points below this height (the table top is z = 0) alone: the
table is background in the masks."""


def build_model(size: PerceptionSizeParams, perception: PerceptionParams, scene: str) -> PixelNeRF:
    """The model of a ``PerceptionSizeParams`` and ``PerceptionParams`` for ``scene``."""
    return PixelNeRF(
        size.width, size.blocks, size.combine_block, perception.pe_frequencies, perception.pe_scale,
        perception.encoder_weights or None, carve_above=CARVE_ABOVE if perception.mask_carving[scene] else None,
        compute_dtype=getattr(torch, size.compute_dtype), view_frame=perception.view_frame,
    )  # fmt: skip
