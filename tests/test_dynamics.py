"""The dynamics module: graph building, the network's symmetries, the rigid constraint,
the losses against naive references, training (overfit, resume, NaN guard) and rollouts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from intphys.config import SCENES
from intphys.dynamics import model as model_module
from intphys.dynamics.data import (
    Episode,
    displacement_history,
    rotate_episode,
    rotation_z,
    thin_shape_points,
    tracked_particles,
)
from intphys.dynamics.graph import SHAPE_CLASS, batch_graphs, build_graph, radius_edges, radius_edges_naive
from intphys.dynamics.model import (
    DynamicsNet,
    Normaliser,
    SplitLinear,
    aggregate,
    aggregate_naive,
    aggregate_sorted,
    end_bags,
    gather_ends,
    linear_relu,
    linear_relu_naive,
    receiver_segments,
    relu_,
    rigid_fit,
    rigid_project,
    stack_ends,
)
from intphys.dynamics.rollout import chamfer_per_object, rollout, rollout_follow_shape, rollout_static
from intphys.dynamics.train import (
    PointState,
    StepSettings,
    Trainer,
    TrainingError,
    frame_loss,
    step_settings,
    windows_loss,
)
from intphys.dynamics.walls import keep_off_walls, keep_off_walls_naive
from intphys.labels import CUBE0, FLUID, cube_label
from intphys.metrics.pointsets import (
    centroid_gap,
    chamfer,
    chamfer_naive,
    chamfer_np,
    spacing_loss,
    spacing_loss_naive,
)

ST = StepSettings(history=2, radius=0.35, d_min=0.08, spacing_weight=10.0, rollout_steps=2, supervision="points")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def toy_episode(frames: int = 8, seed: int = 0, cube: bool = True, resample: bool = True) -> Episode:
    """A box of shape points sliding along x, carrying a block of fluid points (and a
    cube) with it; with ``resample`` the fluid points are drawn anew every frame (no
    correspondence), else the same block rides along."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-0.5, 0.5, 6)
    floor = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    wall = np.stack(np.meshgrid([-0.6, 0.6], g, np.linspace(0, 0.5, 4), indexing="ij"), -1).reshape(-1, 3)
    box = np.concatenate([floor, wall]).astype(np.float32)
    shift = np.cumsum(np.r_[0.0, rng.uniform(0.0, 0.06, frames - 1)])
    shapes = np.stack([box + [s, 0, 0] for s in shift]).astype(np.float32)
    out = []
    block = rng.uniform([-0.45, -0.45, 0.05], [0.0, 0.45, 0.3], (40, 3))
    for f in range(frames):
        if resample:
            block = rng.uniform([-0.45, -0.45, 0.05], [0.0, 0.45, 0.3], (40, 3))
        fluid = block + [shift[f], 0, 0]
        pts, labels = [fluid], [np.full(40, FLUID)]
        if cube:
            c = np.stack(np.meshgrid(*[np.linspace(0.1, 0.3, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
            pts.append(c + [shift[f], 0, 0])
            labels.append(np.full(len(c), CUBE0))
        out.append((np.concatenate(pts).astype(np.float32), np.concatenate(labels).astype(np.uint8)))
    return Episode("000000", "Env1", "train", out, shapes)


def net(seed: int = 0, history: int = 2, hidden: int = 32) -> DynamicsNet:
    torch.manual_seed(seed)
    return DynamicsNet(history=history, hidden=hidden, steps=2, displacement_scale=0.03, radius=0.35)


def graph_of(ep: Episode, t: int, pts: np.ndarray | None = None, shift=(0.0, 0.0, 0.0)):
    p, labels = ep.frames[t]
    p = p if pts is None else pts
    spos, shist, snext = ep.shape_state(t, 2)
    s = np.asarray(shift, np.float32)
    return build_graph(torch.as_tensor(p + s), labels, torch.zeros(len(p), 2, 3), spos + s, shist, snext, 0.35)


# --- graphs ---------------------------------------------------------------------------
def test_radius_graph_equals_brute_force_including_points_at_delta():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (120, 3))
    x = np.concatenate([x, [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.25, 0.0]]])  # exactly 0.5 and 0.25 apart
    for r in (0.5, 0.25, 0.2):
        fast = set(zip(*radius_edges(x, r), strict=True))
        naive = set(zip(*radius_edges_naive(x, r), strict=True))
        assert fast == naive and len(fast) > 0
        assert all((j, i) in fast for i, j in fast) and all(i != j for i, j in fast)
    n = len(x)
    assert (n - 3, n - 2) in set(zip(*radius_edges(x, 0.5), strict=True))


def test_graph_holds_only_the_shape_points_in_reach_and_shapes_only_send():
    ep = toy_episode()
    g = graph_of(ep, 3)
    assert g.objects == len(ep.frames[3][0])
    shapes = g.pos[g.objects:].numpy()
    assert 0 < len(shapes) <= ep.shapes.shape[1]
    d = np.linalg.norm(shapes[:, None] - ep.frames[3][0][None], axis=-1).min(1)
    assert (d <= 0.35 + 1e-6).all()
    assert (g.cls[g.receivers] != SHAPE_CLASS).all() and (g.cls[g.senders] == SHAPE_CLASS).any()


def test_batched_graphs_predict_what_each_graph_predicts_alone():
    ep = toy_episode()
    model = net()
    gs = [graph_of(ep, t) for t in (1, 4)]
    batch, slices = batch_graphs(gs)
    together = model(batch)
    for g, sl in zip(gs, slices, strict=True):
        torch.testing.assert_close(together[sl], model(g)[: g.objects], atol=1e-5, rtol=1e-5)


def test_batched_graphs_predict_what_each_graph_predicts_alone_in_the_bfloat16_turned_step():
    ep = toy_episode()
    model = net()
    torch.nn.init.normal_(model.predictor[-1].weight, std=0.1)
    gs = [graph_of(ep, t) for t in (1, 4)]
    batch, slices = batch_graphs(gs)
    with torch.no_grad():
        together = model(batch, 4, torch.bfloat16)
        for g, sl in zip(gs, slices, strict=True):
            alone = model(g, 4, torch.bfloat16)[: g.objects]
            assert alone.abs().max() > 1e-3  # the objects move: a zero answer would pass too
            torch.testing.assert_close(together[sl], alone, atol=1e-5, rtol=1e-3)


# --- the network ----------------------------------------------------------------------
def test_normaliser_round_trips():
    norm = Normaliser(0.03, 0.2)
    d = torch.randn(10, 3)
    torch.testing.assert_close(norm.displacement_inverse(norm.displacement(d)), d)
    torch.testing.assert_close(norm.offset_inverse(norm.offset(d)), d)


def test_aggregate_equals_naive():
    m, r = torch.randn(50, 4), torch.randint(0, 9, (50,))
    torch.testing.assert_close(aggregate(m, r, 10), aggregate_naive(m, r, 10))


def test_receiver_segments_sort_stably_and_their_sums_are_the_training_sums_bit_for_bit():
    m, r = torch.randn(200, 4), torch.randint(0, 8, (200,))  # nodes 8 and 9 receive nothing
    for nodes in (10, 40_000):  # 16-bit keys sorted by numpy; past them, torch's sort
        order, offsets = receiver_segments(r, nodes)
        assert torch.equal(order, torch.argsort(r, stable=True))
        assert torch.equal(offsets[:10], torch.searchsorted(r[order], torch.arange(10))) and len(offsets) == nodes
    order, offsets = receiver_segments(r, 10)
    sums = aggregate_sorted(m[order], offsets)
    torch.testing.assert_close(sums, aggregate_naive(m, r, 10))
    # each receiver's messages summed in their order, as index_add_: rollouts keep their values
    assert torch.equal(sums, aggregate(m, r, 10)) and torch.equal(sums[8:], torch.zeros(2, 4))


def test_gather_ends_is_the_split_layer_on_the_node_parts():
    layer, nodes = SplitLinear(5, 0, 6), torch.randn(7, 5)
    rec, snd = torch.randint(0, 7, (30,)), torch.randint(0, 7, (30,))
    weight, bias = stack_ends(layer.receiver.weight, layer.receiver.bias, layer.sender.weight)
    with torch.no_grad():
        torch.testing.assert_close(gather_ends(nodes, end_bags(rec, snd), weight, bias), layer(nodes, rec, snd, None))
        torch.testing.assert_close(gather_ends(nodes, end_bags(rec, snd), weight, bias),
                                   layer.full(torch.cat([nodes[rec], nodes[snd]], 1)))  # fmt: skip


def test_forward_equals_algorithm_1_written_out_values_and_gradients():
    m = net(3)
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)  # else an untrained model predicts zeros
    g = graph_of(toy_episode(seed=3), 2)
    pos = g.pos.clone().requires_grad_(True)
    g = dataclasses.replace(g, pos=pos)
    fast, naive = m(g), m.forward_naive(g)
    torch.testing.assert_close(fast, naive, rtol=1e-5, atol=1e-6)
    assert fast[: g.objects].abs().max() > 1e-4  # the objects do move
    with torch.no_grad():  # the rollouts' path gathers differently, to the same values
        assert torch.equal(m(g), fast.detach())
    grads = [torch.autograd.grad(out.square().sum(), [pos, *m.parameters()]) for out in (fast, naive)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_pad_linear_gives_the_layer_itself_and_zero_channels():
    torch.manual_seed(0)
    layer = torch.nn.Linear(5 + 6, 6)
    a, b = torch.randn(4, 5), torch.randn(4, 6)
    w, bias = model_module.pad_linear(layer.weight, layer.bias, 8, [(5, 5), (6, 8)])
    assert w.shape == (8, 13) and bias.shape == (8,)
    out = torch.nn.functional.linear(torch.cat([a, torch.nn.functional.pad(b, (0, 2))], 1), w, bias)
    torch.testing.assert_close(out[:, :6], layer(torch.cat([a, b], 1)))
    assert torch.equal(out[:, 6:], torch.zeros(4, 2))
    assert model_module.pad_linear(layer.weight, layer.bias, 6, [(11, 11)])[0] is layer.weight  # nothing to pad


@pytest.mark.parametrize("hidden", [30, 150])
def test_a_padded_width_is_the_same_network_and_training_on_it_the_same_training(hidden: int):
    """hidden 30 runs 32 wide, 150 152 (``PAD_MULTIPLE``). Training (autograd): the plain
    modules' values and gradients bit for bit, over two-step windows with a rigid cube
    and the optimiser's steps, padded where ``padded_training_exact`` finds this CPU
    exact at that size (on the AVX2 CPU: 150, not 30). Rollouts (no autograd): the
    outputs of Algorithm 1 written out."""
    assert model_module.padded_width(30) == 32 and model_module.padded_width(150) == 152
    ep = toy_episode(seed=3)
    padded, plain = net(3, hidden=hidden), net(3, hidden=hidden)
    plain.raw_displacement = plain.plain_displacement  # instance attribute: shadows the method
    calls, padded_path = [], padded.padded_train_displacement
    padded.padded_train_displacement = lambda g: calls.append(g) or padded_path(g)
    for m in (padded, plain):
        torch.nn.init.normal_(m.predictor[-1].weight, generator=torch.Generator().manual_seed(1), std=0.1)
    opts = [torch.optim.Adam(m.parameters(), lr=1e-2) for m in (padded, plain)]
    for windows in ([(0, 0), (0, 3)], [(0, 1), (0, 4)], [(0, 2)]):
        losses = []
        for m, opt in zip((padded, plain), opts, strict=True):
            opt.zero_grad()
            loss = windows_loss(m, [ep], windows, ST)["total"]
            loss.backward()
            losses.append(loss.detach())
            opt.step()
        assert torch.equal(*losses) and losses[0] > 0
        for (name, a), b in zip(padded.named_parameters(), plain.parameters(), strict=True):
            assert torch.equal(a.grad, b.grad), name
            assert torch.equal(a, b), name
    assert bool(calls) == model_module.padded_training_exact(2, hidden, 2, torch.get_num_threads())
    del padded.padded_train_displacement
    m, g = padded, graph_of(ep, 2)
    trained = m(g)
    with torch.no_grad():
        assert m.padded_weights()["edge_rest"][0][0].shape == (model_module.padded_width(hidden),) * 2
        rolled = m(g)
        torch.testing.assert_close(rolled, m.forward_naive(g), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(rolled, trained.detach(), rtol=1e-5, atol=1e-6)
        assert rolled[: g.objects].abs().max() > 1e-4  # the objects do move
        assert m.padded_weights() is m.padded_weights()  # padded once per rollout, not per step
        shapes = g.cls == SHAPE_CLASS  # their predictor rows are never run: they take their known step
        assert shapes.any() and torch.equal(m.raw_displacement(g)[shapes], torch.zeros(int(shapes.sum()), 3))
        m.prop_node.weight.mul_(2.0)  # in place, as an optimiser step or load_state_dict
        assert not torch.equal(m(g), rolled)
        torch.testing.assert_close(m(g), m.forward_naive(g), rtol=1e-5, atol=1e-6)


def test_translation_invariance():
    ep, model = toy_episode(), net()
    a = model(graph_of(ep, 3))
    b = model(graph_of(ep, 3, shift=(3.0, -2.0, 1.5)))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_permutation_equivariance():
    ep, model = toy_episode(), net()
    pts, labels = ep.frames[3]
    perm = np.random.default_rng(0).permutation(len(pts))
    spos, shist, snext = ep.shape_state(3, 2)
    a = model(build_graph(torch.as_tensor(pts), labels, torch.zeros(len(pts), 2, 3), spos, shist, snext, 0.35))
    b = model(build_graph(torch.as_tensor(pts[perm]), labels[perm], torch.zeros(len(pts), 2, 3), spos, shist, snext,
                          0.35))  # fmt: skip
    torch.testing.assert_close(a[: len(pts)][perm], b[: len(pts)], atol=1e-5, rtol=1e-5)


def test_shapes_move_as_known():
    ep, model = toy_episode(), net()
    g = graph_of(ep, 2)
    disp = model(g)
    torch.testing.assert_close(disp[g.objects:], g.next_disp[g.objects:])


def test_frame_average_is_equivariant_to_quarter_turns_cancels_a_fixed_drift_and_keeps_rigid_and_shapes():
    m = net(5)
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)
    ep = toy_episode(seed=5)
    g = graph_of(ep, 3)
    with torch.no_grad():
        assert torch.equal(m(g, 1), m(g))  # one turn is the plain network
        quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        turned = dataclasses.replace(g, pos=g.pos @ quarter.T, history=g.history @ quarter.T,
                                     next_disp=g.next_disp @ quarter.T)  # fmt: skip
        plain_gap = (m(turned) - m(g) @ quarter.T).abs().max()
        avg = m(g, 4)
        torch.testing.assert_close(m(turned, 4), avg @ quarter.T, atol=1e-6, rtol=1e-5)
        assert plain_gap > 100 * (m(turned, 4) - avg @ quarter.T).abs().max()  # the plain network is not
        torch.testing.assert_close(avg[g.objects:], g.next_disp[g.objects:])  # shapes still move as known
        cube = torch.nonzero(g.instance == 0).squeeze(1)
        src, dst = g.pos[cube], g.pos[cube] + avg[cube]
        r, t = rigid_fit(src, dst)
        torch.testing.assert_close(src @ r.T + t, dst, atol=1e-5, rtol=1e-5)  # still one rigid motion
        # a network that answers everything with the same horizontal drift: averaged, the drift is gone
        m.predictor[-1].weight.zero_()
        m.predictor[-1].bias.copy_(torch.tensor([0.5, -0.3, 0.2]))
        fluid = torch.nonzero(g.instance < 0).squeeze(1)[: g.objects - len(cube)]
        drift = m(g, 4)[fluid]
        torch.testing.assert_close(drift[:, :2], torch.zeros_like(drift[:, :2]), atol=1e-6, rtol=0)
        torch.testing.assert_close(drift[:, 2], m(g)[fluid, 2])  # the vertical part stays


def test_the_one_pass_turned_step_equals_the_turn_loop_in_float32_and_stays_near_it_in_bfloat16():
    m = net(5)
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)
    g = graph_of(toy_episode(seed=5), 3)
    objects, cube = slice(0, g.objects), torch.nonzero(g.instance == 0).squeeze(1)
    with torch.no_grad():
        assert torch.equal(m(g, 4), m.forward_turns_loop(g, 4))  # float32 rollouts: the loop, as they always ran
        for turns in (1, 4):
            ref = m.forward_turns_loop(g, turns)
            torch.testing.assert_close(m._predict(g, m.turned_displacement(g, turns)), ref, atol=1e-6, rtol=1e-5)
            low = m(g, turns, torch.bfloat16)
            err = float((low - ref)[objects].norm() / ref[objects].norm())
            assert 0 < err < 0.02, err  # rounded, not equal; within 2% of the float32 step
            torch.testing.assert_close(low[g.objects:], g.next_disp[g.objects:])  # shapes still as known
            src, dst = g.pos[cube], g.pos[cube] + low[cube]
            r, t = rigid_fit(src, dst)
            torch.testing.assert_close(src @ r.T + t, dst, atol=1e-5, rtol=1e-5)  # still one rigid motion
        # the 4-turn average stays equivariant to quarter turns in bfloat16, up to its rounding
        quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        turned = dataclasses.replace(g, pos=g.pos @ quarter.T, history=g.history @ quarter.T,
                                     next_disp=g.next_disp @ quarter.T)  # fmt: skip
        plain_gap = (m(turned) - m(g) @ quarter.T)[objects].abs().max()
        low_gap = (m(turned, 4, torch.bfloat16) - m(g, 4, torch.bfloat16) @ quarter.T)[objects].abs().max()
        assert plain_gap > 10 * low_gap


def test_the_cast_weights_are_kept_between_steps_and_follow_every_parameter_change():
    m = net(5)
    torch.nn.init.normal_(m.predictor[-1].weight, std=0.1)
    g = graph_of(toy_episode(seed=5), 3)
    with torch.no_grad():
        before = m(g, 4, torch.bfloat16)
        assert m.cast_weights(torch.bfloat16) is m.cast_weights(torch.bfloat16)  # cast once per rollout, not per step
        m.prop_node.weight.mul_(2.0)  # in place, as an optimiser step or load_state_dict
        after = m(g, 4, torch.bfloat16)
        assert not torch.equal(after, before)
        fresh = net(5)
        fresh.load_state_dict(m.state_dict())
        assert torch.equal(after, fresh(g, 4, torch.bfloat16))
        other = net(7)
        torch.nn.init.normal_(other.predictor[-1].weight, std=0.1)
        m.load_state_dict(other.state_dict())
        assert torch.equal(m(g, 4, torch.bfloat16), other(g, 4, torch.bfloat16))


def test_the_bfloat16_relu_on_the_bits_is_torchs_relu_for_every_value():
    every = torch.arange(-(2**15), 2**15, dtype=torch.int32).to(torch.int16).view(torch.bfloat16)
    values = every[~torch.isnan(every)]  # +-0, subnormals, +-inf included
    ours = relu_(values.clone())
    assert torch.equal(ours, torch.relu(values))  # as values: -0 == 0
    assert not (ours.view(torch.int16) < 0).any()  # no negative bit pattern left (-0 becomes +0)
    x = torch.randn(50, 7)
    assert torch.equal(relu_(x.clone()), torch.relu(x))  # float32: torch's own


@pytest.mark.parametrize("fused", [True, False])
def test_linear_relu_against_the_naive_layer_with_and_without_the_fused_product(fused, monkeypatch):
    if not fused:
        monkeypatch.setattr(model_module, "_FUSED_LINEAR", None)
    elif model_module._FUSED_LINEAR is None:
        pytest.skip("this torch build has no fused oneDNN linear")
    elif not model_module._cpu_bfloat16():
        pytest.skip("this CPU has no bfloat16 units, which the fused bfloat16 linear needs")
    torch.manual_seed(0)
    x, w, b = torch.randn(300, 40), torch.randn(24, 40) / 6, torch.randn(24)
    torch.testing.assert_close(linear_relu(x, w, b), linear_relu_naive(x, w, b))
    low = linear_relu(x.bfloat16(), w.bfloat16(), b.bfloat16())
    assert low.dtype == torch.bfloat16
    torch.testing.assert_close(low.float(), linear_relu_naive(x, w, b), atol=0.05, rtol=0.02)


def test_rollouts_use_the_frame_average_and_training_steps_without_it(params, tmp_path):
    ep, model = toy_episode(frames=5), net(2)
    torch.nn.init.normal_(model.predictor[-1].weight, std=0.1)
    plain, avg = rollout(model, ep, ST), rollout(model, ep, dataclasses.replace(ST, turns=4))
    assert not np.allclose(plain[-1][0], avg[-1][0])
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    table = {s: {k: 4 for k in ("tiny", "default", "paper")} for s in ("FluidPour", "FluidCubeShake", "GranularPush")}
    q = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, frame_average=table))
    assert step_settings(q, "FluidCubeShake").turns == 4
    tr = Trainer(q, "FluidCubeShake", [ep], [ep], tmp_path / "f.pt")
    assert tr.st.turns == 1
    assert tr.config == Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "g.pt").config  # resumable alike
    # the rollouts' precision likewise: rollouts only
    low = {s: {k: "bfloat16" for k in ("tiny", "default", "paper")} for s in table}
    r = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, rollout_dtype=low))
    assert step_settings(r, "GranularPush").dtype == "bfloat16"
    tr = Trainer(r, "GranularPush", [ep], [ep], tmp_path / "h.pt")
    assert tr.st.dtype == "float32"
    assert tr.config == Trainer(p, "GranularPush", [ep], [ep], tmp_path / "i.pt").config
    bf = rollout(model, ep, dataclasses.replace(ST, turns=4, dtype="bfloat16"))
    gap = np.abs(bf[-1][0] - avg[-1][0]).max()
    assert 0 < gap < 0.02 * np.abs(avg[-1][0] - ep.frames[0][0]).max()  # rounded, within 2% of the motion


