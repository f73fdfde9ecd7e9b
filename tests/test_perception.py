"""The perception module: projection and feature sampling, rays, volume rendering, the
label head's classes, and training (overfit, resume, NaN guard, refusals)."""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from intphys.config import load_params
from intphys.io.stores import atomic_store
from intphys.perception.data import FrameSource, make_batch, split_trajectories, train_val_frames
from intphys.perception.model import (
    N_LABELS,
    PixelNeRF,
    build_model,
    camera_frame,
    class_to_label,
    label_to_class,
    positional_encoding,
    project_points,
    sample_features,
    sample_features_naive,
)
from intphys.perception.rays import (
    box_interval,
    composite,
    composite_naive,
    pdf_samples,
    pixel_rays,
    stratified_samples,
)
from intphys.perception.train import Trainer, TrainingError
from intphys.render.cameras import camera_rig, project
from intphys.render.store import write_cameras, write_render_trajectory

from .conftest import REPO


# --- geometry -----------------------------------------------------------------------
def test_projection_matches_the_contract_and_rays_invert_it():
    p = load_params(REPO / "params.yaml")
    w2c, K = camera_rig(p.render.cameras["FluidPour"], 6, 64)
    pts = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 2], (50, 3))
    uv, z = project_points(torch.tensor(pts, dtype=torch.float32)[None], torch.from_numpy(w2c), torch.from_numpy(K))
    for v in range(6):
        ref_uv, ref_z = project(pts, w2c[v].astype(np.float64), K[v].astype(np.float64))
        np.testing.assert_allclose(uv[0, v].numpy(), ref_uv, atol=1e-3)
        np.testing.assert_allclose(z[0, v].numpy(), ref_z, atol=1e-4)
    # a ray through pixel (c, r) projects back onto that pixel's centre at every depth
    px = torch.tensor([[0, 0], [10, 40], [63, 63]])
    o, d = pixel_rays(px, torch.from_numpy(w2c[2]), torch.from_numpy(K[2]))
    for t in (1.0, 4.0):
        back, _ = project((o + t * d).numpy().astype(np.float64), w2c[2].astype(np.float64), K[2].astype(np.float64))
        np.testing.assert_allclose(back, px.numpy() + 0.5, atol=1e-3)
    np.testing.assert_allclose(d.norm(dim=-1).numpy(), 1.0, atol=1e-6)
    # the camera frame (view_frame's code): the depth is along -z, and the frame is a rigid map of the world
    x = torch.tensor(pts, dtype=torch.float32)
    q = camera_frame(x[None], torch.from_numpy(w2c))
    torch.testing.assert_close(-q[..., 2], z, atol=1e-5, rtol=0)
    eye = torch.from_numpy(np.linalg.inv(w2c)[:, :3, 3].astype(np.float32))  # each camera's centre
    torch.testing.assert_close(q[0].norm(dim=-1), (x[None] - eye[:, None]).norm(dim=-1), atol=1e-4, rtol=0)


def test_bilinear_feature_sampling_on_a_hand_made_map():
    # a 2 x 2 feature map over a 4 x 4 image: feature cell (i, j) covers pixels 2i..2i+1
    f = torch.tensor([[1.0, 2.0], [3.0, 4.0]]).reshape(1, 1, 2, 2, 1)
    uv = torch.tensor([[[[1.0, 1.0], [3.0, 1.0], [2.0, 2.0], [1.0, 3.0], [0.0, 0.0], [9.0, 9.0]]]])
    # cell centres at pixels 1 and 3; halfway is the mean; outside clamps to the border
    for sample in (sample_features, sample_features_naive):
        out = sample(f, uv, 4, 4)[0, 0, :, 0]
        np.testing.assert_allclose(out.numpy(), [1.0, 2.0, 2.5, 3.0, 1.0, 4.0], atol=1e-6)


def test_feature_sampling_agrees_with_grid_sample_values_and_gradients():
    g = torch.Generator().manual_seed(3)
    for h, w in ((5, 7), (1, 4), (6, 1)):
        f = torch.randn(2, 3, h, w, 4, generator=g, requires_grad=True)
        uv = torch.rand(2, 3, 40, 2, generator=g) * torch.tensor([18.0, 14.0]) - 2.0  # some outside the image
        out = sample_features(f, uv, 14, 10)
        ref = sample_features_naive(f, uv, 14, 10)
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
        weights = torch.randn(out.shape, generator=g)
        (grad,) = torch.autograd.grad((out * weights).sum(), f)
        (grad_ref,) = torch.autograd.grad((ref * weights).sum(), f)
        torch.testing.assert_close(grad, grad_ref, atol=1e-5, rtol=1e-5)


