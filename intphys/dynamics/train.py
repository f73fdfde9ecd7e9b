"""Training the dynamics module on two-step rollouts, without point correspondence.

A window is (trajectory, t): the model steps from frame t's extracted points (zero
history) ``rollout_steps`` times, each prediction fed back in, with the shapes at their
known states; each step's loss is the Chamfer distance per object between the predicted
points and that frame's extracted points, plus sigma times the spacing loss, and the
steps' losses are summed (the paper's L_dy). With ``supervision: particles`` the points
are tracked simulator particles with their own history and the loss is their MSE (DPI-Net).
With ``rotation_augment`` each window is turned by its own random angle about the vertical
axis (drawn from (seed, epoch)): the network sees only relative vectors, but nothing else
makes it treat x and y alike, and a model trained unturned did not. With a
``centroid_weight`` w, w times the squared distance between each object's predicted and
extracted centroids joins each step's loss: still no correspondence, but a direct signal
for the motion of the whole object, which the Chamfer distance to resampled points gives
only weakly (README: the shaken water).

The loop, checkpoint, resume and NaN guard follow train_perception's: one atomic file
with config, step, model, optimiser, scheduler and RNG states; the window order of an
epoch is drawn from (seed, epoch), so a resumed run visits the same windows.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from intphys.config import Params
from intphys.dynamics.data import Episode, rotate_episode, rotation_z
from intphys.dynamics.graph import batch_graphs, build_graph
from intphys.dynamics.model import DynamicsNet
from intphys.dynamics.walls import keep_off_walls
from intphys.metrics.pointsets import centroid_gap, chamfer, spacing_loss
from intphys.perception.train import (
    TrainingError,
    _plain,
    config_diff,
    guarded_step,
    load_matching,
    rng_state,
    save_checkpoint,
    set_rng_state,
)

log = logging.getLogger("intphys.dynamics")

RESUMABLE = ("epochs", "checkpoint_every")
"""Size params a checkpoint may resume under other values of: more epochs continue a run."""

ROLLOUT_ONLY = ("frame_average", "rollout_dtype", "domain_clamp", "shape_walls")
"""Dynamics params that change the rollouts but not training: left out of the training config."""


@dataclass(frozen=True)
class StepSettings:
    history: int
    radius: float
    d_min: float
    spacing_weight: float
    rollout_steps: int
    supervision: str
    shape_spacing: float = 0.0
    centroid_weight: float = 0.0
    turns: int = 1
    """Frame average of each step (``DynamicsNet.forward``); training always steps with 1."""
    base_motion: str = "none"
    """``nearest_shape``: object points start from their nearest shape point's known step."""
    dtype: str = "float32"
    """Precision of the network's products in a step (``DynamicsNet.forward``); training always float32."""
    domain: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """(low, high) corners of the box each predicted point is clamped into; None: no clamp (training)."""
    spacing_mean: bool = False
    """The spacing loss divided by each object's point count (``dynamics.spacing_reduction: mean``)."""
    walls: bool = False
    """Points kept off the shapes' walls (``intphys.dynamics.walls``); False: not (training)."""
    tracked_history: bool = False
    """The points carry their own past displacements as history (the upper bound's tracked
    particles with ``particle_history: tracked``, DPI-Net's); else zero, as the extracted
    points' (no correspondence: the paper's)."""


def step_settings(p: Params, scene: str, spacing_weight: float | None = None) -> StepSettings:
    """The settings of a rollout step; the Trainer replaces ``turns`` by 1, ``dtype`` by
    float32, ``domain`` by None and ``walls`` by False."""
    d = p.dynamics
    sc = getattr(p.scenes, scene)
    return StepSettings(d.history, d.radius[scene][p.scale], d.spacing_d_min[scene][p.scale],
                        d.spacing_weight if spacing_weight is None else spacing_weight, d.rollout_steps,
                        d.supervision, d.shape_spacing[p.scale], d.centroid_weight[scene][p.scale],
                        d.frame_average[scene][p.scale], d.base_motion[scene][p.scale],
                        d.rollout_dtype[scene][p.scale],
                        (tuple(sc.domain_min), tuple(sc.domain_max)) if d.domain_clamp else None,
                        d.spacing_reduction[scene][p.scale] == "mean", d.shape_walls[scene],
                        d.supervision == "particles" and d.particle_history[p.scale] == "tracked")  # fmt: skip