def test_base_motion_gives_objects_their_nearest_shape_step_and_an_untrained_model_follows_the_shapes():
    ep = toy_episode(frames=6, seed=2, cube=False)
    spos, shist, snext = ep.shape_state(2, 2)
    pts, labels = ep.frames[2]
    on = build_graph(torch.as_tensor(pts), labels, torch.zeros(len(pts), 2, 3), spos, shist, snext, 0.35, True)
    off = build_graph(torch.as_tensor(pts), labels, torch.zeros(len(pts), 2, 3), spos, shist, snext, 0.35)
    near = np.argmin(np.linalg.norm(pts[:, None] - spos[None], axis=-1), 1)  # brute force, at any distance
    np.testing.assert_array_equal(on.next_disp[: on.objects].numpy(), snext[near])
    assert not off.next_disp[: off.objects].any()
    torch.testing.assert_close(on.next_disp[on.objects:], off.next_disp[off.objects:])  # shapes as before
    # the predictor's last layer starts at zero: an untrained model is "move with the nearest shape"
    st = dataclasses.replace(ST, base_motion="nearest_shape")
    follow, ours = rollout_follow_shape(ep), rollout(net(3), ep, st)
    for (a, _), (b, _) in zip(follow, ours, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5, rtol=0)
    assert np.allclose(rollout(net(3), ep, ST)[-1][0], ep.frames[0][0])  # without it: nothing moves