def test_box_interval_and_stratified_samples():
    o = torch.tensor([[-5.0, 0.0, 0.5], [-5.0, 5.0, 0.5]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near, far = box_interval(o, d, torch.tensor([-1.0, 1.0, -1.0, 1.0, 0.0, 1.0]))
    np.testing.assert_allclose(near.numpy(), [4.0, far[1].item()])
    np.testing.assert_allclose(far[0].item(), 6.0)
    assert far[1] == near[1]  # the second ray misses the box
    t = stratified_samples(near[:1], far[:1], 4, None)
    np.testing.assert_allclose(t.numpy(), [[4.25, 4.75, 5.25, 5.75]])
    g = torch.Generator().manual_seed(0)
    t = stratified_samples(near[:1], far[:1], 4, g)
    assert ((t >= 4.0) & (t <= 6.0)).all() and (torch.diff(t) > 0).all()


def test_volume_rendering_of_a_known_density_gives_the_analytic_transmittance():
    # constant density sigma over [0, L]: T(L) = exp(-sigma L), colour = (1 - T) c + ...
    sigma, length, s = 0.7, 2.0, 64
    t = (torch.arange(s) + 0.5)[None] * length / s
    t = t - 0.5 * length / s  # samples at the starts of s equal intervals
    sig = torch.full((1, s), sigma)
    vals = torch.ones(1, s, 1)
    col, w, trans = composite(sig, vals, t, torch.tensor([length]))
    assert trans.item() == pytest.approx(np.exp(-sigma * length), rel=1e-4)
    assert col.item() == pytest.approx(1 - np.exp(-sigma * length), rel=1e-4)
    # a slab of density between 1 and 1.5 only
    sig = torch.where((t >= 1.0) & (t < 1.5), 3.0, 0.0)
    _, w, trans = composite(sig, vals, t, torch.tensor([length]))
    assert trans.item() == pytest.approx(np.exp(-3.0 * 0.5), rel=1e-4)
    assert w[t < 1.0].abs().max() == 0


def test_fine_samples_follow_the_coarse_weights():
    t = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    far = torch.tensor([4.0])
    # all the weight in the third interval [2, 3]: every fine sample lands there
    w = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    fine = pdf_samples(t, w, far, 8, torch.Generator().manual_seed(0))
    assert ((fine >= 2.0) & (fine <= 3.0)).all()
    # equal weights: the quantiles of a uniform density over [0, 4], evenly spaced
    fine = pdf_samples(t, torch.ones(1, 4), far, 4, None)
    np.testing.assert_allclose(fine.numpy(), [[0.5, 1.5, 2.5, 3.5]], atol=1e-3)
    # half the weight in each of two intervals: half the quantiles in each
    fine = pdf_samples(t, torch.tensor([[1.0, 0.0, 0.0, 1.0]]), far, 4, None)
    np.testing.assert_allclose(fine.numpy(), [[0.25, 0.75, 3.25, 3.75]], atol=1e-3)


def test_composite_matches_its_naive_reference():
    g = torch.Generator().manual_seed(1)
    sig = torch.rand(3, 5, 17, generator=g) * 4
    vals = torch.rand(3, 5, 17, 4, generator=g)
    t = torch.sort(torch.rand(3, 5, 17, generator=g) * 3, -1).values
    far = torch.full((3, 5), 3.5)
    a, b = composite(sig, vals, t, far), composite_naive(sig, vals, t, far)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x.numpy(), y.numpy(), atol=1e-5)


def test_label_classes_round_trip_and_positional_encoding_shape():
    labels = torch.tensor([0, 1, 2, 3, 10, 11, 12, 13])
    classes = label_to_class(labels)
    assert classes.tolist() == list(range(N_LABELS))
    assert class_to_label(classes).tolist() == labels.tolist()
    x = torch.zeros(4, 3)
    assert positional_encoding(x, 6, 1.0).shape == (4, 39)


def test_building_the_model_opens_no_network_connection(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("network access")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    p = load_params(REPO / "params.yaml")
    model = build_model(p.perception.sizes["tiny"], p.perception, "FluidPour")
    assert sum(x.numel() for x in model.parameters()) > 1e6
    bad = dataclasses.replace(p.perception, encoder_weights="/no/such/weights.pt")
    with pytest.raises(FileNotFoundError, match="perception.encoder_weights"):
        build_model(p.perception.sizes["tiny"], bad, "FluidPour")


# --- training ---------------------------------------------------------------------
SIZE = 16


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, object]:
    """A render store of 16 x 16 images: a coloured square that moves over 6 frames."""
    p = load_params(REPO / "params.yaml")
    w2c, K = camera_rig(p.render.cameras["FluidCubeShake"], 6, SIZE)
    path = tmp_path_factory.mktemp("perc") / "FluidCubeShake.zarr"
    rng = np.random.default_rng(0)
    with atomic_store(path, "FluidCubeShake", {"width": SIZE, "height": SIZE, "views": 6, "scale": "tiny"}) as root:
        write_cameras(root, w2c, K)
        for tid in ("000000", "000001"):
            rgb = np.full((6, 6, SIZE, SIZE, 3), 40, np.uint8)
            mask = np.zeros((6, 6, SIZE, SIZE), np.uint8)
            for f in range(6):
                for v in range(6):
                    r, c = 3 + (f + v) % 6, 4 + v
                    rgb[f, v, r : r + 5, c : c + 5] = rng.integers(0, 256, 3)
                    mask[f, v, r : r + 5, c : c + 5] = 1
            write_render_trajectory(root, tid, {"setting": "Env1", "split": "train"}, {"rgb": rgb, "mask": mask,
                                                                                      "segmentation": mask})
    size = dataclasses.replace(p.perception.sizes["tiny"], steps=6, val_every=2, checkpoint_every=3,
                               rays_per_frame=64, samples_per_ray=8)  # fmt: skip
    per = dataclasses.replace(p.perception, input_views=(0, 1), sizes={**p.perception.sizes, "tiny": size},
                              val_frame_stride=3)  # fmt: skip
    return path, dataclasses.replace(p, scale="tiny", perception=per)


def make_trainer(path: Path, p, ckpt: Path, **size_fields) -> Trainer:
    if size_fields:
        size = dataclasses.replace(p.perception.sizes["tiny"], **size_fields)
        per = dataclasses.replace(p.perception, sizes={**p.perception.sizes, "tiny": size})
        p = dataclasses.replace(p, perception=per)
    root = zarr.open_group(str(path), mode="r")
    trajs = split_trajectories(root)["train"]
    src = FrameSource(root, trajs)
    tr, va = train_val_frames(trajs, src.frames, p.perception.val_frame_stride)
    w2c, K = (torch.from_numpy(root[k][...]) for k in ("cameras/world_to_camera", "cameras/intrinsics"))
    return Trainer(p, "FluidCubeShake", src, tr, va, w2c, K, ckpt)


def test_batches_draw_foreground_rays_from_target_views(synthetic):
    path, p = synthetic
    root = zarr.open_group(str(path), mode="r")
    src = FrameSource(root, ["000000"])
    from intphys.perception.data import FrameRef

    b = make_batch(src, [FrameRef("000000", 2)], (0, 1), 100, 0.5, np.random.default_rng(0))
    assert b.images.shape == (1, 2, 3, SIZE, SIZE) and b.pixels.shape == (1, 100, 2)
    assert set(b.views.unique().tolist()) <= {2, 3, 4, 5}
    assert (b.labels > 0).sum() >= 50
    rgb = root["trajectories/000000/rgb"][2]
    for k in range(0, 100, 7):
        v, (c, r) = int(b.views[0, k]), b.pixels[0, k].tolist()
        np.testing.assert_allclose(b.rgb[0, k].numpy(), rgb[v, r, c] / 255.0, atol=1e-6)


def test_patch_rays_are_whole_patches_inside_one_target_view(synthetic):
    path, p = synthetic
    root = zarr.open_group(str(path), mode="r")
    src = FrameSource(root, ["000000"])
    from intphys.perception.data import FrameRef

    refs = [FrameRef("000000", 2), FrameRef("000000", 4)]
    b = make_batch(src, refs, (0, 1), 100, 0.5, np.random.default_rng(0), patches=2, patch=5)
    assert b.pixels.shape == (2, 100, 2)  # 50 random rays, then the two patches' 50
    for i, ref in enumerate(refs):
        rgb = root["trajectories/000000/rgb"][ref.frame]
        for k in range(2):
            s = slice(50 + 25 * k, 75 + 25 * k)
            pix, views = b.pixels[i, s].reshape(5, 5, 2), b.views[i, s]
            assert len(views.unique()) == 1 and int(views[0]) in {2, 3, 4, 5}
            c0, r0 = pix[0, 0].tolist()
            assert 0 <= c0 <= SIZE - 5 and 0 <= r0 <= SIZE - 5
            np.testing.assert_array_equal(pix[..., 0].numpy(), c0 + np.arange(5)[None, :].repeat(5, 0))  # row by row
            np.testing.assert_array_equal(pix[..., 1].numpy(), r0 + np.arange(5)[:, None].repeat(5, 1))
            want = rgb[int(views[0]), r0 : r0 + 5, c0 : c0 + 5].reshape(25, 3) / 255.0
            np.testing.assert_allclose(b.rgb[i, s].numpy(), want, atol=1e-6)
    with pytest.raises(ValueError, match="patches of 20 pixels"):
        make_batch(src, refs, (0, 1), 400, 0.5, np.random.default_rng(0), patches=1, patch=20)


def test_patch_ssim_matches_its_naive_reference_and_scikit_image():
    from skimage.metrics import structural_similarity

    from intphys.perception.train import patch_ssim, patch_ssim_naive

    torch.manual_seed(0)
    a = torch.rand(3, 12, 12, 3)
    b = (a + 0.1 * torch.randn_like(a)).clamp(0, 1)
    torch.testing.assert_close(patch_ssim(a, b), patch_ssim_naive(a, b), atol=1e-6, rtol=0)
    assert float(patch_ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    # with the metric's 11-tap window on a whole image: scikit-image's mean SSIM (its
    # border, cropped, is where the window does not fit)
    x = torch.rand(1, 30, 30, 3)
    y = (x + 0.2 * torch.randn_like(x)).clamp(0, 1)
    ref = structural_similarity(x[0].double().numpy(), y[0].double().numpy(), channel_axis=-1, data_range=1.0,
                                gaussian_weights=True, sigma=1.5, use_sample_covariance=False)  # fmt: skip
    assert float(patch_ssim(x, y, window=11)) == pytest.approx(ref, abs=1e-5)
    # differentiable: a blurred patch is pulled towards the truth's contrast
    blur = a.mean((1, 2), keepdim=True).expand_as(a).clone().requires_grad_(True)
    (1 - patch_ssim(blur, a)).backward()
    assert torch.isfinite(blur.grad).all() and blur.grad.abs().sum() > 0


def test_the_patch_ssim_loss_trains_and_enters_the_config_only_when_on(synthetic, tmp_path):
    path, p = synthetic
    per = dataclasses.replace(p.perception, ssim_patch=7)
    q = dataclasses.replace(p, perception=per)
    tr = make_trainer(path, q, tmp_path / "s.pt", ssim_weight=0.2, ssim_patches=1)
    losses = tr.train_step()
    assert 0 < losses["ssim"] < 2 and np.isfinite(losses["total"])  # SSIM is in [-1, 1]
    assert losses["total"] == pytest.approx(losses["rgb"] + per.label_loss_weight * losses["label"]
                                            + 0.2 * losses["ssim"], rel=1e-5)  # fmt: skip
    tr.run()
    config = torch.load(tmp_path / "s.pt", weights_only=False)["config"]
    assert config["size"]["ssim_weight"] == 0.2 and config["perception"]["ssim_patch"] == 7
    with pytest.raises(TrainingError, match=r"size.ssim_weight"):
        make_trainer(path, q, tmp_path / "s.pt", ssim_weight=0.5, ssim_patches=1).resume()
    make_trainer(path, p, tmp_path / "plain.pt", steps=2).run()
    plain = torch.load(tmp_path / "plain.pt", weights_only=False)["config"]
    assert "ssim_weight" not in plain["size"] and "ssim_patch" not in plain["perception"]


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_a_tiny_overfit_at_least_halves_the_loss(synthetic, tmp_path, compute_dtype):
    path, p = synthetic
    torch.set_num_threads(2)
    tr = make_trainer(path, p, tmp_path / "ck.pt", rays_per_frame=128, compute_dtype=compute_dtype)
    assert tr.model.compute_dtype == getattr(torch, compute_dtype)
    tr.train_frames = tr.train_frames[:1]  # one frame: two input views of 16 x 16, the other four the targets
    tr.size = dataclasses.replace(tr.size, batch_frames=1)
    for g in tr.optimizer.param_groups:
        g["lr"] = 2e-3
    fixed = make_batch(tr.source, tr.train_frames, (0, 1), 256, 0.5, np.random.default_rng(5))
    with torch.no_grad():
        before = tr.loss(fixed, None)["total"].item()
    for step in range(1, 81):  # halved by about step 30 in either dtype; stop there (bfloat16 is emulated
        tr.train_step()        # on CPUs without its units, 0.5 s a step)
        if step % 10 == 0:
            with torch.no_grad():
                after = tr.loss(fixed, None)["total"].item()
            if after < 0.5 * before:
                break
    assert all(q.dtype == torch.float32 for q in tr.model.parameters())  # master weights stay float32
    assert after < 0.5 * before, (before, after, step)


def test_resumed_training_reaches_the_same_weights(synthetic, tmp_path):
    path, p = synthetic
    torch.set_num_threads(1)
    straight = make_trainer(path, p, tmp_path / "a.pt")
    straight.run()
    first = make_trainer(path, p, tmp_path / "b.pt", steps=3)  # stopped at a checkpoint ...
    first.run()
    second = make_trainer(path, p, tmp_path / "b.pt")  # ... and resumed to the end
    assert second.resume() and second.step == 3
    second.run()
    assert second.step == straight.step == 6
    for (name, a), b in zip(straight.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_changed_config_refuses_to_resume_naming_the_keys(synthetic, tmp_path):
    path, p = synthetic
    make_trainer(path, p, tmp_path / "c.pt", steps=3).run()
    size = dataclasses.replace(p.perception.sizes["tiny"], learning_rate=3e-4)
    per = dataclasses.replace(p.perception, label_loss_weight=0.5, sizes={**p.perception.sizes, "tiny": size})
    q = dataclasses.replace(p, perception=per)
    with pytest.raises(TrainingError, match=r"perception.label_loss_weight, size.learning_rate"):
        make_trainer(path, q, tmp_path / "c.pt").resume()
    assert make_trainer(path, p, tmp_path / "c.pt", steps=9).resume()  # more steps: a resume


def test_a_checkpoint_of_another_devices_sampler_refuses_to_resume_restoring_nothing():
    """A CUDA generator's state is 16 bytes, a CPU one's 5,056: the config leaves the
    device out, so the refusal must come from the states themselves, before any is set."""
    from intphys.perception.train import rng_state, set_rng_state

    rng, gen = np.random.default_rng(1), torch.Generator().manual_seed(1)
    state = rng_state(np.random.default_rng(2), torch.Generator().manual_seed(2))
    state["torch_sampler"] = torch.zeros(16, dtype=torch.uint8)  # as a CUDA generator's
    before = rng.bit_generator.state, gen.get_state()
    with pytest.raises(TrainingError, match=r"another device \(16-byte state, 5056 bytes on cpu\)"):
        set_rng_state(state, rng, gen)
    assert rng.bit_generator.state == before[0] and torch.equal(gen.get_state(), before[1])


def test_non_finite_loss_stops_with_the_step_and_term_and_keeps_the_last_checkpoint(synthetic, tmp_path, monkeypatch):
    path, p = synthetic
    tr = make_trainer(path, p, tmp_path / "n.pt")
    calls = {"n": 0}
    query = tr.model.query

    def poisoned(*a, **k):
        calls["n"] += 1
        rgb, sigma, logits = query(*a, **k)
        return (rgb * float("nan"), sigma, logits) if tr.step >= 4 else (rgb, sigma, logits)

    monkeypatch.setattr(tr.model, "query", poisoned)
    with pytest.raises(TrainingError, match=r"step 5: the rgb loss is nan"):
        tr.run()
    assert torch.load(tmp_path / "n.pt", weights_only=False)["step"] == 3


def test_mask_carving_empties_points_on_the_background_of_any_input_view():
    p = load_params(REPO / "params.yaml")
    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], 6, 16))
    views = [0, 1, 3, 4]
    torch.manual_seed(0)
    carved = PixelNeRF(16, 2, 1, 2, 1.0, carve_above=0.02).eval()
    plain = PixelNeRF(16, 2, 1, 2, 1.0).eval()
    plain.load_state_dict(carved.state_dict())
    images = torch.rand(1, 4, 3, 16, 16)
    pts = torch.tensor([[[0.0, 0.0, 0.3], [0.0, 0.0, 0.3], [0.0, 0.0, 0.01]]])
    uv, _ = project_points(pts, w2c[views], K[views])
    masks = torch.full((1, 4, 16, 16), 1, dtype=torch.long)  # all fluid
    with torch.no_grad():
        ref = plain.query(plain.encode(images, masks), w2c[views], K[views], (16, 16), pts)[1]
        full = carved.query(carved.encode(images, masks), w2c[views], K[views], (16, 16), pts)[1]
        torch.testing.assert_close(full, ref)  # everything foreground: nothing carved
        # the point's pixel (and its neighbours: the mask is dilated by one) is background in view 1
        c, r = (int(x) for x in uv[0, 1, 0])
        masks[0, 1, max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3] = 0
        out = carved.query(carved.encode(images, masks), w2c[views], K[views], (16, 16), pts)[1]
        ref = plain.query(plain.encode(images, masks), w2c[views], K[views], (16, 16), pts)[1]
    assert (ref > 0).all() and out[0, 0] == 0 and out[0, 1] == 0
    torch.testing.assert_close(out[0, 2], ref[0, 2])  # below the table's margin: left alone


