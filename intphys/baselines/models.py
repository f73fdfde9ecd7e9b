"""The baselines of the paper's section 4: NeRF-dy (Li et al. 2021) and a GQN-like
autoencoder (Eslami et al. 2018), each with a latent dynamics model.

Both encode a scene state into one latent vector: every input view (rgb and the one-hot
colour-prior mask, as the paper gives the baselines) goes through the same CNN, its
output is joined with that view's camera, and the views are mean-pooled (NeRF-dy's
multi-view encoder). They differ in the decoder:
- NeRF-dy: a radiance field conditioned on the latent alone (no pixel features), with
  the same volume renderer, label head and grid sampling as ours; so it renders any view
  and decodes to points;
- AE: a deconvolutional network that renders the image a queried camera sees.
The latent dynamics model steps the latent by the known motion of the shapes (the
actions): z_{t+1} = z_t + f(z_t, a_t).

Both compute at the perception module's precision (``compute_dtype``): in bfloat16 the
encoder's convolutions, the field's products and the AE's deconvolutions run under
autocast, with float32 weights, latents, outputs and losses, as ``PixelNeRF`` does; so
the baselines get the same kind of compute as ours.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from intphys.perception.model import N_LABELS, ResnetBlock, compute_autocast, label_to_class, positional_encoding


def camera_code(world_to_camera: torch.Tensor, K: torch.Tensor, width: int) -> torch.Tensor:
    """(V, 16): a camera as the encoder and the AE's decoder see it: the rotation and
    translation of world_to_camera and the intrinsics in units of the image width."""
    k = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], -1) / width
    return torch.cat([world_to_camera[:, :3, :4].reshape(-1, 12), k], -1)


class ViewEncoder(nn.Module):
    """Views (B, V, 3, H, W) in [0, 1], masks (B, V, H, W) contract labels and cameras
    (V, 16) -> one latent (B, D): a CNN per view, joined with the camera, mean-pooled."""

    def __init__(self, channels: tuple[int, ...], latent: int) -> None:
        super().__init__()
        layers, c_in = [], 3 + N_LABELS
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.ReLU()]
            c_in = c
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(4), nn.Flatten())
        self.view_mlp = nn.Sequential(nn.Linear(c_in * 16 + 16, 2 * latent), nn.ReLU(), nn.Linear(2 * latent, latent))

    def forward(self, images: torch.Tensor, masks: torch.Tensor, cameras: torch.Tensor) -> torch.Tensor:
        b, v = images.shape[:2]
        onehot = F.one_hot(label_to_class(masks.flatten(0, 1)), N_LABELS).permute(0, 3, 1, 2).to(images)
        f = self.cnn(torch.cat([images.flatten(0, 1) * 2.0 - 1.0, onehot], 1)).reshape(b, v, -1)
        f = torch.cat([f, cameras[None].expand(b, -1, -1)], -1)
        return self.view_mlp(f).mean(1)


class LatentDynamics(nn.Module):
    """z_{t+1} = z_t + f([z_t, a_t]); f's last layer starts at zero (the state persists)."""

    def __init__(self, latent: int, action: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(latent + action, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, latent))  # fmt: skip
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return z + self.net(torch.cat([z, action], -1))