def test_base_motion_none_keeps_the_training_config_and_nearest_shape_changes_it(params, tmp_path):
    ep = toy_episode(frames=5)
    epochs = {s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")}
    p, q = small_params(params, epochs=epochs), small_params(params, base_motion="nearest_shape", epochs=epochs)
    plain, based = Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "a.pt"), \
        Trainer(q, "FluidCubeShake", [ep], [ep], tmp_path / "b.pt")  # fmt: skip
    assert "base_motion" not in plain.config["dynamics"]  # the model of checkpoints made before the key
    assert based.config["dynamics"]["base_motion"] == "nearest_shape"
    assert based.st.base_motion == "nearest_shape" and plain.st.base_motion == "none"


def test_domain_clamp_holds_rollouts_in_the_box_and_leaves_training_alone(params, tmp_path):
    ep, model = toy_episode(frames=6, cube=False), net(2)
    with torch.no_grad():  # every point pushed down and along x, hard: through the floor, out of the box
        model.predictor[-1].bias.copy_(torch.tensor([10.0, 0.0, -5.0]))
    lo, hi = (-1.0, -1.0, 0.0), (0.9, 1.0, 1.0)
    free, boxed = rollout(model, ep, ST), rollout(model, ep, dataclasses.replace(ST, domain=(lo, hi)))
    assert free[-1][0][:, 2].max() < 0 and free[-1][0][:, 0].min() > 0.9  # without the clamp: gone
    for pts, _ in boxed:
        assert (pts >= np.float32(lo)).all() and (pts <= np.float32(hi)).all()
    np.testing.assert_array_equal(boxed[-1][0][:, 2], 0.0)  # on the table top, exactly
    np.testing.assert_array_equal(boxed[-1][0][:, 0], np.float32(0.9))  # against the wall
    inside = ((free[1][0] >= lo) & (free[1][0] <= hi)).all(1)  # first step: a point that stays in is not touched
    assert inside.any()
    np.testing.assert_array_equal(boxed[1][0][inside], free[1][0][inside])
    # from the params: the scene's simulation box; rollouts only, so checkpoints stay valid
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    sc = p.scenes.FluidPour
    assert p.dynamics.domain_clamp
    assert step_settings(p, "FluidPour").domain == (tuple(sc.domain_min), tuple(sc.domain_max))
    off = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, domain_clamp=False))
    assert step_settings(off, "FluidPour").domain is None
    tr = Trainer(p, "FluidPour", [ep], [ep], tmp_path / "c.pt")
    assert tr.st.domain is None
    assert tr.config == Trainer(off, "FluidPour", [ep], [ep], tmp_path / "d.pt").config