# --- compute precision -----------------------------------------------------------------
def test_bfloat16_compute_follows_the_float32_model_and_returns_float32():
    p = load_params(REPO / "params.yaml")
    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], 6, 16))
    views = [0, 1, 3, 4]
    torch.manual_seed(0)
    ref = PixelNeRF(32, 3, 2, 2, 1.0, carve_above=0.02).eval()
    for blk in ref.blocks:  # blocks start as the identity: give them something to round
        torch.nn.init.normal_(blk.fc1.weight, std=0.05)
    low = PixelNeRF(32, 3, 2, 2, 1.0, carve_above=0.02, compute_dtype=torch.bfloat16).eval()
    low.load_state_dict(ref.state_dict())
    images = torch.rand(1, 4, 3, 16, 16)
    masks = torch.from_numpy(np.random.default_rng(0).choice([0, 1, 3], (1, 4, 16, 16)))
    pts = torch.rand(1, 200, 3) * 0.4 - 0.2 + torch.tensor([0.0, 0.0, 0.2])
    with torch.no_grad():
        a = ref.query(ref.encode(images, masks), w2c[views], K[views], (16, 16), pts)
        fb = low.encode(images, masks)
        b = low.query(fb, w2c[views], K[views], (16, 16), pts)
    assert fb.dtype == torch.bfloat16  # the feature maps: half the memory
    for x, y in zip(a, b, strict=True):
        assert y.dtype == torch.float32
        assert float((x - y).norm() / x.norm()) < 0.03
    # and a float32 size builds the model that was always built: no autocast anywhere
    fp32 = dataclasses.replace(p.perception.sizes["default"], compute_dtype="float32")
    assert build_model(fp32, p.perception, "FluidCubeShake").compute_dtype == torch.float32


