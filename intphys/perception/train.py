"""Training the perception module: the loop, its checkpoint, resume and the NaN guard.

The loop reads top to bottom: sample frames and rays, render, loss, step; validate every
``val_every`` steps (the learning rate drops by ``lr_factor`` after ``lr_patience``
checks without improvement); checkpoint every ``checkpoint_every`` steps. The
checkpoint is one file holding the config, step, model, optimiser, scheduler and every
RNG state, written atomically, so a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from intphys.config import SSIM_WINDOW, Params
from intphys.perception.data import Batch, FrameRef, FrameSource, make_batch
from intphys.perception.model import PixelNeRF, build_model, label_to_class
from intphys.perception.rays import box_interval, pixel_rays, render_rays

log = logging.getLogger("intphys.perception")


class TrainingError(RuntimeError):
    """Training cannot go on (a non-finite loss or gradient, a mismatched checkpoint)."""


def training_config(p: Params, scene: str, width: int, height: int) -> dict[str, Any]:
    """Everything that decides the trained weights; a checkpoint resumes only under the
    same values. (Device and thread count are left out: they change speed, not the run.)"""
    per = dataclasses.asdict(p.perception)
    for k in ("device", "threads", "sizes"):
        per.pop(k)
    per["bounds"] = list(p.perception.bounds[scene])
    per["mask_carving"] = p.perception.mask_carving[scene]
    if not per["view_frame"]:  # as every checkpoint before the key was trained: they stay valid
        per.pop("view_frame")
    size = dataclasses.asdict(p.perception.sizes[p.scale])
    for k in RESUMABLE:
        size.pop(k)
    if size["compute_dtype"] == "float32":  # as every checkpoint before the key was trained: they stay valid
        size.pop("compute_dtype")
    if size["ssim_weight"] == 0:  # L2 alone, as every checkpoint before the SSIM loss: they stay valid
        for k in ("ssim_weight", "ssim_patches"):
            size.pop(k)
        per.pop("ssim_patch")
    return {
        "scene": scene,
        "seed": p.seed,
        "scale": p.scale,
        "image_size": [width, height],
        "perception": _plain(per),
        "size": _plain(size),
    }


RESUMABLE = ("steps", "checkpoint_every", "eval_frames_per_trajectory")
"""Size params a checkpoint may resume under other values of: more steps continue a run."""


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configs."""
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out += config_diff(a[k], b[k], key + ".")
        elif a.get(k) != b.get(k):
            out.append(key)
    return out


# --- loss ----------------------------------------------------------------------------
def gaussian_window(size: int, sigma: float = 1.5) -> torch.Tensor:
    """A normalised 1D Gaussian of ``size`` taps."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return (g / g.sum()).float()


def patch_ssim(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of image patches a, b (N, p, p, C) in [0, 1]: Wang et al.'s statistics
    under a separable Gaussian window, at every position where it fits inside the patch,
    averaged over positions, channels and patches (the metric's, scikit-image's with
    ``use_sample_covariance=False``, on an ``window``-tap window)."""
    c = a.shape[-1]
    g = gaussian_window(window, sigma).to(a)
    x = torch.cat([a, b, a * a, b * b, a * b], -1).permute(0, 3, 1, 2)  # (N, 5C, p, p)
    x = F.conv2d(x, g.view(1, 1, 1, -1).expand(5 * c, 1, 1, window), groups=5 * c)  # along columns
    x = F.conv2d(x, g.view(1, 1, -1, 1).expand(5 * c, 1, window, 1), groups=5 * c)  # along rows
    mu_a, mu_b, aa, bb, ab = x.split(c, 1)
    c1, c2 = 0.01**2, 0.03**2
    va, vb, cov = aa - mu_a**2, bb - mu_b**2, ab - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (va + vb + c2))
    return s.mean()


