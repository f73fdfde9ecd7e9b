"""Training the baselines in two phases, as the paper describes the AE ("first learns
scene representations through per-frame image reconstruction, and then it learns a
dynamics model on top of the learned latent representations") and as NeRF-dy trains:

1. ``steps`` steps of the representation: encoder and decoder on per-frame
   reconstruction of the target views (NeRF-dy: the photometric and label loss of our
   perception module on the same rays; AE: the L2 of the whole decoded images);
2. ``dynamics_steps`` steps of the latent dynamics on the frozen encoder's latents of
   the training frames: multi-step rollouts driven by the shapes' known motion, the L2
   between each predicted latent and the encoded one, summed over the steps.

One checkpoint holds both phases' optimisers; resume, the config check and the NaN guard
are those of the perception trainer.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from intphys.baselines.models import AutoEncoder, NeRFDy, camera_code
from intphys.config import Params
from intphys.perception.data import Batch, FrameRef, FrameSource, make_batch
from intphys.perception.train import (
    TrainingError,
    _plain,
    background_colour,
    batch_loss,
    guarded_step,
    load_matching,
    rng_state,
    save_checkpoint,
    set_rng_state,
)

log = logging.getLogger("intphys.baselines")

MODELS = ("nerfdy", "ae")


def shape_actions(poses: np.ndarray) -> np.ndarray:
    """(F, A) actions from the shapes' poses (F, S, 4, 4) (shape 0, the table, is
    static): per moving shape its pose at t and its change to t + 1 (zero at the end),
    rotation and translation, as 12 + 12 numbers."""
    m = poses[:, 1:, :3, :4].reshape(len(poses), -1)
    delta = np.concatenate([m[1:] - m[:-1], np.zeros_like(m[:1])], 0)
    return np.concatenate([m, delta], 1).astype(np.float32)


def read_actions(sim: zarr.Group, trajs: list[str]) -> dict[str, np.ndarray]:
    return {t: shape_actions(sim[f"trajectories/{t}/shapes/pose"][...]) for t in trajs}


def training_config(p: Params, scene: str, model: str, width: int, height: int) -> dict[str, Any]:
    """Everything that decides the trained weights (device and threads left out)."""
    bp = dataclasses.asdict(p.baselines)
    for k in ("device", "threads", "sizes"):
        bp.pop(k)
    size = dataclasses.asdict(p.baselines.sizes[p.scale])
    size.pop("checkpoint_every")
    pp = p.perception
    dtype = pp.sizes[p.scale].compute_dtype
    if dtype != "float32":  # the models as they were before the precision: float32 checkpoints stay valid
        size["compute_dtype"] = dtype
    return _plain({"scene": scene, "model": model, "seed": p.seed, "scale": p.scale, "image_size": [width, height],
                   "baselines": bp, "size": size, "input_views": list(pp.input_views),
                   "bounds": list(pp.bounds[scene]), "pe_frequencies": pp.pe_frequencies, "pe_scale": pp.pe_scale,
                   "label_loss_weight": pp.label_loss_weight, "foreground_fraction": pp.foreground_fraction,
                   "val_frame_stride": pp.val_frame_stride})  # fmt: skip


def build_model(p: Params, scene: str, model: str, w2c: torch.Tensor, K: torch.Tensor, width: int, height: int,
                action_dim: int) -> NeRFDy | AutoEncoder:  # fmt: skip
    bp, size = p.baselines, p.baselines.sizes[p.scale]
    dtype = getattr(torch, p.perception.sizes[p.scale].compute_dtype)  # the same compute as ours
    common = (bp.encoder_channels, size.latent, action_dim, bp.dynamics_hidden, camera_code(w2c, K, width),
              list(p.perception.input_views), (width, height))  # fmt: skip
    if model == "nerfdy":
        return NeRFDy(*common, size.nerf_width, size.nerf_blocks, p.perception.pe_frequencies, p.perception.pe_scale,
                      dtype)  # fmt: skip
    if model == "ae":
        return AutoEncoder(*common, dtype)
    raise ValueError(f"unknown baseline {model!r}; expected one of {MODELS}")


def image_loss(model: AutoEncoder, source: FrameSource, refs: list[FrameRef], targets: list[int],
               device: str) -> dict[str, torch.Tensor]:  # fmt: skip
    """The AE's L2 over the whole decoded target views of ``refs``."""
    imgs, masks, truth = [], [], []
    for ref in refs:
        rgb, mask = source.get(ref)
        imgs.append(rgb[model.input_views])
        masks.append(mask[model.input_views])
        truth.append(rgb[targets])
    x = torch.from_numpy(np.stack(imgs)).permute(0, 1, 4, 2, 3).float().to(device) / 255.0
    y = torch.from_numpy(np.stack(truth)).permute(0, 1, 4, 2, 3).float().to(device) / 255.0
    z = model.encode(x, torch.from_numpy(np.stack(masks)).long().to(device))
    views = torch.tensor(targets, device=device).expand(len(refs), -1)
    rgb = torch.mean((model.decode(z, views) - y) ** 2)
    return {"rgb": rgb, "total": rgb}


