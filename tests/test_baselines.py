"""The baselines (NeRF-dy, the autoencoder): the shared interfaces, overfits of each
phase, resume, refusals, the NaN guard, the actions and the decoded rollouts."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from intphys.baselines.evaluate import evaluate_ae_split, latent_rollout
from intphys.baselines.models import AutoEncoder, NeRFDy
from intphys.baselines.train import Trainer, TrainingError, load_baseline, shape_actions
from intphys.config import load_params
from intphys.io.stores import atomic_store
from intphys.perception.data import FrameRef, FrameSource, split_trajectories, train_val_frames
from intphys.perception.rays import pixel_rays, render_rays
from intphys.points.extract import ExtractSettings, Grid
from intphys.render.cameras import camera_rig
from intphys.render.store import write_cameras, write_render_trajectory

from .conftest import REPO

SIZE, FRAMES = 16, 8


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, object, dict]:
    """A render store of 16 x 16 images whose coloured square moves with an "action"."""
    p = load_params(REPO / "params.yaml")
    w2c, K = camera_rig(p.render.cameras["FluidCubeShake"], 6, SIZE)
    path = tmp_path_factory.mktemp("base") / "FluidCubeShake.zarr"
    actions = {}
    with atomic_store(path, "FluidCubeShake", {"width": SIZE, "height": SIZE, "views": 6, "scale": "tiny"}) as root:
        write_cameras(root, w2c, K)
        for i, tid in enumerate(("000000", "000001")):
            rgb = np.full((FRAMES, 6, SIZE, SIZE, 3), 40, np.uint8)
            mask = np.zeros((FRAMES, 6, SIZE, SIZE), np.uint8)
            poses = np.tile(np.eye(4, dtype=np.float32), (FRAMES, 2, 1, 1))
            for f in range(FRAMES):
                shift = (f + 2 * i) % 8
                poses[f, 1, 0, 3] = shift
                rgb[f, :, 4 : 9, shift : shift + 5] = (200, 60, 40)
                mask[f, :, 4 : 9, shift : shift + 5] = 1
            actions[tid] = shape_actions(poses)
            write_render_trajectory(root, tid, {"setting": "Env1", "split": "train"}, {"rgb": rgb, "mask": mask,
                                                                                      "segmentation": mask})
    size = dataclasses.replace(p.baselines.sizes["tiny"], latent=16, nerf_width=32, nerf_blocks=2, steps=4,
                               dynamics_steps=4, val_every=2, checkpoint_every=3, rays_per_frame=64,
                               samples_per_ray=8, dynamics_batch=4, dynamics_rollout_steps=2)  # fmt: skip
    bp = dataclasses.replace(p.baselines, encoder_channels=(8, 16), sizes={**p.baselines.sizes, "tiny": size})
    per = dataclasses.replace(p.perception, input_views=(0, 1), val_frame_stride=4)
    return path, dataclasses.replace(p, scale="tiny", baselines=bp, perception=per), actions


def with_compute_dtype(p, dtype: str):
    """``p`` with the tiny perception size (whose precision the baselines take) in ``dtype``."""
    size = dataclasses.replace(p.perception.sizes["tiny"], compute_dtype=dtype)
    return dataclasses.replace(p, perception=dataclasses.replace(p.perception, sizes={**p.perception.sizes,
                                                                                      "tiny": size}))  # fmt: skip


def make_trainer(synth, model: str, ckpt: Path, compute_dtype: str = "float32", **size_fields) -> Trainer:
    path, p, actions = synth
    p = with_compute_dtype(p, compute_dtype)
    if size_fields:
        size = dataclasses.replace(p.baselines.sizes["tiny"], **size_fields)
        p = dataclasses.replace(p, baselines=dataclasses.replace(p.baselines, sizes={**p.baselines.sizes,
                                                                                      "tiny": size}))  # fmt: skip
    root = zarr.open_group(str(path), mode="r")
    trajs = split_trajectories(root)["train"]
    src = FrameSource(root, trajs)
    tr, va = train_val_frames(trajs, src.frames, p.perception.val_frame_stride)
    w2c, K = (torch.from_numpy(root[k][...]) for k in ("cameras/world_to_camera", "cameras/intrinsics"))
    return Trainer(p, "FluidCubeShake", model, src, tr, va, actions, w2c, K, ckpt)


def test_shape_actions_hold_each_moving_pose_and_its_change():
    poses = np.tile(np.eye(4, dtype=np.float32), (3, 2, 1, 1))
    poses[:, 1, 0, 3] = [0.0, 0.5, 2.0]
    a = shape_actions(poses)
    assert a.shape == (3, 24)
    np.testing.assert_allclose(a[:, 3], [0.0, 0.5, 2.0])  # translation x of shape 1 at t
    np.testing.assert_allclose(a[:, 12 + 3], [0.5, 1.5, 0.0])  # its change to t + 1; zero at the end
    np.testing.assert_allclose(a[:, :3], np.tile([1.0, 0.0, 0.0], (3, 1)))


def test_nerfdy_has_the_fields_interface_for_rendering_and_extraction(synthetic, tmp_path):
    tr = make_trainer(synthetic, "nerfdy", tmp_path / "a.pt")
    model = tr.model
    assert isinstance(model, NeRFDy)
    rgb, mask = tr.source.get(FrameRef("000000", 0))
    z = model.encode_frame(rgb[[0, 1]], mask[[0, 1]])
    assert z.shape == (1, 16)
    o, d = pixel_rays(torch.tensor([[3, 4], [8, 8]]), tr.w2c[2], tr.K[2])
    out = render_rays(model, z, tr.w2c[[0, 1]], tr.K[[0, 1]], (SIZE, SIZE), o[None], d[None], tr.bounds, 8, None)
    assert out["rgb"].shape == (1, 2, 3) and torch.isfinite(out["rgb"]).all()
    st = ExtractSettings(Grid((-0.5, 0.5, -0.5, 0.5, 0.0, 0.5), (4, 4, 2)), 0.01, 1, 0.5, 1.0, 1, 4096)
    with torch.no_grad():
        model.head.bias[3] = 50.0  # dense everywhere: every cell is kept, labelled by argmax
        model.head.bias[4 + 1] = 50.0  # fluid
    w2c, K = tr.w2c.numpy(), tr.K.numpy()
    root = zarr.open_group(str(synthetic[0]), mode="r")
    frames = latent_rollout(model, root["trajectories/000000/rgb"][...], root["trajectories/000000/mask"][...],
                            synthetic[2]["000000"], 5, w2c, K, st)  # fmt: skip
    assert len(frames) == FRAMES - 5
    for pts, labels in frames:
        assert len(pts) > 0 and (labels == 1).all()


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("model", ["nerfdy", "ae"])
def test_each_baseline_overfits_a_tiny_case(synthetic, tmp_path, model, compute_dtype):
    torch.set_num_threads(2)
    tr = make_trainer(synthetic, model, tmp_path / f"{model}.pt", compute_dtype, rays_per_frame=128, batch_frames=1,
                      val_every=1000)  # fmt: skip
    assert tr.model.compute_dtype == getattr(torch, compute_dtype)
    tr.train_frames = tr.train_frames[:1]
    for g in tr.optimizer.param_groups:
        g["lr"] = 3e-3
    with torch.no_grad():
        before = tr.recon_loss(tr.train_frames, None)["rgb"].item() if model == "ae" else None
    fixed = None
    if model == "nerfdy":
        from intphys.perception.data import make_batch

        fixed = make_batch(tr.source, tr.train_frames, (0, 1), 256, 0.5, np.random.default_rng(5))
        with torch.no_grad():
            before = tr.recon_loss(tr.train_frames, None, fixed)["rgb"].item()
    tr.size = dataclasses.replace(tr.size, steps=80, dynamics_steps=0)
    tr.run()
    with torch.no_grad():
        after = tr.recon_loss(tr.train_frames, None, fixed)["rgb"].item()
    assert after < 0.5 * before, (before, after)
    assert all(q.dtype == torch.float32 for q in tr.model.parameters())  # bfloat16 computes; the weights stay


@pytest.mark.parametrize("model", ["nerfdy", "ae"])
def test_the_baselines_compute_at_the_perception_precision(synthetic, tmp_path, model):
    """In bfloat16 (the perception size's ``compute_dtype``) each baseline gives its
    float32 outputs within 3%, as float32; the precision enters the training config only
    when not float32, so a float32 checkpoint refuses to load under bfloat16."""
    ref = make_trainer(synthetic, model, tmp_path / "f.pt")
    low = make_trainer(synthetic, model, tmp_path / "b.pt", "bfloat16")
    assert "compute_dtype" not in ref.config["size"] and low.config["size"]["compute_dtype"] == "bfloat16"
    low.model.load_state_dict(ref.model.state_dict())
    ref.model.eval(), low.model.eval()
    with torch.no_grad():
        rgb, mask = ref.source.get(FrameRef("000000", 3))
        za, zb = ref.model.encode_frame(rgb[[0, 1]], mask[[0, 1]]), low.model.encode_frame(rgb[[0, 1]], mask[[0, 1]])
        pairs = [(za, zb)]
        if model == "nerfdy":
            pts = torch.rand(1, 200, 3, generator=torch.Generator().manual_seed(0)) - 0.5
            pairs += list(zip(ref.model.query(za, None, None, None, pts), low.model.query(za, None, None, None, pts),
                              strict=True))  # fmt: skip
        else:
            views = torch.tensor([[2, 5]])
            pairs.append((ref.model.decode(za, views), low.model.decode(za, views)))
    for a, b in pairs:
        assert b.dtype == torch.float32
        assert float((a - b).norm() / a.norm()) < 0.03
    ref.run()
    with pytest.raises(TrainingError, match=r"size.compute_dtype"):
        make_trainer(synthetic, model, tmp_path / "f.pt", "bfloat16").resume()


def test_the_latent_dynamics_learns_the_action_driven_motion(synthetic, tmp_path):
    torch.set_num_threads(2)
    tr = make_trainer(synthetic, "ae", tmp_path / "d.pt", steps=40, dynamics_steps=0, val_every=1000)
    tr.run()
    windows = tr.windows(val=False)
    with torch.no_grad():
        before = tr.dynamics_loss(windows).item()
    for g in tr.dyn_optimizer.param_groups:
        g["lr"] = 3e-3
    tr.size = dataclasses.replace(tr.size, dynamics_steps=1000, dynamics_batch=len(windows))
    tr.run()
    with torch.no_grad():
        after = tr.dynamics_loss(windows).item()
    assert after < 0.5 * before, (before, after)


def test_the_batched_latent_dynamics_loss_equals_the_window_by_window_one(synthetic, tmp_path):
    """``dynamics_loss`` gathers a batch's latents and actions from tables; the naive one
    stacks them window by window: the same loss and gradients, bit for bit."""
    tr = make_trainer(synthetic, "nerfdy", tmp_path / "g.pt", dynamics_rollout_steps=3)
    with torch.no_grad():
        for q in tr.model.dynamics.parameters():
            q.normal_(0.0, 0.1)  # the last layer starts at zero
    windows = tr.windows(val=False)[::2]
    grads = []
    for loss_fn in (tr.dynamics_loss, tr.dynamics_loss_naive):
        tr.model.zero_grad()
        loss = loss_fn(windows)
        loss.backward()
        grads.append((loss.detach(), [q.grad.clone() for q in tr.model.dynamics.parameters()]))
    (a, ga), (b, gb) = grads
    assert a > 0 and torch.equal(a, b)
    assert all(torch.equal(x, y) for x, y in zip(ga, gb, strict=True))


def test_resumed_training_through_both_phases_reaches_the_same_weights(synthetic, tmp_path):
    torch.set_num_threads(1)
    straight = make_trainer(synthetic, "nerfdy", tmp_path / "a.pt")
    straight.run()
    assert straight.step == 8
    first = make_trainer(synthetic, "nerfdy", tmp_path / "b.pt")
    first.size = dataclasses.replace(first.size, dynamics_steps=2)  # stopped in phase 2, at its checkpoint ...
    first.run()
    second = make_trainer(synthetic, "nerfdy", tmp_path / "b.pt")  # ... and resumed to the end
    assert second.resume() and second.step == 6
    second.run()
    for (name, a), b in zip(straight.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    # the training seconds add up over the two runs, as saved at each checkpoint
    saved = torch.load(tmp_path / "b.pt", weights_only=False)["seconds"]
    assert 0 < first.seconds < second.seconds == pytest.approx(saved, abs=0.05)
    legacy = torch.load(tmp_path / "a.pt", weights_only=False)
    del legacy["seconds"]  # a checkpoint from before the count resumes with its seconds unknown
    torch.save(legacy, tmp_path / "a.pt")
    third = make_trainer(synthetic, "nerfdy", tmp_path / "a.pt")
    assert third.resume() and third.seconds is None and third.elapsed() is None
    path, p, actions = synthetic
    root = zarr.open_group(str(path), mode="r")
    w2c, K = (torch.from_numpy(root[k][...]) for k in ("cameras/world_to_camera", "cameras/intrinsics"))
    loaded = load_baseline(tmp_path / "a.pt", p, "FluidCubeShake", "nerfdy", w2c, K, SIZE, SIZE, 24)
    assert torch.equal(loaded.action_std, straight.model.action_std)


def test_an_unfinished_or_changed_checkpoint_is_refused_naming_the_keys(synthetic, tmp_path):
    path, p, actions = synthetic
    make_trainer(synthetic, "ae", tmp_path / "c.pt", steps=3, dynamics_steps=0).run()
    with pytest.raises(TrainingError, match=r"size.dynamics_steps, size.steps"):
        make_trainer(synthetic, "ae", tmp_path / "c.pt").resume()
    with pytest.raises(TrainingError, match=r"model"):
        make_trainer(synthetic, "nerfdy", tmp_path / "c.pt", steps=3, dynamics_steps=0).resume()


def test_non_finite_loss_stops_with_the_step_and_keeps_the_last_checkpoint(synthetic, tmp_path, monkeypatch):
    tr = make_trainer(synthetic, "ae", tmp_path / "n.pt")
    decode = tr.model.decode

    def poisoned(*a, **k):
        out = decode(*a, **k)
        return out * float("nan") if tr.step >= 3 else out

    monkeypatch.setattr(tr.model, "decode", poisoned)
    with pytest.raises(TrainingError, match=r"step 4: the rgb loss is nan"):
        tr.run()
    assert torch.load(tmp_path / "n.pt", weights_only=False)["step"] == 3


def test_ae_metrics_compare_whole_decoded_views(synthetic, tmp_path):
    tr = make_trainer(synthetic, "ae", tmp_path / "e.pt")
    assert isinstance(tr.model, AutoEncoder)
    refs = [FrameRef("000001", 3)]
    mean = np.zeros((6, SIZE, SIZE, 3), np.uint8)
    m, pairs = evaluate_ae_split(tr.model, tr.source, refs, mean, tr.targets)
    assert m["images"] == len(tr.targets) == 4 and m["mse"] >= 0 and -1 <= m["ssim"] <= 1
    truth, pred = pairs[0]
    assert truth.shape == pred.shape == (4, SIZE, SIZE, 3) and pred.dtype == np.uint8
    assert m["mean_image_mse"] == pytest.approx(np.mean(truth.astype(float) ** 2))