def training_config(p: Params, scene: str, spacing_weight: float | None = None) -> dict[str, Any]:
    """Everything that decides the trained weights (device and threads only change speed)."""
    d = dataclasses.asdict(p.dynamics)
    for k in ("device", "threads", "sizes", "preview", *ROLLOUT_ONLY):
        d.pop(k)
    d["radius"] = d["radius"][scene][p.scale]
    d["spacing_d_min"] = d["spacing_d_min"][scene][p.scale]
    d["centroid_weight"] = d["centroid_weight"][scene][p.scale]
    d["shape_spacing"] = d["shape_spacing"][p.scale]
    d["rotation_augment"] = d["rotation_augment"][scene]
    d["base_motion"] = d["base_motion"][scene][p.scale]
    if d["base_motion"] == "none":  # the model as it was before the key: its checkpoints stay valid
        d.pop("base_motion")
    noise, history = d.pop("particle_noise")[p.scale], d.pop("particle_history")[p.scale]
    if d["supervision"] == "particles":  # only there they act: ours' checkpoints stay valid
        d["particle_history"] = history
        if history == "tracked":  # the noise acts on the history it feeds back
            d["particle_noise"] = noise
    if spacing_weight is not None:
        d["spacing_weight"] = spacing_weight
    d["spacing_reduction"] = d["spacing_reduction"][scene][p.scale]
    if d["spacing_reduction"] == "sum" or d["spacing_weight"] == 0:  # the paper's, or no loss: checkpoints stay valid
        d.pop("spacing_reduction")
    size = dataclasses.asdict(p.dynamics.sizes[p.scale])
    for k in RESUMABLE:
        size.pop(k)
    size["learning_rate"] = size["learning_rate"][scene]  # one number, as before the table: checkpoints stay valid
    return {"scene": scene, "seed": p.seed, "scale": p.scale, "dynamics": _plain(d), "size": _plain(size)}


def displacement_scale(episodes: list[Episode]) -> float:
    """RMS frame displacement of the shape points that move (the network's unit of
    displacement); 1/100 of the radius-free unit 1 when nothing moves."""
    sq, n = 0.0, 0
    for ep in episodes:
        d = np.linalg.norm(np.diff(ep.shapes, axis=0), axis=-1)
        moving = d[d > 1e-6]
        sq += float((moving**2).sum())
        n += len(moving)
    return math.sqrt(sq / n) if n else 0.01


def build_model(p: Params, scale_value: float, scene: str) -> DynamicsNet:
    d = p.dynamics
    return DynamicsNet(d.history, d.hidden, d.propagation_steps, scale_value, d.radius[scene][p.scale])


# --- one model step over a batch of states -------------------------------------------
@dataclass
class PointState:
    """Object points of one window at its current frame."""

    pos: torch.Tensor  # (P, 3)
    labels: np.ndarray  # (P,)
    history: torch.Tensor  # (P, H, 3)


def initial_state(ep: Episode, t: int, history: int, device: str = "cpu", *, tracked: bool) -> PointState:
    """Frame t's points, with their tracked history where the episode has one and
    ``tracked`` (``StepSettings.tracked_history``), else zero."""
    pts, labels = ep.frames[t]
    hist = ep.point_history(t, history) if tracked else np.zeros((len(pts), history, 3), np.float32)
    return PointState(torch.as_tensor(pts, dtype=torch.float32, device=device), labels,
                      torch.as_tensor(hist, device=device))  # fmt: skip


