"""Camera rays, their near and far planes from the scene's bounds, and volume rendering.

Volume rendering (NeRF, the paper's 3.1): with samples t_1 < ... < t_S on a ray, spacing
delta_i, density sigma_i, the opacity alpha_i = 1 - exp(-sigma_i delta_i), the
transmittance T_i = prod_{j<i} (1 - alpha_j), and the weights w_i = T_i alpha_i; the
colour is sum_i w_i c_i + T_{S+1} c_background. ``composite_naive`` is the same sum
written as a loop, the reference a test compares with.
"""

from __future__ import annotations

import torch
from torch import nn


def pixel_rays(
    pixels: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through pixel centres. pixels (..., 2) as (column, row) integer indices,
    world_to_camera (..., 4, 4), K (..., 3, 3) broadcastable -> origins and unit
    directions (..., 3) in the world frame (the inverse of the contract's projection)."""
    x = (pixels[..., 0] + 0.5 - K[..., 0, 2]) / K[..., 0, 0]
    y = (pixels[..., 1] + 0.5 - K[..., 1, 2]) / K[..., 1, 1]
    d_cam = torch.stack([x, -y, -torch.ones_like(x)], -1)  # camera frame: looks along -z, y up
    rot = world_to_camera[..., :3, :3]
    d = torch.einsum("...ji,...j->...i", rot, d_cam)  # R^T d
    o = -torch.einsum("...ji,...j->...i", rot, world_to_camera[..., :3, 3])  # -R^T t
    return o.expand_as(d), d / d.norm(dim=-1, keepdim=True)


def box_interval(o: torch.Tensor, d: torch.Tensor, bounds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays (..., 3) enter and leave the box ``bounds`` (6,) = xmin, xmax, ymin,
    ymax, zmin, zmax (slab method). A ray that misses it gets near == far."""
    lo, hi = bounds[0::2], bounds[1::2]
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(-1)
    return near, torch.maximum(far, near)


def stratified_samples(
    near: torch.Tensor, far: torch.Tensor, n: int, generator: torch.Generator | None
) -> torch.Tensor:
    """(..., n) depths: one uniform sample in each of n equal bins (midpoints when
    ``generator`` is None, for evaluation)."""
    u = torch.arange(n, dtype=near.dtype, device=near.device)
    if generator is None:
        jitter = torch.full((*near.shape, n), 0.5, dtype=near.dtype, device=near.device)
    else:
        jitter = torch.rand((*near.shape, n), generator=generator, dtype=near.dtype, device=near.device)
    return near[..., None] + (far - near)[..., None] * (u + jitter) / n


def pdf_samples(
    t: torch.Tensor, weights: torch.Tensor, far: torch.Tensor, n: int, generator: torch.Generator | None
) -> torch.Tensor:
    """(..., n) depths drawn from the piecewise-constant density of ``weights`` (..., S)
    over the intervals [t_i, t_i+1] (the last ends at ``far``), by inverting its CDF
    (NeRF's hierarchical sampling); evenly spaced quantiles when ``generator`` is None."""
    edges = torch.cat([t, far[..., None]], -1)  # (..., S + 1)
    w = weights + 1e-5  # an empty ray samples uniformly
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    if generator is None:
        u = (torch.arange(n, dtype=t.dtype, device=t.device) + 0.5) / n
        u = u.expand(*t.shape[:-1], n).contiguous()
    else:
        u = torch.rand((*t.shape[:-1], n), generator=generator, dtype=t.dtype, device=t.device)
    i = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, i - 1), cdf.gather(-1, i)
    e0, e1 = edges.gather(-1, i - 1), edges.gather(-1, i)
    frac = (u - c0) / (c1 - c0).clamp_min(1e-10)
    return e0 + frac.clamp(0, 1) * (e1 - e0)


def composite(
    sigma: torch.Tensor, values: torch.Tensor, t: torch.Tensor, far: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """sigma (..., S), values (..., S, C) at depths t (..., S); the last sample's interval
    ends at ``far``. -> (sum_i w_i values_i (..., C), weights (..., S), final transmittance (...))."""
    delta = torch.diff(t, dim=-1, append=far[..., None])
    alpha = 1.0 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], -1), -1)
    w = alpha * trans[..., :-1]
    return (w[..., None] * values).sum(-2), w, trans[..., -1]


def composite_naive(
    sigma: torch.Tensor, values: torch.Tensor, t: torch.Tensor, far: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """``composite`` as an explicit loop over samples (reference)."""
    out = torch.zeros(values.shape[:-2] + values.shape[-1:], dtype=values.dtype)
    trans = torch.ones(sigma.shape[:-1], dtype=sigma.dtype)
    weights = []
    s = sigma.shape[-1]
    for i in range(s):
        end = t[..., i + 1] if i + 1 < s else far
        alpha = 1.0 - torch.exp(-sigma[..., i] * (end - t[..., i]))
        w = trans * alpha
        out = out + w[..., None] * values[..., i, :]
        weights.append(w)
        trans = trans * (1.0 - alpha)
    return out, torch.stack(weights, -1), trans


def render_rays(
    model: nn.Module, feats: torch.Tensor, world_to_camera: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
    origins: torch.Tensor, dirs: torch.Tensor, bounds: torch.Tensor, samples: int,
    generator: torch.Generator | None, fine_samples: int = 0,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """Render rays (B, R, 3) of B scenes through the field conditioned on ``feats`` (the
    encoded input views, whose cameras are ``world_to_camera`` and ``K``). With
    ``fine_samples``, a first pass without gradients gives the weights from which they are
    drawn, and the coarse and fine samples together are rendered (one field for both).

    Returns rgb (B, R, 3), label probabilities (B, R, N_LABELS) (what leaves the volume
    empty counts as background), depth (B, R) and the final transmittance (B, R)."""
    from intphys.perception.model import N_LABELS

    near, far = box_interval(origins, dirs, bounds)
    t = stratified_samples(near, far, samples, generator)  # (B, R, S)
    b, r, s = t.shape
    if fine_samples:
        with torch.no_grad():
            pts = origins[..., None, :] + t[..., None] * dirs[..., None, :]
            _, sigma, _ = model.query(feats, world_to_camera, K, image_size, pts.reshape(b, r * s, 3))
            _, w, _ = composite(sigma.reshape(b, r, s), t.new_zeros(b, r, s, 0), t, far)
            fine = pdf_samples(t, w, far, fine_samples, generator)
        t = torch.sort(torch.cat([t, fine], -1), -1).values
        s = t.shape[-1]
    pts = origins[..., None, :] + t[..., None] * dirs[..., None, :]
    rgb, sigma, logits = model.query(feats, world_to_camera, K, image_size, pts.reshape(b, r * s, 3))
    values = torch.cat([rgb.reshape(b, r, s, 3), torch.softmax(logits, -1).reshape(b, r, s, N_LABELS)], -1)
    out, w, trans = composite(sigma.reshape(b, r, s), values, t, far)
    colour = out[..., :3] + trans[..., None] * torch.sigmoid(model.background)
    background = torch.nn.functional.one_hot(torch.tensor(0, device=out.device), N_LABELS).to(out)
    probs = out[..., 3:] + trans[..., None] * background
    depth = (w * t).sum(-1) + trans * far
    return {"rgb": colour, "labels": probs, "depth": depth, "transmittance": trans}