class _LatentModel(nn.Module):
    """What both baselines share: the encoder, the cameras it was built for, the dynamics."""

    def __init__(self, channels: Sequence[int], latent: int, action: int, dyn_hidden: int, cameras: torch.Tensor,
                 input_views: list[int], image_size: tuple[int, int],
                 compute_dtype: torch.dtype = torch.float32) -> None:  # fmt: skip
        super().__init__()
        self.compute_dtype = compute_dtype
        self.encoder = ViewEncoder(tuple(channels), latent)
        self.dynamics = LatentDynamics(latent, action, dyn_hidden)
        self.register_buffer("cameras", cameras)  # (V, 16) every view's code
        self.input_views = list(input_views)
        self.image_size = image_size  # (width, height)

    def autocast(self) -> torch.autocast:
        return compute_autocast(self.cameras.device.type, self.compute_dtype)

    def encode(self, images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """Input views (B, Vin, 3, H, W), masks (B, Vin, H, W) -> latents (B, D), float32."""
        with self.autocast():
            return self.encoder(images, masks, self.cameras[self.input_views]).float()

    def encode_frame(self, rgb: np.ndarray, masks: np.ndarray) -> torch.Tensor:
        """``encode`` of one frame's input views as stored, uint8 (Vin, H, W, 3) and (Vin, H, W) -> (1, D)."""
        dev = self.cameras.device
        x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float()[None].to(dev) / 255.0
        return self.encode(x, torch.from_numpy(masks).long()[None].to(dev))


class NeRFDy(_LatentModel):
    """NeRF-dy: a radiance field conditioned on one latent vector. ``query`` has the
    signature of ``PixelNeRF.query`` (the cameras are unused), so the volume renderer,
    the held-out-view metrics and the grid extraction take either model."""

    def __init__(self, channels: Sequence[int], latent: int, action: int, dyn_hidden: int, cameras: torch.Tensor,
                 input_views: list[int], image_size: tuple[int, int], width: int, blocks: int,
                 pe_frequencies: int, pe_scale: float, compute_dtype: torch.dtype = torch.float32) -> None:  # fmt: skip
        super().__init__(channels, latent, action, dyn_hidden, cameras, input_views, image_size, compute_dtype)
        self.pe_frequencies, self.pe_scale = pe_frequencies, pe_scale
        self.lin_in = nn.Linear(3 + 6 * pe_frequencies, width)
        self.lin_z = nn.ModuleList(nn.Linear(latent, width) for _ in range(blocks))  # the latent enters every block
        self.blocks = nn.ModuleList(ResnetBlock(width) for _ in range(blocks))
        self.head = nn.Linear(width, 4 + N_LABELS)
        self.background = nn.Parameter(torch.zeros(3))

    def query(
        self, feats: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
        points: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
        """latents ``feats`` (B, D), points (B, P, 3) -> colour (B, P, 3), density (B, P), label logits."""
        with self.autocast():
            h = self.lin_in(positional_encoding(points, self.pe_frequencies, self.pe_scale))
            for lin_z, block in zip(self.lin_z, self.blocks, strict=True):
                h = block(h + lin_z(feats)[:, None])
            out = self.head(F.relu(h)).float()
        return torch.sigmoid(out[..., :3]), F.softplus(out[..., 3] - 1.0), out[..., 4:]


class AutoEncoder(_LatentModel):
    """The GQN-like autoencoder: the latent and a queried camera -> that camera's image."""

    def __init__(self, channels: Sequence[int], latent: int, action: int, dyn_hidden: int, cameras: torch.Tensor,
                 input_views: list[int], image_size: tuple[int, int],
                 compute_dtype: torch.dtype = torch.float32) -> None:  # fmt: skip
        super().__init__(channels, latent, action, dyn_hidden, cameras, input_views, image_size, compute_dtype)
        self.c0 = channels[-1]
        self.fc = nn.Sequential(nn.Linear(latent + 16, 2 * latent), nn.ReLU(), nn.Linear(2 * latent, self.c0 * 16))
        ups, c_in = [], self.c0
        for c in reversed(channels[:-1]):
            ups += [nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1), nn.ReLU()]
            c_in = c
        ups += [nn.ConvTranspose2d(c_in, 3, 4, stride=2, padding=1)]
        self.deconv = nn.Sequential(*ups)

    def decode(self, z: torch.Tensor, views: torch.Tensor) -> torch.Tensor:
        """latents (B, D), view indices (B, T) -> images (B, T, 3, H, W) in [0, 1]."""
        b, t = views.shape
        x = torch.cat([z[:, None].expand(-1, t, -1), self.cameras[views]], -1).flatten(0, 1)
        with self.autocast():
            x = self.deconv(F.relu(self.fc(x)).reshape(b * t, self.c0, 4, 4)).float()
        w, h = self.image_size
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
        return torch.sigmoid(x).reshape(b, t, 3, h, w)