@pytest.mark.parametrize(("compute_dtype", "view_frame"),
                         [(torch.float32, False), (torch.bfloat16, False), (torch.float32, True)])  # fmt: skip
@pytest.mark.parametrize("combine_block", [1, 3])
def test_a_query_without_autograd_equals_the_autograd_one_bit_for_bit(monkeypatch, compute_dtype, view_frame,
                                                                      combine_block):  # fmt: skip
    """Without autograd the encoder's sum and the blocks work in place and the points go
    through the MLP in cache-sized slices: the same values, which extraction's results
    (and the committed points) rely on."""
    p = load_params(REPO / "params.yaml")
    w2c, K = (torch.from_numpy(a) for a in camera_rig(p.render.cameras["FluidCubeShake"], 6, 16))
    views = [0, 1, 3, 4]
    torch.manual_seed(0)
    model = PixelNeRF(32, 3, combine_block, 2, 1.0, carve_above=0.02, compute_dtype=compute_dtype,
                      view_frame=view_frame).eval()  # fmt: skip
    for blk in model.blocks:  # blocks start as the identity: make them count
        torch.nn.init.normal_(blk.fc1.weight, std=0.05)
    images = torch.rand(1, 4, 3, 16, 16)
    masks = torch.from_numpy(np.random.default_rng(0).choice([0, 1, 3], (1, 4, 16, 16)))
    pts = torch.rand(1, 1000, 3) * 0.4 - 0.2 + torch.tensor([0.0, 0.0, 0.2])
    with torch.enable_grad():
        feats = model.encode(images, masks)
        ref = [t.detach() for t in model.query(feats, w2c[views], K[views], (16, 16), pts)]
    monkeypatch.setattr("intphys.perception.model.QUERY_ELEMENTS", 4 * 32 * 96)  # slices of 96 points: 11 of them
    with torch.no_grad():
        fast_feats = model.encode(images, masks)
        out = model.query(fast_feats, w2c[views], K[views], (16, 16), pts)
    assert torch.equal(fast_feats, feats.detach())
    for a, b in zip(ref, out, strict=True):
        assert torch.equal(a, b)
    assert ref[1].std() > 0  # a density that varies: the comparison is not of constants