def patch_ssim_naive(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW, sigma: float = 1.5) -> torch.Tensor:
    """``patch_ssim`` window by window (reference)."""
    g = gaussian_window(window, sigma).double()
    w2 = g[:, None] * g[None, :]
    vals = []
    for k in range(a.shape[0]):
        for ch in range(a.shape[-1]):
            x, y = a[k, ..., ch].double(), b[k, ..., ch].double()
            for i in range(a.shape[1] - window + 1):
                for j in range(a.shape[2] - window + 1):
                    px, py = x[i : i + window, j : j + window], y[i : i + window, j : j + window]
                    mx, my = (w2 * px).sum(), (w2 * py).sum()
                    vx, vy = (w2 * (px - mx) ** 2).sum(), (w2 * (py - my) ** 2).sum()
                    cxy = (w2 * (px - mx) * (py - my)).sum()
                    c1, c2 = 0.01**2, 0.03**2
                    vals.append(((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2)))
    return torch.stack(vals).mean().to(a.dtype)


def batch_loss(
    model: PixelNeRF, batch: Batch, w2c: torch.Tensor, K: torch.Tensor, input_views: list[int],
    bounds: torch.Tensor, samples: int, label_weight: float, generator: torch.Generator | None,
    fine_samples: int = 0, ssim_weight: float = 0.0, patches: int = 0, patch: int = 0,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """Photometric L2 and rendered-label cross-entropy on a batch's target rays; with
    ``patches``, plus ``ssim_weight`` times 1 - SSIM of the ``patches`` patches of
    ``patch`` pixels that end each frame's rays (``make_batch``)."""
    feats = model.encode(batch.images, batch.masks)
    o, d = pixel_rays(batch.pixels, w2c[batch.views], K[batch.views])
    size = (batch.images.shape[-1], batch.images.shape[-2])
    out = render_rays(model, feats, w2c[input_views], K[input_views], size, o, d, bounds, samples, generator,
                      fine_samples)  # fmt: skip
    rgb = torch.mean((out["rgb"] - batch.rgb) ** 2)
    target = label_to_class(batch.labels)
    label = -torch.log(out["labels"].gather(-1, target[..., None]).clamp_min(1e-6)).mean()
    losses = {"rgb": rgb, "label": label, "total": rgb + label_weight * label}
    if patches:
        k = patches * patch * patch
        shape = (-1, patch, patch, 3)
        ssim = patch_ssim(out["rgb"][:, -k:].reshape(shape), batch.rgb[:, -k:].reshape(shape))
        losses["ssim"] = 1.0 - ssim
        losses["total"] = losses["total"] + ssim_weight * losses["ssim"]
    return losses


def background_colour(
    source: FrameSource, refs: list[FrameRef], w2c: torch.Tensor, K: torch.Tensor, views: list[int],
    bounds: torch.Tensor,
) -> torch.Tensor | None:  # fmt: skip
    """Median colour (3,) in [0, 1] of the pixels of ``views`` whose rays miss the
    bounds, over ``refs``; None when every ray meets them. Those pixels show only the
    background, which the field starts from: Adam moves a parameter by about the
    learning rate per step, too slowly to learn it from 0.5 in a short run."""
    h, w = source.height, source.width
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pix = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)
    miss = []
    for v in views:
        o, d = pixel_rays(pix, w2c[v], K[v])
        near, far = box_interval(o, d, bounds)
        miss.append((far - near <= 0).reshape(h, w).numpy())
    if not any(m.any() for m in miss):
        return None
    colours = [source.get(r)[0][v][miss[i]] for r in refs for i, v in enumerate(views)]
    return torch.from_numpy(np.median(np.concatenate(colours), 0).astype(np.float32) / 255.0)