@dataclasses.dataclass
class Trainer:
    params: Params
    scene: str
    model_name: str
    source: FrameSource
    train_frames: list[FrameRef]
    val_frames: list[FrameRef]
    actions: dict[str, np.ndarray]
    """(F, A) per training trajectory."""
    world_to_camera: torch.Tensor
    intrinsics: torch.Tensor
    checkpoint: Path
    on_log: Callable[[int, dict[str, float]], None] | None = None
    device: str = "cpu"
    data: dict[str, str] = dataclasses.field(default_factory=dict)
    """Store role -> ``store_digest`` of the stores it trains on; a resume checks them."""

    def __post_init__(self) -> None:
        p = self.params
        self.size = p.baselines.sizes[p.scale]
        w, h = self.source.width, self.source.height
        self.config = training_config(p, self.scene, self.model_name, w, h)
        self.input_views = list(p.perception.input_views)
        self.targets = [v for v in range(self.source.views) if v not in self.input_views]
        dev = torch.device(self.device)
        self.bounds = torch.tensor(p.perception.bounds[self.scene], dtype=torch.float32, device=dev)
        torch.manual_seed(p.seed)
        random.seed(p.seed)
        action_dim = next(iter(self.actions.values())).shape[1]
        self.model = build_model(p, self.scene, self.model_name, self.world_to_camera, self.intrinsics, w, h,
                                 action_dim)  # fmt: skip
        all_actions = np.concatenate(list(self.actions.values()))
        # actions enter the dynamics standardised (the poses' deltas are a hundredth of the poses)
        self.model.register_buffer("action_mean", torch.from_numpy(all_actions.mean(0)))
        self.model.register_buffer("action_std", torch.from_numpy(all_actions.std(0) + 1e-6))
        if self.model_name == "nerfdy":
            step = max(1, len(self.train_frames) // 64)
            bg = background_colour(self.source, self.train_frames[::step], self.world_to_camera, self.intrinsics,
                                   self.targets, self.bounds.cpu())  # fmt: skip
            if bg is not None:
                with torch.no_grad():
                    self.model.background.copy_(torch.logit(bg.clamp(0.02, 0.98)))
        self.model = self.model.to(dev)
        self.w2c, self.K = self.world_to_camera.to(dev), self.intrinsics.to(dev)
        rep = [prm for n, prm in self.model.named_parameters() if not n.startswith("dynamics.")]
        self.optimizer = torch.optim.Adam(rep, lr=self.size.learning_rate)
        self.dyn_optimizer = torch.optim.Adam(self.model.dynamics.parameters(), lr=self.size.dynamics_learning_rate)
        bp = p.baselines
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(self.optimizer, factor=bp.lr_factor,
                                                                    patience=bp.lr_patience - 1)  # fmt: skip
        self.dyn_scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(self.dyn_optimizer, factor=bp.lr_factor,
                                                                        patience=bp.lr_patience - 1)  # fmt: skip
        self.rng = np.random.default_rng(np.random.SeedSequence([p.seed, 5151]))
        self.gen = torch.Generator(device=dev).manual_seed(p.seed)
        self.step = 0
        self.best_val = math.inf
        self.best_dyn_val = math.inf
        # training seconds behind the saved steps, summed over resumed runs (None: a
        # checkpoint from before the count); the time of steps lost to an interruption
        # is not counted, as those steps are trained again
        self.seconds: float | None = 0.0
        self._run_start: float | None = None
        vrng = np.random.default_rng(np.random.SeedSequence([p.seed, 777]))
        n_val = min(8, len(self.val_frames))
        self.val_refs = [self.val_frames[i] for i in sorted(vrng.choice(len(self.val_frames), n_val, replace=False))]
        self.val_batch = make_batch(self.source, self.val_refs, p.perception.input_views, 4 * self.size.rays_per_frame,
                                    p.perception.foreground_fraction, vrng).to(dev)  # fmt: skip
        self._latents: dict[str, torch.Tensor] | None = None
        self._tables: tuple | None = None

    def elapsed(self) -> float | None:
        """Training seconds of all runs up to now (None when an earlier run's are unknown)."""
        if self.seconds is None:
            return None
        return self.seconds + (time.perf_counter() - self._run_start if self._run_start is not None else 0.0)

    @property
    def total_steps(self) -> int:
        return self.size.steps + self.size.dynamics_steps

    def state(self) -> dict:
        return {"config": self.config, "step": self.step, "best_val": self.best_val, "best_dyn_val": self.best_dyn_val,
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "dyn_optimizer": self.dyn_optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "dyn_scheduler": self.dyn_scheduler.state_dict(), "rng": rng_state(self.rng, self.gen),
                "data": self.data, "seconds": self.elapsed()}  # fmt: skip

    def resume(self) -> bool:
        if not self.checkpoint.exists():
            return False
        state = load_matching(self.checkpoint, self.config, self.data)
        self.model.load_state_dict(state["model"])
        for name in ("optimizer", "dyn_optimizer", "scheduler", "dyn_scheduler"):
            getattr(self, name).load_state_dict(state[name])
        set_rng_state(state["rng"], self.rng, self.gen)
        self.step, self.best_val, self.best_dyn_val = state["step"], state["best_val"], state["best_dyn_val"]
        self.seconds = state.get("seconds")  # absent in checkpoints written before the count
        log.info("%s %s: resumed from %s at step %d", self.scene, self.model_name, self.checkpoint, self.step)
        return True

    # --- phase 1: the representation -----------------------------------------------
    def recon_loss(self, refs: list[FrameRef], generator: torch.Generator | None, batch: Batch | None = None) -> dict:
        if self.model_name == "ae":
            return image_loss(self.model, self.source, refs, self.targets, self.device)
        pp = self.params.perception
        if batch is None:
            batch = make_batch(self.source, refs, pp.input_views, self.size.rays_per_frame, pp.foreground_fraction,
                               self.rng).to(self.device)  # fmt: skip
        return batch_loss(self.model, batch, self.w2c, self.K, self.input_views, self.bounds,
                          self.size.samples_per_ray, pp.label_loss_weight, generator)  # fmt: skip

    def validate(self) -> float:
        self.model.eval()
        with torch.no_grad():
            loss = self.recon_loss(self.val_refs, None, self.val_batch)
        self.model.train()
        return float(loss["rgb"])

    # --- phase 2: the latent dynamics -----------------------------------------------
    def latents(self) -> dict[str, torch.Tensor]:
        """The frozen encoder's latent of every frame of every training trajectory (F, D)."""
        if self._latents is None:
            self.model.eval()
            out = {}
            with torch.no_grad():
                for traj in self.source.trajs:
                    zs = [self.model.encode_frame(*(a[self.input_views] for a in self.source.get(FrameRef(traj, f))))
                          for f in range(self.source.frames)]  # fmt: skip
                    out[traj] = torch.cat(zs)
            self.model.train()
            self._latents = out
        return self._latents

    def action(self, traj: str, t: np.ndarray) -> torch.Tensor:
        a = torch.from_numpy(self.actions[traj][t]).to(self.device)
        return (a - self.model.action_mean) / self.model.action_std

    def tables(self) -> tuple[dict[str, int], torch.Tensor, torch.Tensor]:
        """(trajectory -> row, latents (T, F, D), standardised actions (T, F, A)) of the
        training trajectories: a batch of windows is then two gathers per rollout step,
        not two stacks of 32 rows each (the phase's steps were mostly Python)."""
        if self._tables is None:  # built once, as the latents it stacks
            zs = self.latents()
            acts = torch.stack([self.action(tr, np.arange(len(zs[tr]))) for tr in zs])
            self._tables = ({tr: i for i, tr in enumerate(zs)}, torch.stack(list(zs.values())), acts)
        return self._tables

    def dynamics_loss(self, windows: list[tuple[str, int]]) -> torch.Tensor:
        """Summed over the rollout's steps, mean over windows: |z_hat_{t+k} - z_{t+k}|^2 / D."""
        rows, zs, acts = self.tables()
        ti = torch.tensor([rows[tr] for tr, _ in windows], device=zs.device)
        t0 = torch.tensor([t for _, t in windows], device=zs.device)
        z = zs[ti, t0]
        loss = z.new_zeros(())
        for k in range(self.size.dynamics_rollout_steps):
            z = self.model.dynamics(z, acts[ti, t0 + k])
            loss = loss + torch.mean((z - zs[ti, t0 + k + 1]) ** 2)
        return loss

    def dynamics_loss_naive(self, windows: list[tuple[str, int]]) -> torch.Tensor:
        """``dynamics_loss`` window by window (the reference the tests hold it to)."""
        zs = self.latents()
        k_max = self.size.dynamics_rollout_steps
        z = torch.stack([zs[tr][t] for tr, t in windows])
        loss = z.new_zeros(())
        for k in range(k_max):
            a = torch.stack([self.action(tr, np.asarray(t + k)) for tr, t in windows])
            z = self.model.dynamics(z, a)
            target = torch.stack([zs[tr][t + k + 1] for tr, t in windows])
            loss = loss + torch.mean((z - target) ** 2)
        return loss

    def windows(self, val: bool) -> list[tuple[str, int]]:
        """Rollout windows of the training trajectories; those starting on a validation
        frame (every ``val_frame_stride``-th) validate."""
        stride, k = self.params.perception.val_frame_stride, self.size.dynamics_rollout_steps
        return [(tr, t) for tr in self.source.trajs for t in range(self.source.frames - k) if (t % stride == 0) == val]

    # --- the loop -------------------------------------------------------------------
    def run(self, progress: Callable[[int], None] | None = None) -> None:
        self.model.train()
        self._run_start = time.perf_counter()
        dyn_train = self.windows(val=False)
        dyn_val = self.windows(val=True) or dyn_train
        while self.step < self.total_steps:
            if self.step < self.size.steps:
                idx = self.rng.choice(len(self.train_frames), self.size.batch_frames, replace=False)
                losses = self.recon_loss([self.train_frames[i] for i in idx], self.gen)
                guarded_step(self.model, self.optimizer, losses, self.step, self.checkpoint)
                row = {f"train/{k}": v.item() for k, v in losses.items()}
                val_fn, sched, key = self.validate, self.scheduler, "best_val"
            else:
                idx = self.rng.choice(len(dyn_train), min(self.size.dynamics_batch, len(dyn_train)), replace=False)
                loss = self.dynamics_loss([dyn_train[i] for i in idx])
                guarded_step(self.model, self.dyn_optimizer, {"total": loss}, self.step, self.checkpoint)
                row = {"train/latent_mse": loss.item()}
                sched, key = self.dyn_scheduler, "best_dyn_val"

                def val_fn() -> float:
                    with torch.no_grad():
                        return float(self.dynamics_loss(dyn_val))
            self.step += 1
            if self.step % self.size.val_every == 0 or self.step in (self.size.steps, self.total_steps):
                val = val_fn()
                sched.step(val)
                setattr(self, key, min(getattr(self, key), val))
                opt = self.optimizer if key == "best_val" else self.dyn_optimizer
                name = "val/rgb_mse" if key == "best_val" else "val/latent_mse"
                row.update({name: val, "lr": opt.param_groups[0]["lr"]})
            if self.on_log is not None:
                self.on_log(self.step, row)
            if self.step % self.size.checkpoint_every == 0 or self.step == self.total_steps:
                save_checkpoint(self.checkpoint, self.state())
            if progress is not None:
                progress(self.step)
        self.seconds, self._run_start = self.elapsed(), None


def load_baseline(path: Path, p: Params, scene: str, model: str, w2c: torch.Tensor, K: torch.Tensor, width: int,
                  height: int, action_dim: int) -> NeRFDy | AutoEncoder:  # fmt: skip
    """A trained baseline, refused when trained under other params or unfinished."""
    state = load_matching(path, training_config(p, scene, model, width, height))
    size = p.baselines.sizes[p.scale]
    if state["step"] < size.steps + size.dynamics_steps:
        raise TrainingError(f"{path}: training stopped at step {state['step']}; rerun train_baselines")
    m = build_model(p, scene, model, w2c, K, width, height, action_dim)
    m.register_buffer("action_mean", torch.zeros(action_dim))
    m.register_buffer("action_std", torch.ones(action_dim))
    m.load_state_dict(state["model"])
    return m.eval()
