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

import torch
import torch.nn.functional as F
from torch import nn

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


def project_points(points: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """points (B, P, 3), cameras (V, 4, 4) and (V, 3, 3) -> pixel coordinates (B, V, P, 2)
    as (column, row) and depth (B, V, P), in the data contract's convention."""
    q = torch.einsum("vij,bpj->bvpi", world_to_camera[:, :3, :3], points) + world_to_camera[None, :, None, :3, 3]
    x, y, z = q[..., 0], -q[..., 1], -q[..., 2]
    zs = z.clamp_min(1e-6)
    col = K[None, :, None, 0, 0] * x / zs + K[None, :, None, 0, 2]
    row = K[None, :, None, 1, 1] * y / zs + K[None, :, None, 1, 2]
    return torch.stack([col, row], -1), z


def sample_features(feats: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear features at pixel coordinates: feats (B, V, C, h, w) of images W x H,
    uv (B, V, P, 2) in image pixels -> (B, V, P, C). Pixel (column c, row r) has its
    centre at c + 0.5, r + 0.5; outside the image the border value is used."""
    b, v, c, h, w = feats.shape
    grid = torch.stack([uv[..., 0] / width * 2.0 - 1.0, uv[..., 1] / height * 2.0 - 1.0], -1)
    out = F.grid_sample(
        feats.reshape(b * v, c, h, w), grid.reshape(b * v, -1, 1, 2), mode="bilinear",
        padding_mode="border", align_corners=False,
    )  # fmt: skip
    return out.reshape(b, v, c, -1).permute(0, 1, 3, 2)


class ResnetBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc0, self.fc1 = nn.Linear(width, width), nn.Linear(width, width)
        nn.init.zeros_(self.fc1.weight)  # each block starts as the identity (pixelNeRF)
        nn.init.zeros_(self.fc1.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc1(F.relu(self.fc0(F.relu(x))))


class PixelNeRF(nn.Module):
    def __init__(
        self, width: int, blocks: int, combine_block: int, pe_frequencies: int, pe_scale: float,
        encoder_weights: str | None = None,
    ) -> None:  # fmt: skip
        super().__init__()
        self.encoder = SpatialEncoder(encoder_weights)
        self.pe_frequencies, self.pe_scale, self.combine_block = pe_frequencies, pe_scale, combine_block
        d_in = 3 + 6 * pe_frequencies
        self.lin_in = nn.Linear(d_in, width)
        # Image features enter each block before the views are pooled (pixelNeRF's lin_z).
        # A linear map commutes with bilinear sampling (its weights sum to one), so it is
        # applied to the feature maps, as a 1x1 convolution, before sampling: the same
        # model at a fraction of the cost of mapping every sampled point's 512 features.
        self.width = width
        self.lin_z = nn.Conv2d(SpatialEncoder.channels, width * combine_block, 1)
        self.blocks = nn.ModuleList(ResnetBlock(width) for _ in range(blocks))
        self.head = nn.Linear(width, 4 + N_LABELS)
        self.background = nn.Parameter(torch.zeros(3))  # colour (logit) of rays that leave the volume empty

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, V, 3, H, W) in [0, 1] -> per-block feature maps (B, V, combine_block
        * width, H/2, W/2)."""
        b, v = images.shape[:2]
        f = self.lin_z(self.encoder(images.flatten(0, 1)))
        return f.reshape(b, v, *f.shape[1:])

    def query(
        self, feats: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
        points: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
        """points (B, P, 3) -> colour (B, P, 3) in [0, 1], density (B, P) >= 0 per scene
        unit, label logits (B, P, N_LABELS)."""
        width, height = image_size
        uv, _ = project_points(points, world_to_camera, K)
        z = sample_features(feats, uv, width, height)  # (B, V, P, combine_block * W)
        h = self.lin_in(positional_encoding(points, self.pe_frequencies, self.pe_scale))[:, None]  # (B, 1, P, W)
        for i, block in enumerate(self.blocks):
            if i == self.combine_block:
                h = h.mean(1)  # pool the views
            if i < self.combine_block:
                h = h + z[..., i * self.width : (i + 1) * self.width]
            h = block(h)
        if self.combine_block == len(self.blocks):
            h = h.mean(1)
        out = self.head(F.relu(h))
        return torch.sigmoid(out[..., :3]), F.softplus(out[..., 3] - 1.0), out[..., 4:]


def build_model(size, perception) -> PixelNeRF:
    """The model of a ``PerceptionSizeParams`` and ``PerceptionParams``."""
    return PixelNeRF(
        size.width, size.blocks, size.combine_block, perception.pe_frequencies, perception.pe_scale,
        perception.encoder_weights or None,
    )  # fmt: skip