def test_the_view_frame_code_tells_a_views_branch_the_points_depth():
    """With ``view_frame`` a view's branch sees where the point lies along that camera's
    ray: two points on one ray of every input view share their features, and only the
    per-view code separates them once the world-frame code is silenced."""
    torch.manual_seed(0)
    w2c = torch.eye(4)[None]
    w2c[0, 2, 3] = -3.0  # one camera on the z axis, looking down -z at the origin
    K = torch.tensor([[[16.0, 0.0, 8.0], [0.0, 16.0, 8.0], [0.0, 0.0, 1.0]]])
    images, masks = torch.rand(1, 1, 3, 16, 16), torch.zeros(1, 1, 16, 16, dtype=torch.long)
    pts = torch.tensor([[[0.1, 0.1, 0.5], [0.16, 0.16, -1.0]]])  # depths 2.5 and 4: the same pixel
    for view_frame in (False, True):
        model = PixelNeRF(16, 2, 1, 2, 1.0, view_frame=view_frame).eval()
        with torch.no_grad():
            model.lin_in.weight.zero_()  # the world-frame code says nothing
            feats = model.encode(images, masks)
            _, sigma, _ = model.query(feats, w2c, K, (16, 16), pts)
        uv, _ = project_points(pts, w2c, K)
        torch.testing.assert_close(uv[0, 0, 0], uv[0, 0, 1])
        assert (sigma[0, 0] != sigma[0, 1]) == view_frame
    # and the switch enters the training config only when on (earlier checkpoints stay valid)
    p = load_params(REPO / "params.yaml")
    from intphys.perception.train import training_config

    assert "view_frame" not in training_config(dataclasses.replace(p, perception=dataclasses.replace(
        p.perception, view_frame=False)), "FluidPour", 64, 64)["perception"]  # fmt: skip
    on = dataclasses.replace(p, perception=dataclasses.replace(p.perception, view_frame=True))
    assert training_config(on, "FluidPour", 64, 64)["perception"]["view_frame"] is True
    assert build_model(on.perception.sizes["tiny"], on.perception, "FluidPour").lin_view is not None


def test_compute_dtype_enters_the_training_config_only_when_not_float32(synthetic, tmp_path):
    path, p = synthetic
    make_trainer(path, p, tmp_path / "d.pt", steps=3).run()
    assert "compute_dtype" not in torch.load(tmp_path / "d.pt", weights_only=False)["config"]["size"]
    with pytest.raises(TrainingError, match=r"size.compute_dtype"):
        make_trainer(path, p, tmp_path / "d.pt", compute_dtype="bfloat16").resume()