def psnr(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


# --- checkpoint -------------------------------------------------------------------
def save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically: a temp sibling, then rename; an interrupted save leaves the old file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def rng_state(rng: np.random.Generator, gen: torch.Generator) -> dict:
    state = {
        "numpy": rng.bit_generator.state,
        "torch_sampler": gen.get_state(),
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, rng: np.random.Generator, gen: torch.Generator) -> None:
    """Restore ``rng_state``'s states; a sampler state of another device is refused
    before anything is restored: the config leaves the device out (it changes speed on one
    machine), but a CUDA generator's state is not a CPU one's, and the same run resumed on
    another device would draw other rays."""
    saved, here = state["torch_sampler"], gen.get_state()
    if saved.numel() != here.numel():
        raise TrainingError(f"the checkpoint's ray sampler is of another device ({saved.numel()}-byte state, "
                            f"{here.numel()} bytes on {gen.device}): resume it on the device it was trained "
                            "on, or delete it to train from scratch")  # fmt: skip
    rng.bit_generator.state = state["numpy"]
    gen.set_state(saved)
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():  # as many GPUs as this machine has
        torch.cuda.set_rng_state_all(state["cuda"][: torch.cuda.device_count()])


def load_matching(path: Path, config: dict, data: dict[str, str] | None = None) -> dict:
    """A checkpoint's state, refused (naming the keys) when made under another config, or,
    given ``data`` (store role -> ``store_digest``), when trained on other data: a persisted
    checkpoint outlives the stores it was trained on, and DVC reruns a stage whose input
    store changed even when its params did not."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    diff = config_diff(state["config"], config)
    if diff:
        raise TrainingError(f"{path}: made with other values of {', '.join(diff)}; "
                            "delete it to train from scratch with the new params")  # fmt: skip
    if data is not None:
        had = state.get("data", {})
        changed = sorted(k for k in set(had) | set(data) if had.get(k) != data.get(k))
        if changed:
            raise TrainingError(f"{path}: trained on other data (the {', '.join(changed)} store changed); "
                                "delete it to train from scratch on the new data")  # fmt: skip
    return state


def guarded_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, losses: dict[str, torch.Tensor],
                 step: int, checkpoint: Path) -> None:  # fmt: skip
    """Backward of ``losses["total"]`` and one optimiser step, stopped with an error naming
    the step (and the loss term or parameter) on a non-finite loss or gradient."""
    for name, value in losses.items():
        if not torch.isfinite(value):
            raise TrainingError(f"step {step + 1}: the {name} loss is {value.item()}; "
                                f"the last good checkpoint is {checkpoint}")  # fmt: skip
    optimizer.zero_grad(set_to_none=True)
    losses["total"].backward()
    for name, prm in model.named_parameters():
        if prm.grad is not None and not torch.isfinite(prm.grad).all():
            total = float(losses["total"])
            raise TrainingError(f"step {step + 1}: non-finite gradient of {name} (loss {total:.4g}); "
                                f"the last good checkpoint is {checkpoint}")  # fmt: skip
    optimizer.step()


@dataclasses.dataclass
class Trainer:
    """Everything one training run needs, built by the stage."""

    params: Params
    scene: str
    source: FrameSource
    train_frames: list[FrameRef]
    val_frames: list[FrameRef]
    world_to_camera: torch.Tensor  # (V, 4, 4)
    intrinsics: torch.Tensor  # (V, 3, 3)
    checkpoint: Path
    on_log: Callable[[int, dict[str, float]], None] | None = None
    device: str = "cpu"
    data: dict[str, str] = dataclasses.field(default_factory=dict)
    """Store role -> ``store_digest`` of the stores it trains on; a resume checks them."""

    def __post_init__(self) -> None:
        p = self.params
        self.size = p.perception.sizes[p.scale]
        self.config = training_config(p, self.scene, self.source.width, self.source.height)
        self.input_views = list(p.perception.input_views)
        dev = torch.device(self.device)
        self.bounds = torch.tensor(p.perception.bounds[self.scene], dtype=torch.float32, device=dev)
        self.world_to_camera, self.intrinsics = self.world_to_camera.to(dev), self.intrinsics.to(dev)
        torch.manual_seed(p.seed)
        random.seed(p.seed)
        self.model = build_model(self.size, p.perception, self.scene)
        targets = [v for v in range(self.source.views) if v not in self.input_views]
        step = max(1, len(self.train_frames) // 64)
        bg = background_colour(self.source, self.train_frames[::step], self.world_to_camera.cpu(),
                                self.intrinsics.cpu(), targets, self.bounds.cpu())  # fmt: skip
        if bg is not None:
            with torch.no_grad():
                self.model.background.copy_(torch.logit(bg.clamp(0.02, 0.98)))
        self.model = self.model.to(dev)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.size.learning_rate)
        # torch counts "bad" checks beyond the patience; the paper reduces on the 3rd
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, mode="min", factor=p.perception.lr_factor, patience=p.perception.lr_patience - 1
        )
        self.rng = np.random.default_rng(np.random.SeedSequence([p.seed, 4242]))
        self.gen = torch.Generator(device=dev).manual_seed(p.seed)
        self.step = 0
        self.best_val = math.inf
        # a fixed validation batch: the same rays at every check, 4x a step's per frame,
        # so that the learning-rate schedule follows the model and not the draw
        vrng = np.random.default_rng(np.random.SeedSequence([p.seed, 777]))
        n_val = min(8, len(self.val_frames))
        refs = [self.val_frames[i] for i in sorted(vrng.choice(len(self.val_frames), n_val, replace=False))]
        self.val_batch = make_batch(self.source, refs, p.perception.input_views, 4 * self.size.rays_per_frame,
                                    p.perception.foreground_fraction, vrng).to(dev)  # fmt: skip

    # --- state ------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "config": self.config,
            "step": self.step,
            "best_val": self.best_val,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(self.rng, self.gen),
            "data": self.data,
        }

    def resume(self) -> bool:
        """Load the checkpoint if there is one; refuse one made under another config."""
        if not self.checkpoint.exists():
            return False
        state = load_matching(self.checkpoint, self.config, self.data)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"], self.rng, self.gen)
        self.step, self.best_val = state["step"], state["best_val"]
        log.info("%s: resumed from %s at step %d", self.scene, self.checkpoint, self.step)
        return True

    # --- the loop ---------------------------------------------------------------
    def loss(self, batch: Batch, generator: torch.Generator | None, patches: int = 0) -> dict[str, torch.Tensor]:
        """The batch's losses; the patch SSIM term over its last ``patches`` patches (none
        in validation, whose batch is random rays, so the schedule follows the L2)."""
        pp = self.params.perception
        return batch_loss(self.model, batch, self.world_to_camera, self.intrinsics, self.input_views, self.bounds,
                          self.size.samples_per_ray, pp.label_loss_weight, generator,
                          self.size.fine_samples_per_ray, self.size.ssim_weight, patches, pp.ssim_patch)  # fmt: skip

    def validate(self) -> float:
        self.model.eval()
        with torch.no_grad():
            loss = self.loss(self.val_batch, None)
        self.model.train()
        return float(loss["rgb"])

    def train_step(self) -> dict[str, float]:
        pp = self.params.perception
        idx = self.rng.choice(len(self.train_frames), self.size.batch_frames, replace=False)
        patches = self.size.ssim_patches if self.size.ssim_weight > 0 else 0
        batch = make_batch(self.source, [self.train_frames[i] for i in idx], pp.input_views,
                           self.size.rays_per_frame, pp.foreground_fraction, self.rng, patches,
                           pp.ssim_patch)  # fmt: skip
        losses = self.loss(batch.to(self.device), self.gen, patches)
        guarded_step(self.model, self.optimizer, losses, self.step, self.checkpoint)
        self.step += 1
        return {k: v.item() for k, v in losses.items()}

    def run(self, progress: Callable[[int], None] | None = None) -> None:
        """Train to ``steps``, from the checkpoint if there is one."""
        self.model.train()
        while self.step < self.size.steps:
            losses = self.train_step()
            row = {"train/loss": losses["total"], "train/rgb_mse": losses["rgb"], "train/psnr": psnr(losses["rgb"]),
                   "train/label_nll": losses["label"]}  # fmt: skip
            if "ssim" in losses:
                row["train/one_minus_ssim"] = losses["ssim"]
            if self.step % self.size.val_every == 0:  # on a fixed schedule, so a resumed run decides alike
                val = self.validate()
                self.scheduler.step(val)
                self.best_val = min(self.best_val, val)
                row.update({"val/rgb_mse": val, "val/psnr": psnr(val), "lr": self.optimizer.param_groups[0]["lr"]})
            if self.on_log is not None:
                self.on_log(self.step, row)
            if self.step % self.size.checkpoint_every == 0 or self.step == self.size.steps:
                save_checkpoint(self.checkpoint, self.state())
            if progress is not None:
                progress(self.step)