def container(centre_x: float, angle: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A FluidCubeShake-like open box as walls (shape 1: floor and four walls of a 1.3 x
    1.3 x 1 container) and its world-from-shape pose, turned by ``angle`` about z."""
    boxes = np.array([[1, 0, 0, 0.015, 0.66, 0.66, 0.015], [1, 0.645, 0, 0.515, 0.015, 0.66, 0.485],
                      [1, -0.645, 0, 0.515, 0.015, 0.66, 0.485], [1, 0, 0.645, 0.515, 0.63, 0.015, 0.485],
                      [1, 0, -0.645, 0.515, 0.63, 0.015, 0.485], [0, 0, 0, -0.5, 3, 3, 0.5]], np.float32)
    pose = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))  # shape 0: the table, left to the domain clamp
    pose[1, :3, :3] = rotation_z(angle)
    pose[1, 0, 3] = centre_x
    return boxes, pose


def test_walls_stop_points_at_the_face_they_would_cross_and_leave_the_rest():
    boxes, pose0 = container(0.0)
    _, pose1 = container(0.05)  # the container moves +x by 0.05
    old = np.array([[0.55, 0.0, 0.5],    # inside, moving out through the +x wall
                    [-0.55, 0.2, 0.4],   # inside, moving a little: stays inside
                    [0.68, 0.0, 0.5],    # just outside, the wall coming at it: pushed along
                    [0.55, 0.0, 1.2],    # above the rim: passes over
                    [0.0, 0.0, 0.2],     # inside, falling through the floor
                    [0.0, 0.55, 0.5]], np.float32)  # inside, moving out through the +y wall
    new = old + np.array([[0.3, 0, 0], [0.02, 0, 0], [0.0, 0, 0], [0.3, 0, 0], [0, 0, -0.3], [0, 0.3, 0]],
                         np.float32)  # fmt: skip
    labels = np.full(len(old), FLUID, np.uint8)
    got = keep_off_walls(torch.as_tensor(old), torch.as_tensor(new), labels, boxes, pose0, pose1).numpy()
    np.testing.assert_allclose(got[0], [0.05 + 0.63, 0.0, 0.5], atol=1e-6)  # at the wall's inner face
    np.testing.assert_array_equal(got[1], new[1])
    np.testing.assert_allclose(got[2], [0.05 + 0.66, 0.0, 0.5], atol=1e-6)  # at its outer face
    np.testing.assert_array_equal(got[3], new[3])
    np.testing.assert_allclose(got[4], [0.0, 0.0, 0.03], atol=1e-6)  # on the floor
    np.testing.assert_allclose(got[5], [0.0, 0.63, 0.5], atol=1e-6)
    np.testing.assert_allclose(got, keep_off_walls_naive(old, new, labels, boxes, pose0, pose1), atol=1e-5)


def test_walls_move_a_rigid_object_whole_and_match_the_naive_reference_in_a_turned_frame():
    rng = np.random.default_rng(3)
    boxes, pose0 = container(0.2, angle=0.7)
    _, pose1 = container(0.25, angle=0.75)
    local = np.stack(np.meshgrid(*[np.linspace(-0.1, 0.1, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    cube = local + [0.45, 0.1, 0.5]  # near the +x wall, in the container's frame
    fluid = rng.uniform([-0.6, -0.6, 0.05], [0.6, 0.6, 0.9], (200, 3))
    old_local = np.concatenate([cube, fluid]).astype(np.float32)
    old = (old_local @ pose0[1, :3, :3].T + pose0[1, :3, 3]).astype(np.float32)
    step = np.concatenate([np.tile([[0.25, 0.0, 0.0]], (len(cube), 1)), rng.normal(0, 0.15, (200, 3))])
    new = (old + step @ pose0[1, :3, :3].T).astype(np.float32)  # the cube driven into its wall
    labels = np.r_[np.full(len(cube), CUBE0), np.full(200, FLUID)].astype(np.uint8)
    got = keep_off_walls(torch.as_tensor(old), torch.as_tensor(new), labels, boxes, pose0, pose1).numpy()
    ref = keep_off_walls_naive(old, new, labels, boxes, pose0, pose1)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    shift = got[: len(cube)] - new[: len(cube)]
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-6)  # rigid: one translation
    assert np.linalg.norm(shift[0]) > 0.05
    inv = np.linalg.inv(pose1[1])
    cube_local = got[: len(cube)] @ inv[:3, :3].T + inv[:3, 3]
    assert cube_local[:, 0].max() <= 0.63 + 1e-5  # the whole cube inside the wall's inner face
    moved = np.abs(got[len(cube):] - new[len(cube):]).max(1) > 0
    assert 0 < moved.sum() < 200  # some fluid points stopped, most not


def test_shape_walls_act_in_rollouts_only_and_load_with_the_episodes(params, tmp_path):
    ep, model = toy_episode(frames=6, cube=False), net(2)
    with torch.no_grad():  # every point pushed along +x, hard: through the box's +x wall
        model.predictor[-1].bias.copy_(torch.tensor([10.0, 0.0, 0.0]))
    boxes = np.array([[1, 0.6, 0.0, 0.25, 0.01, 1.0, 1.0]], np.float32)  # the toy box's +x wall, made tall
    poses = np.tile(np.eye(4, dtype=np.float32), (ep.length, 2, 1, 1))
    poses[:, 1, :3, 3] = ep.shapes[:, 0] - ep.shapes[0, 0]  # the box's shift per frame
    walled = dataclasses.replace(ep, boxes=boxes, poses=poses)
    free = rollout(model, walled, ST)
    kept = rollout(model, walled, dataclasses.replace(ST, walls=True))
    assert free[-1][0][:, 0].max() > 1.0
    for f, (pts, _) in enumerate(kept):
        assert (pts[:, 0] <= poses[f, 1, 0, 3] + 0.59 + 1e-5).all()  # never past the wall's inner face
    np.testing.assert_array_equal(rollout(model, ep, dataclasses.replace(ST, walls=True))[-1][0], free[-1][0])
    turned = rotate_episode(walled, rotation_z(0.5), 0.0)  # the walls turn with the episode
    np.testing.assert_allclose(turned.poses[:, 1, :3, 3], walled.poses[:, 1, :3, 3] @ rotation_z(0.5).T, atol=1e-6)
    on = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    assert on.dynamics.shape_walls == {"FluidPour": True, "FluidCubeShake": True, "GranularPush": False}  # defaults
    off = dataclasses.replace(on, dynamics=dataclasses.replace(on.dynamics, shape_walls=dict.fromkeys(SCENES, False)))
    assert step_settings(on, "FluidCubeShake").walls and not step_settings(off, "FluidCubeShake").walls
    assert not step_settings(on, "GranularPush").walls  # per scene
    tr = Trainer(on, "FluidPour", [ep], [ep], tmp_path / "c.pt")
    assert not tr.st.walls
    assert tr.config == Trainer(off, "FluidPour", [ep], [ep], tmp_path / "d.pt").config


# --- the rigid constraint -------------------------------------------------------------
def test_rigid_fit_recovers_a_known_motion_and_projects_to_an_exact_rigid_motion():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(27, 3))
    R, t = random_rotation(rng), rng.normal(size=3)
    dst = src @ R.T + t
    r, tt = rigid_fit(torch.as_tensor(src), torch.as_tensor(dst))
    np.testing.assert_allclose(r.numpy(), R, atol=1e-8)
    np.testing.assert_allclose(tt.numpy(), t, atol=1e-8)
    # a noisy prediction is replaced by a rigid one: pairwise distances are kept exactly
    pos = torch.as_tensor(src, dtype=torch.float64)
    disp = torch.as_tensor(dst - src + rng.normal(scale=0.05, size=src.shape))
    inst = torch.zeros(27, dtype=torch.long)
    moved = (pos + rigid_project(pos, disp, inst)).numpy()
    np.testing.assert_allclose(np.linalg.norm(moved[:, None] - moved[None], axis=-1),
                               np.linalg.norm(src[:, None] - src[None], axis=-1), atol=1e-10)  # fmt: skip
    r2, _ = rigid_fit(pos, torch.as_tensor(moved))
    np.testing.assert_allclose(r2.numpy() @ r2.numpy().T, np.eye(3), atol=1e-10)
    assert np.linalg.det(r2.numpy()) == pytest.approx(1.0)


def test_rigid_projection_has_finite_gradients_for_an_isotropic_cube():
    c = np.stack(np.meshgrid(*[np.linspace(0, 0.2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = torch.as_tensor(c, dtype=torch.float32)
    disp = torch.zeros_like(pos, requires_grad=True)  # identity motion: the SVD's worst case
    out = rigid_project(pos, disp + 0.01, torch.zeros(len(c), dtype=torch.long))
    (out**2).sum().backward()
    assert torch.isfinite(disp.grad).all()


# --- losses ---------------------------------------------------------------------------
def test_chamfer_and_spacing_against_naive_and_by_hand():
    a = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = torch.tensor([[0.0, 0.5, 0.0]])
    # a -> b: (0.25 + 1.25) / 2; b -> a: 0.25
    assert float(chamfer(a, b)) == pytest.approx(0.75 + 0.25)
    assert float(chamfer_naive(a, b)) == pytest.approx(1.0)
    assert chamfer_np(a.numpy(), b.numpy()) == pytest.approx(1.0)
    x = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # two points 0.05 apart, gap 0.08: 2 * 0.03^2; the far one adds nothing
    assert float(spacing_loss(x, 0.08)) == pytest.approx(2 * 0.03**2)
    rng = torch.Generator().manual_seed(0)
    p, q = torch.rand(13, 3, generator=rng), torch.rand(7, 3, generator=rng)
    assert float(chamfer(p, q)) == pytest.approx(float(chamfer_naive(p, q)), rel=1e-5)
    assert float(spacing_loss(p, 0.3)) == pytest.approx(float(spacing_loss_naive(p, 0.3)), rel=1e-5)
    assert chamfer_np(np.zeros((0, 3)), q.numpy()) != chamfer_np(np.zeros((0, 3)), q.numpy())  # NaN when empty


def test_centroid_gap_by_hand_moves_every_point_alike():
    a = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], requires_grad=True)
    b = torch.tensor([[1.0, 1.0, 0.0], [1.0, 3.0, 0.0], [1.0, 2.0, 3.0]])
    # means (1, 0, 0) and (1, 2, 1): 0 + 4 + 1
    gap = centroid_gap(a, b)
    assert gap.item() == pytest.approx(5.0)
    gap.backward()
    # d/da_i = 2 (mean a - mean b) / n, the same for every point
    np.testing.assert_allclose(a.grad.numpy(), [[0.0, -2.0, -1.0]] * 2)
    with pytest.raises(ValueError, match="empty"):
        centroid_gap(a[:0], b)


def test_frame_loss_centroid_term_per_object_and_its_weight_in_the_total():
    cube1 = cube_label(1)
    target = np.array([[0, 0, 0], [0, 2, 0], [5, 5, 5], [9, 9, 9]], np.float32)
    t_labels = np.array([FLUID, FLUID, CUBE0, CUBE0], np.uint8)
    ep = Episode("t", "Env1", "train", [(target, t_labels)] * 3, np.zeros((3, 1, 3), np.float32))
    pred = PointState(torch.tensor([[1.0, 1.0, 0.0], [7.0, 7.0, 9.0], [0.0, 0.0, 0.0]]),
                      np.array([FLUID, CUBE0, cube1], np.uint8), torch.zeros(3, 2, 3))  # fmt: skip
    st = dataclasses.replace(ST, centroid_weight=3.0)
    terms = frame_loss(pred, ep, 1, st)
    # fluid: (1, 1, 0) against (0, 1, 0) -> 1; cube 0: (7, 7, 9) against (7, 7, 7) -> 4; cube 1 has no target
    assert float(terms["centroid"]) == pytest.approx(5.0)
    want = chamfer(pred.pos[:1], torch.as_tensor(target[:2])) + chamfer(pred.pos[1:2], torch.as_tensor(target[2:]))
    assert float(terms["chamfer"]) == pytest.approx(float(want))
    # the total weighs it in; at 0 it is the paper's loss
    ep2, model = toy_episode(), net()
    with torch.no_grad():
        on = windows_loss(model, [ep2], [(0, 0)], dataclasses.replace(ST, centroid_weight=3.0))
        off = windows_loss(model, [ep2], [(0, 0)], ST)
    assert float(off["total"]) == pytest.approx(float(off["chamfer"] + ST.spacing_weight * off["spacing"]))
    assert float(on["total"] - off["total"]) == pytest.approx(3.0 * float(on["centroid"]), rel=1e-5)
    assert float(on["centroid"]) > 0


def test_spacing_reduction_mean_divides_each_objects_term_by_its_count_and_sum_keeps_the_config(params, tmp_path):
    # fluid: two points 0.02 apart (each gap 0.06 under d_min 0.08); cube 0: three, one pair 0.05 apart
    pos = torch.tensor([[0, 0, 0], [0.02, 0, 0], [5, 5, 5], [5.05, 5, 5], [6, 6, 6]], dtype=torch.float32)
    labels = np.array([FLUID, FLUID, CUBE0, CUBE0, CUBE0], np.uint8)
    ep = Episode("t", "Env1", "train", [(pos.numpy(), labels)] * 2, np.zeros((2, 1, 3), np.float32))
    pred = PointState(pos, labels, torch.zeros(5, 2, 3))
    fluid, cube = 2 * 0.06**2, 2 * 0.03**2  # the paper's sums, by hand
    summed = frame_loss(pred, ep, 1, ST)["spacing"]
    meaned = frame_loss(pred, ep, 1, dataclasses.replace(ST, spacing_mean=True))["spacing"]
    assert float(summed) == pytest.approx(fluid + cube, rel=1e-5)
    assert float(meaned) == pytest.approx(fluid / 2 + cube / 3, rel=1e-5)
    # from the params: sum (the paper's) leaves the training config as before the key
    epochs = {s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")}
    small = small_params(params, epochs=epochs)
    p, q = (dataclasses.replace(small, dynamics=dataclasses.replace(small.dynamics, spacing_reduction={
        s: {**v, "tiny": form if s == "GranularPush" else "sum"} for s, v in small.dynamics.spacing_reduction.items()}))
        for form in ("sum", "mean"))  # fmt: skip
    plain, mean = Trainer(p, "GranularPush", [ep], [ep], tmp_path / "a.pt"), \
        Trainer(q, "GranularPush", [ep], [ep], tmp_path / "b.pt")  # fmt: skip
    assert "spacing_reduction" not in plain.config["dynamics"] and not plain.st.spacing_mean
    assert mean.config["dynamics"]["spacing_reduction"] == "mean" and mean.st.spacing_mean
    assert not Trainer(q, "FluidPour", [ep], [ep], tmp_path / "c.pt").st.spacing_mean  # per scene
    # without the loss (the ablation) there is nothing to reduce: its config is the sum's
    ablation = Trainer(q, "GranularPush", [ep], [ep], tmp_path / "d.pt", spacing_weight=0.0)
    assert "spacing_reduction" not in ablation.config["dynamics"]


def test_losses_and_gradients_are_finite():
    ep, model = toy_episode(), net()
    loss = windows_loss(model, [ep], [(0, 0), (0, 3)], ST)
    loss["total"].backward()
    assert all(torch.isfinite(v) for v in loss.values())
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_thin_shape_points_keeps_the_point_nearest_each_cells_centre_per_shape():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 1, (400, 3))
    index = rng.integers(0, 2, 400)
    rows = thin_shape_points(pos, index, 0.25)
    # naive: per (shape, cell) the point nearest the centre
    best: dict[tuple, tuple[float, int]] = {}
    for i, (x, k) in enumerate(zip(pos, index, strict=True)):
        cell = tuple(np.floor(x / 0.25).astype(int))
        d = float(np.linalg.norm(x - (np.array(cell) + 0.5) * 0.25))
        if (k, *cell) not in best or d < best[(k, *cell)][0]:
            best[(k, *cell)] = (d, i)
    assert rows.tolist() == sorted(i for _, i in best.values())
    assert len(rows) <= 2 * 4**3
    np.testing.assert_array_equal(thin_shape_points(pos, index, 0.0), np.arange(400))


def test_graph_shapes_are_thinned_rows_of_every_frame():
    ep = toy_episode()
    ep.shape_index = np.zeros(ep.shapes.shape[1], np.int64)
    thin = ep.graph_shapes(0.5)
    assert 0 < thin.shape[1] < ep.shapes.shape[1]
    rows = thin_shape_points(ep.shapes[0], ep.shape_index, 0.5)
    np.testing.assert_array_equal(thin, ep.shapes[:, rows])
    spos, shist, snext = ep.shape_state(3, 2, 0.5)
    np.testing.assert_array_equal(spos, ep.shapes[3, rows])
    np.testing.assert_allclose(snext, ep.shapes[4, rows] - ep.shapes[3, rows])
    assert ep.graph_shapes(0.0) is ep.shapes


def test_rotate_episode_round_trips_keeps_the_thinned_rows_and_the_graph():
    ep = toy_episode()
    ep.shape_index = np.zeros(ep.shapes.shape[1], np.int64)
    turned = rotate_episode(ep, rotation_z(0.7), 0.5)
    back = rotate_episode(turned, rotation_z(-0.7), 0.5)
    for (a, la), (b, lb) in zip(ep.frames, back.frames, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-6)
        np.testing.assert_array_equal(la, lb)
    np.testing.assert_allclose(back.shapes, ep.shapes, atol=1e-6)
    np.testing.assert_allclose(back.graph_shapes(0.5), ep.graph_shapes(0.5), atol=1e-6)
    # the turned episode keeps the unturned thinning's rows, turned
    np.testing.assert_allclose(turned.graph_shapes(0.5), ep.graph_shapes(0.5) @ rotation_z(0.7).T, atol=1e-6)
    # a quarter turn swaps x and y exactly; z (gravity) is untouched
    q = rotate_episode(ep, rotation_z(math.pi / 2), 0.0)
    np.testing.assert_allclose(q.frames[2][0], ep.frames[2][0][:, [1, 0, 2]] * [-1, 1, 1], atol=1e-6)
    # distances are kept, so the radius graph is the same
    g0, g1 = graph_of(ep, 3), graph_of(q, 3)

    def edges(g):
        return set(zip(g.receivers.tolist(), g.senders.tolist(), strict=True))

    assert edges(g0) == edges(g1)


def test_rotation_augment_draws_turns_per_window_from_seed_and_epoch(params, tmp_path):
    ep = toy_episode(frames=6)
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    a = Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "a.pt")
    b = Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "b.pt")
    np.testing.assert_array_equal(a.epoch_angles(3), b.epoch_angles(3))
    assert not np.allclose(a.epoch_angles(0), a.epoch_angles(1))
    assert len(np.unique(a.epoch_angles(0))) == len(a.windows)
    # the untrained model is "nothing moves", whose Chamfer no turn changes; its gradient
    # does turn with the windows, so the first step leaves other weights than unturned
    off = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")},
                       rotation_augment=False)  # fmt: skip
    c = Trainer(off, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt")
    assert a.train_step()["chamfer"] == pytest.approx(c.train_step()["chamfer"], rel=1e-5)
    differ = [not torch.equal(x, y) for x, y in zip(a.model.parameters(), c.model.parameters(), strict=True)]
    assert any(differ)


def test_displacement_history_is_newest_first_and_zero_before_the_start():
    track = np.arange(5, dtype=np.float32)[:, None, None] * np.ones((1, 2, 3), np.float32) ** 2
    h = displacement_history(track.cumsum(0), 2, 3)
    np.testing.assert_allclose(h[0, :, 0], [2.0, 1.0, 0.0])


# --- training -------------------------------------------------------------------------
def small_params(params, rotation_augment: bool | None = None, base_motion: str = "none", **size):
    d = params.dynamics
    # the toy box carries its points exactly: with the base motion an untrained model would be perfect
    d = dataclasses.replace(d, base_motion={s: {**d.base_motion[s], "tiny": base_motion} for s in d.base_motion})
    if rotation_augment is not None:
        d = dataclasses.replace(d, rotation_augment={s: rotation_augment for s in d.rotation_augment})
    sizes = dict(d.sizes)
    sizes["tiny"] = dataclasses.replace(sizes["tiny"], **size)
    radius = {s: {**d.radius[s], "tiny": 0.35} for s in d.radius}
    d_min = {s: {**d.spacing_d_min[s], "tiny": 0.01} for s in d.spacing_d_min}  # the toy's random points crowd
    return dataclasses.replace(params, dynamics=dataclasses.replace(d, sizes=sizes, hidden=32, history=2,
                                                                     radius=radius, spacing_d_min=d_min))  # fmt: skip


def test_tiny_overfit_halves_the_loss(params, tmp_path):
    ep = toy_episode(frames=6, resample=False)
    # 150 epochs, not fewer: at 60 the ratio sat near 0.5 and the outcome hung on the thread count.
    # Without the turns: the toy box slides along x only, and validation is not turned.
    scenes = ("FluidPour", "FluidCubeShake", "GranularPush")
    p = small_params(params, epochs={s: 150 for s in scenes}, learning_rate={s: 3e-3 for s in scenes},
                     batch_size=4, val_every=1000, checkpoint_every=1000, rotation_augment=False)  # fmt: skip
    tr = Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "d.pt")
    before = tr.validate()
    tr.run()
    assert tr.validate() < 0.5 * before


def resumed_equals_uninterrupted(p, ep, val, tmp_path) -> Trainer:
    """Train to the end, and again stopped after 2 steps and resumed: the same weights,
    bit for bit. Returns the uninterrupted trainer."""
    full = Trainer(p, "FluidCubeShake", [ep], [val], tmp_path / "a.pt")
    full.run()
    first = Trainer(p, "FluidCubeShake", [ep], [val], tmp_path / "b.pt")
    first.total_steps = 2
    first.run()
    second = Trainer(p, "FluidCubeShake", [ep], [val], tmp_path / "b.pt")
    assert second.resume() and second.step == 2
    second.run()
    for (name, a), b in zip(full.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, msg=name, atol=0, rtol=0)
    return full


def test_resume_equals_uninterrupted(params, tmp_path):
    ep, val = toy_episode(frames=6), toy_episode(frames=6, seed=1)
    p = small_params(params, epochs={s: 2 for s in ("FluidPour", "FluidCubeShake", "GranularPush")},
                     batch_size=2, val_every=2, checkpoint_every=2)  # fmt: skip
    resumed_equals_uninterrupted(p, ep, val, tmp_path)


def test_the_learning_rate_is_the_scenes_and_one_number_in_the_training_config(params, tmp_path):
    ep = toy_episode(frames=4)
    rates = {"FluidPour": 2e-4, "FluidCubeShake": 7e-4, "GranularPush": 5e-4}
    p = small_params(params, epochs={s: 1 for s in rates}, learning_rate=rates)
    for scene, lr in rates.items():
        tr = Trainer(p, scene, [ep], [ep], tmp_path / f"{scene}.pt")
        assert tr.optimizer.param_groups[0]["lr"] == lr
        assert tr.config["size"]["learning_rate"] == lr  # a number, as in checkpoints made before the table


def test_changed_config_refuses_to_resume(params, tmp_path):
    ep = toy_episode(frames=4)
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt").run()
    q = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, spacing_weight=0.0))
    with pytest.raises(TrainingError, match="spacing_weight"):
        Trainer(q, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt").resume()


def test_a_checkpoint_trained_on_other_data_refuses_to_resume(params, tmp_path):
    # the params can be unchanged while an input store is not (GranularPush's new threshold)
    ep = toy_episode(frames=4)
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")})
    Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt", data={"points": "a", "sim": "s"}).run()
    with pytest.raises(TrainingError, match=r"trained on other data \(the points store changed\)"):
        Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt", data={"points": "b", "sim": "s"}).resume()
    assert Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "c.pt", data={"points": "a", "sim": "s"}).resume()


def test_nan_guard_names_the_step_and_keeps_the_checkpoint(params, tmp_path):
    ep = toy_episode(frames=6)
    p = small_params(params, epochs={s: 3 for s in ("FluidPour", "FluidCubeShake", "GranularPush")},
                     batch_size=2, checkpoint_every=1)  # fmt: skip
    tr = Trainer(p, "FluidCubeShake", [ep], [ep], tmp_path / "n.pt")
    tr.train_step()
    tr.step = 1
    from intphys.perception.train import save_checkpoint

    save_checkpoint(tr.checkpoint, tr.state())
    with torch.no_grad():
        tr.model.predictor[-1].bias.fill_(math.nan)
    with pytest.raises(TrainingError, match="step 2"):
        tr.run()
    assert torch.load(tr.checkpoint, weights_only=False)["step"] == 1


# --- rollouts -------------------------------------------------------------------------
def test_rollouts_and_trivial_predictors():
    ep, model = toy_episode(frames=6), net()
    for frames in (rollout(model, ep, ST), rollout_static(ep), rollout_follow_shape(ep)):
        assert len(frames) == ep.length and all(len(p) == len(ep.frames[0][0]) for p, _ in frames)
    follow = rollout_follow_shape(ep)
    # the toy's points ride the box: following the nearest shape point is exact in x
    np.testing.assert_allclose(follow[-1][0].mean(0)[0] - follow[0][0].mean(0)[0],
                               ep.shapes[-1, 0, 0] - ep.shapes[0, 0, 0], atol=1e-5)  # fmt: skip
    assert chamfer_per_object(follow[-1], ep.frames[-1]) < chamfer_per_object(rollout_static(ep)[-1], ep.frames[-1])


def test_tracked_particles_keep_rows_and_counts():
    ep = toy_episode(frames=4)
    track = np.stack([f[0] for f in ep.frames])
    ep.truth, ep.truth_labels = track, ep.frames[0][1]
    tr = tracked_particles(ep, min_points=4)
    assert tr.track is not None and tr.track.shape[0] == 4
    assert (tr.frames[2][1] == tr.frames[0][1]).all()
    np.testing.assert_allclose(tr.point_history(2, 2)[:, 0], tr.track[2] - tr.track[1])


def test_top_eigenvector_gradient_matches_finite_differences():
    from intphys.dynamics.model import _TopEigenvector

    a = torch.randn(4, 4, dtype=torch.float64)
    n = (a + a.T).requires_grad_(True)

    def f(m):
        v = _TopEigenvector.apply(0.5 * (m + m.T))
        return (v * torch.sign(v[0])) @ torch.arange(1.0, 5.0, dtype=torch.float64)

    assert torch.autograd.gradcheck(f, (n,))


def test_linear_relu_takes_the_plain_product_where_the_cpu_has_no_bfloat16_units(monkeypatch):
    calls = []
    monkeypatch.setattr(model_module, "_cpu_bfloat16", lambda: False)
    monkeypatch.setattr(model_module, "_FUSED_LINEAR", lambda *a: calls.append(a))
    torch.manual_seed(0)
    x, w, b = torch.randn(300, 40), torch.randn(24, 40) / 6, torch.randn(24)
    low = linear_relu(x.bfloat16(), w.bfloat16(), b.bfloat16())
    assert not calls and low.dtype == torch.bfloat16
    torch.testing.assert_close(low.float(), linear_relu_naive(x, w, b), atol=0.05, rtol=0.02)


def test_training_noise_is_a_random_walk_whose_history_stays_the_tracks_differences():
    from intphys.dynamics.train import PointState, noisy_state

    gen = torch.Generator().manual_seed(3)
    n, h = 20000, 3
    track = torch.randn(h + 1, n, 3)  # oldest first
    hist = torch.stack([track[h - k] - track[h - k - 1] for k in range(h)], 1)  # [:, 0] the newest step
    s = noisy_state(PointState(track[h].clone(), np.zeros(n, np.uint8), hist.clone()), 0.01, gen)
    d_pos = s.pos - track[h]
    d_hist = s.history - hist
    torch.testing.assert_close(d_pos, d_hist.sum(1))  # the noisy history is the noisy track's differences
    assert abs(float(d_pos.std()) - 0.01) < 2e-4  # std at the last step
    assert abs(float(d_hist.std()) - 0.01 / np.sqrt(h)) < 2e-4


def test_the_training_noise_reaches_only_the_particles_training_config():
    from intphys.config import load_params
    from intphys.dynamics.train import training_config

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    assert "particle_noise" not in training_config(p, "FluidPour")["dynamics"]  # ours' checkpoints stay valid
    q = particle_params(p, "tracked")
    assert training_config(q, "FluidPour")["dynamics"]["particle_noise"] == p.dynamics.particle_noise[p.scale]


def test_the_upper_bound_with_training_noise_resumes_to_the_same_weights(params, tmp_path):
    """The noise is drawn from the trainer's generator, whose state the checkpoint keeps."""

    ep, val = tracked_toy(0, cube=True), tracked_toy(1, cube=True)
    p = small_params(params, epochs={s: 2 for s in ("FluidPour", "FluidCubeShake", "GranularPush")},
                     batch_size=2, val_every=2, checkpoint_every=2)  # fmt: skip
    p = particle_params(p, "tracked")
    assert p.dynamics.particle_noise["tiny"] > 0
    full = resumed_equals_uninterrupted(p, ep, val, tmp_path)
    quiet = dataclasses.replace(p, dynamics=dataclasses.replace(
        p.dynamics, particle_noise={**p.dynamics.particle_noise, "tiny": 0.0}))  # fmt: skip
    calm = Trainer(quiet, "FluidCubeShake", [ep], [val], tmp_path / "c.pt")
    calm.run()
    assert any(not torch.equal(a, b) for a, b in zip(full.model.parameters(), calm.model.parameters(), strict=True))


def tracked_toy(seed: int = 0, frames: int = 6, cube: bool = False) -> Episode:
    """``toy_episode``'s fluid block (and cube) riding along with its box, as tracked particles."""
    ep = toy_episode(frames=frames, seed=seed, cube=cube, resample=False)
    ep.truth, ep.truth_labels = np.stack([f[0] for f in ep.frames]), ep.frames[0][1]
    return tracked_particles(ep, min_points=4)


def particle_params(p, history: str, noise: float | None = None):
    d = p.dynamics
    return dataclasses.replace(p, dynamics=dataclasses.replace(
        d, supervision="particles", particle_history={**d.particle_history, p.scale: history},
        particle_noise=d.particle_noise if noise is None else {**d.particle_noise, p.scale: noise}))  # fmt: skip


def test_particle_history_decides_what_the_upper_bound_feeds_back_and_reaches_only_its_config():
    from intphys.config import load_params
    from intphys.dynamics.train import training_config

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    assert not step_settings(p, "FluidPour").tracked_history  # ours: the extracted points have no history
    assert not {"particle_history", "particle_noise"} & set(training_config(p, "FluidPour")["dynamics"])
    tracked, none = particle_params(p, "tracked"), particle_params(p, "none")
    assert step_settings(tracked, "FluidPour").tracked_history and not step_settings(none, "FluidPour").tracked_history
    assert training_config(tracked, "FluidPour")["dynamics"]["particle_history"] == "tracked"
    assert "particle_noise" in training_config(tracked, "FluidPour")["dynamics"]
    cfg = training_config(none, "FluidPour")["dynamics"]
    assert cfg["particle_history"] == "none" and "particle_noise" not in cfg  # no history: nothing to perturb


def test_an_upper_bound_without_history_steps_its_tracked_points_as_ours_steps_the_same_points():
    ep = tracked_toy(frames=6)
    model = net(4)
    with torch.no_grad():  # a network that moves points, and by their history
        model.predictor[-1].weight.normal_(0, 0.5)
    plain = dataclasses.replace(ep, track=None)  # the same points, as extracted ones (no history)
    none = dataclasses.replace(ST, supervision="particles")
    tracked = dataclasses.replace(none, tracked_history=True)
    a, b, c = rollout(model, ep, none, 2), rollout(model, plain, ST, 2), rollout(model, ep, tracked, 2)
    for (x, _), (y, _) in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[-1][0], c[-1][0], atol=1e-4)  # with its history the same network steps otherwise


def test_an_upper_bound_without_history_trains_without_the_noise(params, tmp_path):
    ep, val = tracked_toy(0), tracked_toy(1)
    p = small_params(params, epochs={s: 1 for s in ("FluidPour", "FluidCubeShake", "GranularPush")}, batch_size=2)
    runs = []
    for name, noise in (("a", 0.0), ("b", 0.01)):
        t = Trainer(particle_params(p, "none", noise), "FluidCubeShake", [ep], [val], tmp_path / f"{name}.pt")
        t.run()
        runs.append(list(t.model.parameters()))
    assert all(torch.equal(x, y) for x, y in zip(*runs, strict=True))