def model_step(model: DynamicsNet, states: list[PointState], episodes: list[Episode], times: list[int],
               st: StepSettings) -> list[PointState]:  # fmt: skip
    """Each state moved one frame, from time t to t + 1, in one batched graph."""
    graphs = []
    for s, ep, t in zip(states, episodes, times, strict=True):
        spos, shist, snext = ep.shape_state(t, st.history, st.shape_spacing)
        graphs.append(build_graph(s.pos, s.labels, s.history, spos, shist, snext, st.radius,
                                  st.base_motion == "nearest_shape"))  # fmt: skip
    batch, slices = batch_graphs(graphs)
    disp = model(batch, st.turns, getattr(torch, st.dtype))
    out = []
    box = None if st.domain is None else [torch.tensor(c, dtype=disp.dtype, device=disp.device) for c in st.domain]
    for s, sl, ep, t in zip(states, slices, episodes, times, strict=True):
        d = disp[sl]
        pos = s.pos + d
        if st.walls and ep.boxes is not None and ep.poses is not None:  # before the box: a wall may stand at it
            pos = keep_off_walls(s.pos, pos, s.labels, ep.boxes, ep.poses[t], ep.poses[t + 1])
            d = pos - s.pos
        if box is not None:  # stopped at the wall; a tracked history sees the step that was taken
            pos = torch.minimum(torch.maximum(pos, box[0]), box[1])
            d = pos - s.pos
        if st.tracked_history:  # the new displacement enters the history
            hist = torch.cat([d[:, None], s.history[:, :-1]], 1)
        else:
            hist = s.history
        out.append(PointState(pos, s.labels, hist))
    return out


def frame_loss(pred: PointState, ep: Episode, t: int, st: StepSettings) -> dict[str, torch.Tensor]:
    """The loss terms of a prediction of frame t: Chamfer per object against its extracted
    points (objects missing from either side are skipped), the spacing loss, and the
    squared distance between each object's predicted and extracted centroids; or the MSE
    against the tracked particles."""
    zero = pred.pos.sum() * 0.0
    if st.supervision == "particles":
        target = torch.as_tensor(ep.frames[t][0], device=pred.pos.device)
        return {"chamfer": ((pred.pos - target) ** 2).sum(1).mean(), "spacing": zero, "centroid": zero}
    pts, labels = ep.frames[t]
    target = torch.as_tensor(pts, device=pred.pos.device)
    c, s, m = zero, zero, zero
    for lab in np.unique(pred.labels):
        mine = pred.pos[torch.as_tensor(pred.labels == lab, device=pred.pos.device)]  # at least one point
        theirs = target[torch.as_tensor(labels == lab, device=pred.pos.device)]
        if len(theirs):
            c = c + chamfer(mine, theirs)
            m = m + centroid_gap(mine, theirs)
        s_obj = spacing_loss(mine, st.d_min)
        s = s + (s_obj / len(mine) if st.spacing_mean else s_obj)
    return {"chamfer": c, "spacing": s, "centroid": m}


def noisy_state(s: PointState, std: float, gen: torch.Generator) -> PointState:
    """``s`` with a random walk of std ``std`` at its last step (GNS's training noise):
    increments of std ``std / sqrt(H)`` on each of its H past displacements, oldest first,
    and their sum on its positions, so the history stays the differences of the noisy
    track, and the loss against the true next positions teaches the model to correct."""
    n, h, _ = s.history.shape
    inc = torch.randn(n, h, 3, generator=gen).to(s.pos) * (std / math.sqrt(h))  # [:, 0] is the newest step
    return PointState(s.pos + inc.sum(1), s.labels, s.history + inc)


def windows_loss(model: DynamicsNet, episodes: list[Episode], windows: list[tuple[int, int]],
                 st: StepSettings, device: str = "cpu",
                 noise: tuple[float, torch.Generator] | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """L_dy summed over the rollout steps, averaged over windows (trajectory index, t);
    with ``noise`` (std, generator) each window starts from ``noisy_state``."""
    eps = [episodes[i] for i, _ in windows]
    times = [t for _, t in windows]
    states = [initial_state(ep, t, st.history, device, tracked=st.tracked_history)
              for ep, t in zip(eps, times, strict=True)]
    if noise is not None and noise[0] > 0:
        states = [noisy_state(s, *noise) for s in states]
    total = {k: torch.zeros((), device=device) for k in ("chamfer", "spacing", "centroid")}
    for k in range(st.rollout_steps):
        states = model_step(model, states, eps, [t + k for t in times], st)
        if not all(torch.isfinite(s.pos).all() for s in states):  # no graph can be built on NaN
            nan = torch.full((), math.nan, device=device)
            return {"chamfer": nan, "spacing": nan, "centroid": nan, "total": nan}
        for s, ep, t in zip(states, eps, times, strict=True):
            for name, v in frame_loss(s, ep, t + k + 1, st).items():
                total[name] = total[name] + v / len(windows)
    total["total"] = total["chamfer"] + st.spacing_weight * total["spacing"] + st.centroid_weight * total["centroid"]
    return total


def training_windows(episodes: list[Episode], rollout_steps: int, stride: int) -> list[tuple[int, int]]:
    """(episode index, t) of every window with object points at t."""
    return [(i, t) for i, ep in enumerate(episodes) for t in range(0, ep.length - rollout_steps, stride)
            if len(ep.frames[t][0]) > 0]  # fmt: skip


# --- the trainer ----------------------------------------------------------------------
@dataclass
class Trainer:
    params: Params
    scene: str
    train: list[Episode]
    val: list[Episode]
    checkpoint: Path
    spacing_weight: float | None = None
    on_log: Callable[[int, dict[str, float]], None] | None = None
    device: str = "cpu"
    data: dict[str, str] = dataclasses.field(default_factory=dict)
    """Store role -> ``store_digest`` of the stores it trains on; a resume checks them."""

    def __post_init__(self) -> None:
        p = self.params
        self.size = p.dynamics.sizes[p.scale]
        # trained on single steps (turned windows do the averaging's work); frame_average is for rollouts
        self.st = dataclasses.replace(step_settings(p, self.scene, self.spacing_weight), turns=1, dtype="float32",
                                      domain=None, walls=False)  # fmt: skip
        self.config = training_config(p, self.scene, self.spacing_weight)
        torch.manual_seed(p.seed)
        random.seed(p.seed)
        self.model = build_model(p, displacement_scale(self.train), self.scene).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.size.learning_rate[self.scene])
        # torch counts "bad" checks beyond the patience; the paper reduces on the 3rd
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, mode="min", factor=p.dynamics.lr_factor, patience=p.dynamics.lr_patience - 1
        )
        self.rng = np.random.default_rng(np.random.SeedSequence([p.seed, 5151]))
        self.gen = torch.Generator().manual_seed(p.seed)
        self.windows = training_windows(self.train, self.st.rollout_steps, self.size.window_stride)
        if not self.windows:  # the model stays untrained ("nothing moves"); the stage says so loudly
            log.warning("%s: no training window has extracted points; nothing to train on", self.scene)
        val = training_windows(self.val, self.st.rollout_steps, self.size.window_stride)
        self.val_windows = [val[i] for i in np.linspace(0, len(val) - 1, min(32, len(val))).round().astype(int)] \
            if val else []  # fmt: skip
        self.steps_per_epoch = max(1, math.ceil(len(self.windows) / self.size.batch_size))
        self.total_steps = self.steps_per_epoch * self.size.epochs[self.scene] if self.windows else 0
        self.step = 0
        self.best_val = math.inf

    def state(self) -> dict:
        return {"config": self.config, "step": self.step, "best_val": self.best_val,
                "displacement_scale": float(self.model.norm.displacement_scale), "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "rng": rng_state(self.rng, self.gen), "data": self.data}  # fmt: skip

    def resume(self) -> bool:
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

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The window order of an epoch, from (seed, epoch) alone."""
        return np.random.default_rng(np.random.SeedSequence([self.params.seed, 6262, epoch])).permutation(
            len(self.windows))

    def validate(self) -> float:
        if not self.val_windows:
            return math.nan
        self.model.eval()
        with torch.no_grad():
            total = 0.0
            for i in range(0, len(self.val_windows), self.size.batch_size):
                chunk = self.val_windows[i:i + self.size.batch_size]
                total += float(windows_loss(self.model, self.val, chunk, self.st, self.device)["chamfer"]) * len(chunk)
        self.model.train()
        return total / len(self.val_windows)

    def epoch_angles(self, epoch: int) -> np.ndarray:
        """Each window's turn about the vertical axis in an epoch, from (seed, epoch) alone."""
        rng = np.random.default_rng(np.random.SeedSequence([self.params.seed, 7373, epoch]))
        return rng.uniform(0.0, 2.0 * math.pi, len(self.windows))

    def train_step(self) -> dict[str, float]:
        epoch, pos = divmod(self.step, self.steps_per_epoch)
        order = self.epoch_order(epoch)
        b = self.size.batch_size
        rows = order[pos * b:(pos + 1) * b]
        episodes, batch = self.train, [self.windows[i] for i in rows]
        if self.params.dynamics.rotation_augment[self.scene]:  # each window its own turned copy of its episode
            angles = self.epoch_angles(epoch)[rows]
            episodes = [rotate_episode(episodes[i], rotation_z(a), self.st.shape_spacing)
                        for (i, _), a in zip(batch, angles, strict=True)]  # fmt: skip
            batch = [(k, t) for k, (_, t) in enumerate(batch)]
        noise = None
        if self.st.tracked_history:  # the noise is for the history an open-loop step feeds back
            noise = (self.params.dynamics.particle_noise[self.params.scale], self.gen)
        losses = windows_loss(self.model, episodes, batch, self.st, self.device, noise)
        guarded_step(self.model, self.optimizer, losses, self.step, self.checkpoint)
        self.step += 1
        return {k: v.item() for k, v in losses.items()}

    def run(self, progress: Callable[[int], None] | None = None) -> None:
        self.model.train()
        if self.total_steps == 0:  # nothing to train on: the untrained model is still the stage's checkpoint,
            save_checkpoint(self.checkpoint, self.state())  # and its curves hold the one row there is
            if self.on_log is not None:
                self.on_log(0, {"lr": self.optimizer.param_groups[0]["lr"]})
        while self.step < self.total_steps:
            losses = self.train_step()
            row = {"train/loss": losses["total"], "train/chamfer": losses["chamfer"],
                   "train/spacing": losses["spacing"], "train/centroid": losses["centroid"]}  # fmt: skip
            if self.step % self.size.val_every == 0 or self.step == self.total_steps:
                val = self.validate()
                if math.isfinite(val):
                    self.scheduler.step(val)
                    self.best_val = min(self.best_val, val)
                    row["val/chamfer"] = val
                row["lr"] = self.optimizer.param_groups[0]["lr"]
            if self.on_log is not None:
                self.on_log(self.step, row)
            if self.step % self.size.checkpoint_every == 0 or self.step == self.total_steps:
                save_checkpoint(self.checkpoint, self.state())
            if progress is not None:
                progress(self.step)


def load_dynamics(path: str | Path, p: Params, scene: str, spacing_weight: float | None = None) -> DynamicsNet:
    """The trained model of a checkpoint, refused when trained under other params."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    diff = config_diff(state["config"], training_config(p, scene, spacing_weight))
    if diff:
        raise TrainingError(f"{path}: trained with other values of {', '.join(diff)}; rerun train_dynamics")
    model = build_model(p, state["displacement_scale"], scene)
    model.load_state_dict(state["model"])
    return model.eval()
