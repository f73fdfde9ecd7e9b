"""The point-based dynamics predictor (the paper's Algorithm 1, after DPI-Net).

Encoders Q_e, Q_v (3 layers, ReLU), L propagation steps P_e, P_v (1 layer, ReLU), a
state predictor f_s, and a rigid constraint that turns each cube's predicted motion into
one exact rotation and translation. Only relative positions (sender to receiver) and
displacements enter, so the model is translation invariant; messages are summed per
receiver, so it is permutation equivariant.

Each layer that sees both ends of an edge is split into a receiver part, a sender part
and an edge part: the node parts are computed once per node and gathered, which removes
most of the per-edge work (an edge costs one gather-add instead of a matrix product of
its concatenated inputs). The per-edge tensors are then updated in place (``add_``,
``addmm_``, ``relu_``): on the CPU each fresh (E, 150) tensor costs a pass of page faults,
as much as the product itself. ``forward_naive`` is Algorithm 1 written out with the
concatenations, the reference the tests hold ``forward`` to.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import torch
from torch import nn

from intphys.dynamics.graph import CLASSES, EDGE_TYPES, FLUID_CLASS, RIGID_CLASS, SHAPE_CLASS, Graph, radius_edges
from intphys.perception.model import relu_
from intphys.runtime import native_bfloat16


class Normaliser(nn.Module):
    """Displacements per frame and edge offsets to the network's unit, and back: a
    displacement is divided by ``displacement_scale`` (the RMS frame displacement of the
    moving shape points in the training data), an offset by the neighbour radius."""

    def __init__(self, displacement_scale: float, radius: float) -> None:
        super().__init__()
        self.register_buffer("displacement_scale", torch.tensor(float(displacement_scale)))
        self.register_buffer("radius", torch.tensor(float(radius)))

    def displacement(self, d: torch.Tensor) -> torch.Tensor:
        return d / self.displacement_scale

    def displacement_inverse(self, u: torch.Tensor) -> torch.Tensor:
        return u * self.displacement_scale

    def offset(self, d: torch.Tensor) -> torch.Tensor:
        return d / self.radius

    def offset_inverse(self, u: torch.Tensor) -> torch.Tensor:
        return u * self.radius


def mlp(sizes: list[int], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))  # on a Linear's fresh output: autograd keeps what it needs
    return nn.Sequential(*layers)


class SplitLinear(nn.Module):
    """Linear([a_r, a_s, e]) for an edge (r, s) as A a_r + B a_s + C e, with the node
    products computed once per node."""

    def __init__(self, node_in: int, edge_in: int, out: int) -> None:
        super().__init__()
        self.receiver = nn.Linear(node_in, out)
        self.sender = nn.Linear(node_in, out, bias=False)
        self.edge = nn.Linear(edge_in, out, bias=False) if edge_in else None

    def forward(self, nodes: torch.Tensor, rec: torch.Tensor, snd: torch.Tensor,
                edges: torch.Tensor | None) -> torch.Tensor:  # fmt: skip
        edge = self.edge.weight if self.edge is not None else None
        return split_linear(nodes, rec, snd, self.receiver.weight, self.receiver.bias, self.sender.weight, edge, edges)

    def full(self, concatenated: torch.Tensor) -> torch.Tensor:
        """The same layer on [a_r, a_s, e] concatenated per edge (the reference)."""
        parts = [self.receiver.weight, self.sender.weight] + ([self.edge.weight] if self.edge is not None else [])
        return nn.functional.linear(concatenated, torch.cat(parts, 1), self.receiver.bias)


def split_linear(nodes: torch.Tensor, rec: torch.Tensor, snd: torch.Tensor, w_rec: torch.Tensor,
                 b_rec: torch.Tensor, w_snd: torch.Tensor, w_edge: torch.Tensor | None = None,
                 edges: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """``SplitLinear`` on given weights: (E, out) pre-activations of the edges (rec, snd)."""
    r, s = nn.functional.linear(nodes, w_rec, b_rec), nn.functional.linear(nodes, w_snd)
    if torch.is_grad_enabled():
        # index_select: its backward (index_add_) is deterministic on the CPU, plain indexing's is not
        out = r.index_select(0, rec).add_(s.index_select(0, snd))
    else:  # rollouts: both gathers and their sum in one pass, the same values (tests)
        out = nn.functional.embedding_bag(torch.stack([rec, snd + len(nodes)], 1), torch.cat([r, s]), mode="sum")
    if w_edge is not None and edges is not None:
        out = out.addmm_(edges, w_edge.T)
    return out


def stack_ends(w_rec: torch.Tensor, b_rec: torch.Tensor, w_snd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A split layer's node weights as ``gather_ends`` takes them: [A; B] and [b; 0]."""
    return torch.cat([w_rec, w_snd]), torch.cat([b_rec, torch.zeros_like(b_rec)])


def end_bags(rec: torch.Tensor, snd: torch.Tensor, turns: int = 1) -> torch.Tensor:
    """(E * turns, 2): the rows of edge e's receiver and sender parts in turn k among
    ``gather_ends``' node parts, where node i's receiver part in turn k is row
    (i * turns + k) * 2 and its sender part the next."""
    slot = torch.arange(turns, device=rec.device)
    bags = torch.stack([(rec[:, None] * turns + slot) * 2, (snd[:, None] * turns + slot) * 2 + 1], 2)
    return bags.view(-1, 2)


def gather_ends(nodes: torch.Tensor, bags: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``split_linear``'s node parts without autograd, for ``stack_ends``' weights: one
    product gives each node's (receiver, sender) parts (of each turn, for (N, turns, C)
    nodes), one pass gathers and sums them per edge (``end_bags``)."""
    parts = nn.functional.linear(nodes, weight, bias).view(-1, weight.shape[0] // 2)
    return nn.functional.embedding_bag(bags, parts, mode="sum")


PAD_MULTIPLE = 8
"""The hidden width the float32 products run at (rollouts; training where it is exact) is
rounded up to this: 8 float32 lanes of an AVX2 register. At the paper's 150 every (E,
150) x (150, 150) product ends its rows in a partial vector: a bare product ran at 80-90
GFLOP/s against 115-117 at 152 on an AVX2 CPU, and the whole step 1.2-1.4x faster
(benchmarks/bench_dynamics.py --pad-compare)."""


def padded_width(width: int) -> int:
    return -(-width // PAD_MULTIPLE) * PAD_MULTIPLE


def pad_linear(weight: torch.Tensor, bias: torch.Tensor | None, out: int,
               segments: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
    """A linear layer's (weight, bias) for padded tensors: input segment k of width w_k
    (of the concatenation the layer reads) sits in the first w_k of p_k columns, the rows
    grow to ``out``; every added entry is zero, so a padded channel is exactly zero after
    the layer and its ReLU, and the unpadded channels are the layer's own."""
    if all(w == p for w, p in segments) and out == weight.shape[0]:
        return weight, bias
    parts = torch.split(weight, [w for w, _ in segments], 1)
    weight = torch.cat([nn.functional.pad(q, (0, p - w)) for q, (w, p) in zip(parts, segments, strict=True)], 1)
    weight = nn.functional.pad(weight, (0, 0, 0, out - weight.shape[0]))
    return weight, None if bias is None else nn.functional.pad(bias, (0, out - len(bias)))


def linear_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """relu(x W^T + b) without autograd; in bfloat16 on the CPU by oneDNN's product with
    the ReLU fused into it (1.6x faster than the product and a separate pass over the
    result here), where this torch build has it."""
    if x.dtype == torch.bfloat16 and x.device.type == "cpu" and _FUSED_LINEAR is not None and _cpu_bfloat16():
        return _FUSED_LINEAR(x, weight, bias, "relu", [None], "")
    return relu_(torch.addmm(bias, x, weight.T))


@functools.cache
def _cpu_bfloat16() -> bool:
    """Whether this CPU has bfloat16 units, which oneDNN's fused bfloat16 linear needs: on
    an AVX2-only CPU it cannot build the primitive at all, and raises."""
    return native_bfloat16("cpu")


def linear_relu_naive(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return torch.relu(nn.functional.linear(x, weight, bias))


_FUSED_LINEAR = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
"""oneDNN's linear with a fused pointwise op: internal to torch (its compiler's CPU
backend emits it), so looked up, never required."""


def aggregate(messages: torch.Tensor, receivers: torch.Tensor, nodes: int) -> torch.Tensor:
    """Sum of the messages (E, C) per receiving node -> (nodes, C)."""
    out = messages.new_zeros(nodes, messages.shape[1])
    return out.index_add_(0, receivers, messages)


def receiver_segments(receivers: torch.Tensor, nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The edges' stable order by receiver, and each node's first edge in that order:
    sums per receiver then run as segment sums (``aggregate_sorted``), 2.5-5x faster than
    ``index_add_`` here, and each receiver's messages keep their order. On the CPU,
    graphs under 32,768 nodes sort 16-bit keys, which numpy's stable sort radix-sorts
    (0.14 ms against 1.0 ms for int64 keys at 18,000 edges)."""
    if receivers.device.type == "cpu" and nodes <= 1 << 15:
        order = torch.from_numpy(np.argsort(receivers.numpy().astype(np.int16), kind="stable"))
    else:
        order = torch.argsort(receivers, stable=True)
    counts = torch.bincount(receivers, minlength=nodes)
    return order, counts.cumsum(0) - counts


def aggregate_sorted(messages: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """``aggregate`` of messages sorted by receiver, node i's from row ``offsets[i]``."""
    rows = torch.arange(len(messages), device=messages.device)
    return nn.functional.embedding_bag(rows, messages, offsets, mode="sum")


def aggregate_naive(messages: torch.Tensor, receivers: torch.Tensor, nodes: int) -> torch.Tensor:
    rows = [messages[receivers == i].sum(0) if (receivers == i).any() else messages.new_zeros(messages.shape[1])
            for i in range(nodes)]  # fmt: skip
    return torch.stack(rows)


class DynamicsNet(nn.Module):
    """Predicts the next positions of a graph's object nodes."""

    def __init__(self, history: int, hidden: int, steps: int, displacement_scale: float, radius: float) -> None:
        super().__init__()
        self.history, self.hidden, self.steps = history, hidden, steps
        self.norm = Normaliser(displacement_scale, radius)
        node_in = 3 * history + 3 + CLASSES
        edge_in = 4 + EDGE_TYPES + 1
        # Q_e(v_i, v_j, a_ij): 3 layers, the first split per end
        self.edge_in = SplitLinear(node_in, edge_in, hidden)
        self.edge_rest = mlp([hidden, hidden, hidden], last_relu=True)
        # Q_v(v_i, sum_k g_ik): 3 layers
        self.node_in = nn.Linear(node_in + hidden, hidden)
        self.node_rest = mlp([hidden, hidden, hidden], last_relu=True)
        # P_e(g^{l-1}, h_i, h_j) and P_v(h^{l-1}, sum_k g^l_ik): 1 layer each, shared over l
        self.prop_edge = SplitLinear(hidden, 0, hidden)
        self.prop_edge_self = nn.Linear(hidden, hidden, bias=False)
        self.prop_node = nn.Linear(2 * hidden, hidden)
        # f_s; its last layer starts at zero, so an untrained model is "nothing moves"
        # rather than a random flow that the first rollouts would have to unlearn
        self.predictor = mlp([hidden, hidden, hidden, 3], last_relu=False)
        nn.init.zeros_(self.predictor[-1].weight)
        nn.init.zeros_(self.predictor[-1].bias)

    def node_features(self, g: Graph) -> torch.Tensor:
        hist = self.norm.displacement(g.history).reshape(g.nodes, -1)
        nxt = self.norm.displacement(g.next_disp)
        onehot = nn.functional.one_hot(g.cls, CLASSES).to(g.pos.dtype)
        return torch.cat([hist, nxt, onehot], 1)

    def edge_features(self, g: Graph) -> torch.Tensor:
        rel = self.norm.offset(g.pos.index_select(0, g.receivers) - g.pos.index_select(0, g.senders))
        dist = rel.norm(dim=1, keepdim=True)
        etype = nn.functional.one_hot(g.cls[g.receivers] * CLASSES + g.cls[g.senders], EDGE_TYPES).to(rel.dtype)
        ri, si = g.instance[g.receivers], g.instance[g.senders]
        same = ((ri >= 0) & (ri == si)).to(rel.dtype)[:, None]
        return torch.cat([rel, dist, etype, same], 1)

    def forward(self, g: Graph, turns: int = 1, edge_dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(N, 3) predicted displacement of every node to t+1; shapes get their known
        one, rigid bodies an exact rigid motion. With ``turns`` k > 1 the network's
        displacements are averaged over the graph turned by 360/k degree steps about the
        vertical axis (each turned back), which makes the step exactly equivariant to
        those turns and cancels any fixed horizontal drift; the rigid fit comes after.
        ``edge_dtype`` bfloat16 runs the per-edge work in bfloat16 (``turned_displacement``;
        rollouts only, no autograd)."""
        if edge_dtype == torch.float32:  # as trained, and as the committed rollouts ran
            return self._predict(g, self.raw_displacement(g)) if turns == 1 else self.forward_turns_loop(g, turns)
        return self._predict(g, self.turned_displacement(g, turns, edge_dtype))

    def forward_turns_loop(self, g: Graph, turns: int) -> torch.Tensor:
        """``forward(g, turns)`` as it reads: the network run on each turned graph in
        turn, each answer turned back, the mean. The reference for the tests."""
        disp = torch.zeros_like(g.pos)
        for k in range(turns):
            r = _turn(2 * math.pi * k / turns, g.pos)
            turned = dataclasses.replace(g, pos=g.pos @ r.T, history=g.history @ r.T, next_disp=g.next_disp @ r.T)
            disp += self.raw_displacement(turned) @ r  # turned back: r^T d, row-wise
        return self._predict(g, disp / turns)

    def _kept(self, name: str, build) -> dict:
        """``build()``, kept under ``name`` until a parameter changes (its version counter
        moves on every in-place update: an optimiser step, ``load_state_dict``): a rollout
        steps 60 times with the same weights."""
        key = tuple((q.data_ptr(), q._version) for q in self.parameters())
        cached = self.__dict__.setdefault("_kept_weights", {}).get(name)  # not a buffer: never saved, never moved
        if cached is None or cached[0] != key:
            cached = self.__dict__["_kept_weights"][name] = (key, build())
        return cached[1]

    def cast_weights(self, dtype: torch.dtype) -> dict:
        """The weights ``turned_displacement`` multiplies by, cast to ``dtype`` once per
        parameter change (``_kept``)."""
        return self._kept(f"cast {dtype}", functools.partial(self._cast_weights, dtype))

    def _cast_weights(self, dtype: torch.dtype) -> dict:
        def low(layer: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
            return layer.weight.detach().to(dtype), layer.bias.detach().to(dtype)

        def split(layer: SplitLinear) -> tuple[torch.Tensor, torch.Tensor]:  # both node parts as one product
            rec, snd = layer.receiver, layer.sender
            w, b = stack_ends(rec.weight.detach(), rec.bias.detach(), snd.weight.detach())
            return w.to(dtype), b.to(dtype)

        weights = {
            "edge_in": split(self.edge_in), "edge_in_edge_t": self.edge_in.edge.weight.detach().T.to(dtype),
            "edge_rest": [low(m) for m in self.edge_rest[::2]],  # its Linear layers, each followed by a ReLU
            "node": [low(self.node_in)] + [low(m) for m in self.node_rest[::2]],
            "prop_edge": split(self.prop_edge), "prop_edge_self_t": self.prop_edge_self.weight.detach().T.to(dtype),
            "prop_node": [low(self.prop_node)],
        }  # fmt: skip
        return weights

    def turned_displacement(self, g: Graph, turns: int, edge_dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(N, 3) the mean over ``turns`` turns of ``raw_displacement`` of the turned
        graph, each turned back, in one pass (rollouts; no autograd); zero for the shape
        nodes, whose known step ``_predict`` puts in place. The turns share the
        edges, so turn k's features sit in slot k of (rows, turns, C) tensors: every
        gather runs once over rows ``turns`` times wider, every product once on
        (rows * turns, C), and the sums per receiver are segment sums over the edges
        sorted by receiver (``embedding_bag``, 4x faster than ``index_add_`` here). With
        ``edge_dtype`` bfloat16 the encoders' and propagators' products and the per-edge
        tensors are bfloat16 (the products and the segment sums accumulate in float32; on
        CPUs with AMX the products run 6-10x faster); the node states h, their residual
        sums and the state predictor stay float32 (with the predictor in bfloat16 too,
        the step moved twice as far from the float32 one)."""
        rots = torch.stack([_turn(2 * math.pi * k / turns, g.pos) for k in range(turns)])  # (T, 3, 3)
        n, e_count, hid, dt, f32 = g.nodes, len(g.receivers), self.hidden, edge_dtype, g.pos.dtype
        order, offsets = receiver_segments(g.receivers, n)
        rec, snd = g.receivers[order], g.senders[order]
        # the node and edge features of each turned graph, as node_features / edge_features
        hist = self.norm.displacement(torch.einsum("nhc,kdc->nkhd", g.history, rots)).reshape(n, turns, -1)
        nxt = self.norm.displacement(torch.einsum("nc,kdc->nkd", g.next_disp, rots))
        onehot = nn.functional.one_hot(g.cls, CLASSES).to(f32)[:, None].expand(n, turns, CLASSES)
        v = torch.cat([hist, nxt, onehot], 2)
        rel = self.norm.offset(g.pos.index_select(0, rec) - g.pos.index_select(0, snd))
        dist = rel.norm(dim=1, keepdim=True)
        etype = nn.functional.one_hot(g.cls[rec] * CLASSES + g.cls[snd], EDGE_TYPES).to(f32)
        ri, si = g.instance[rec], g.instance[snd]
        same = ((ri >= 0) & (ri == si)).to(f32)[:, None]
        e = torch.cat([torch.einsum("ec,kdc->ekd", rel, rots),
                       torch.cat([dist, etype, same], 1)[:, None].expand(e_count, turns, -1)], 2)  # fmt: skip
        bags = end_bags(rec, snd, turns)

        def gather(wb: tuple[torch.Tensor, torch.Tensor], x: torch.Tensor) -> torch.Tensor:  # (N, T, C) -> (E*T, hid)
            return gather_ends(x.to(dt), bags, *wb)

        def aggregate_turns(m: torch.Tensor) -> torch.Tensor:  # (E * T, hid) -> (N, T, hid), float32
            return aggregate_sorted(m.view(e_count, turns * hid), offsets).to(f32).view(n, turns, hid)

        def node_layers(x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
            y = x.reshape(n * turns, -1).to(dt)
            for weight, bias in layers:  # each followed by a ReLU
                y = linear_relu(y, weight, bias)
            return y.to(f32).view(n, turns, -1)

        w = self.cast_weights(dt)
        x = relu_(gather(w["edge_in"], v).addmm_(e.reshape(e_count * turns, -1).to(dt), w["edge_in_edge_t"]))
        for wb in w["edge_rest"]:
            x = linear_relu(x, *wb)
        h = node_layers(torch.cat([v, aggregate_turns(x)], 2), w["node"])
        g_l = x
        for _ in range(self.steps):
            g_l = relu_(gather(w["prop_edge"], h).addmm_(g_l, w["prop_edge_self_t"]))
            h = node_layers(torch.cat([h, aggregate_turns(g_l)], 2), w["prop_node"]) + h
        # the object nodes only (in a batch, each graph's come first): the shapes take their known step
        # (_predict), and outnumber them on FluidCubeShake
        objects = torch.nonzero(g.cls != SHAPE_CLASS).squeeze(1)
        disp = self.norm.displacement_inverse(self.predictor(h.index_select(0, objects)))  # (objects, T, 3), turned
        out = torch.zeros_like(g.pos)
        out[objects] = torch.einsum("nkd,kdc->nc", disp, rots) / turns  # each turned back: r_k^T d, row-wise
        return out

    def raw_displacement(self, g: Graph) -> torch.Tensor:
        """(N, 3) the state predictor's displacement of every node, before the known
        shape motions and the rigid constraint are applied, on the padded width where
        ``hidden`` is not a multiple of ``PAD_MULTIPLE``: with autograd (training) bit for
        bit ``plain_displacement`` (``padded_train_displacement``), without (rollouts,
        validation) in receiver order (``padded_displacement``, which leaves the shape
        nodes' at zero)."""
        if padded_width(self.hidden) == self.hidden:
            return self.plain_displacement(g)
        if not torch.is_grad_enabled():
            return self.padded_displacement(g)
        if padded_training_exact(self.history, self.hidden, self.steps, torch.get_num_threads()):
            return self.padded_train_displacement(g)
        return self.plain_displacement(g)

    def plain_displacement(self, g: Graph) -> torch.Tensor:
        """``raw_displacement`` on the modules as they are, ``hidden`` wide."""
        v, e = self.node_features(g), self.edge_features(g)
        rec, snd, n = g.receivers, g.senders, g.nodes
        g_e = self.edge_rest(self.edge_in(v, rec, snd, e).relu_())
        h = self.node_rest(torch.relu(self.node_in(torch.cat([v, aggregate(g_e, rec, n)], 1))))
        g_l = g_e
        for _ in range(self.steps):
            g_l = self.prop_edge(h, rec, snd, None).addmm_(g_l, self.prop_edge_self.weight.T).relu_()
            h = torch.relu(self.prop_node(torch.cat([h, aggregate(g_l, rec, n)], 1))) + h  # residual, as DPI-Net
        return self.norm.displacement_inverse(self.predictor(h))

    def padded_train_displacement(self, g: Graph) -> torch.Tensor:
        """``plain_displacement`` with its products ``padded_width(hidden)`` wide, padded
        inside autograd (``pad_linear`` on the parameters themselves), the same values and
        gradients bit for bit (tests; a whole GranularPush training at the default size):
        a padded zero adds an exact zero to a product's sums. Three things keep it exact: the
        edges in their own order with ``index_add_``, as plain (the rollouts' receiver
        order reorders the sums); the predictor's 3-wide last layer on a contiguous copy of
        the ``hidden`` channels (a 152-deep product 3 wide rounds differently); and the
        propagators padded anew at each of the L steps, so each step's gradient reaches
        the parameter on its own, as in plain (one padded copy summed the L gradients in
        another order). A retrain whose sums were reordered came out another model
        (README), so nothing less than bit for bit is taken here: training runs it only
        where ``padded_training_exact`` finds it so."""
        hid, wide = self.hidden, padded_width(self.hidden)
        node_in, edge_in = self.edge_in.receiver.in_features, self.edge_in.edge.in_features
        h = [(hid, wide)]

        def pad(layer: nn.Linear, segments: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor | None]:
            return pad_linear(layer.weight, layer.bias, wide, segments)

        def split(layer: SplitLinear, x: torch.Tensor, segments: list[tuple[int, int]],
                  e: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
            w_rec, b_rec = pad(layer.receiver, segments)
            w_edge = None if layer.edge is None else pad(layer.edge, [(edge_in, edge_in)])[0]
            return split_linear(x, rec, snd, w_rec, b_rec, pad(layer.sender, segments)[0], w_edge, e)

        def layers(x: torch.Tensor, modules: nn.Sequential) -> torch.Tensor:
            for m in modules[::2]:  # its Linear layers, each followed by a ReLU
                x = nn.functional.linear(x, *pad(m, h)).relu_()
            return x

        v, e = self.node_features(g), self.edge_features(g)
        rec, snd, n = g.receivers, g.senders, g.nodes
        g_e = layers(split(self.edge_in, v, [(node_in, node_in)], e).relu_(), self.edge_rest)
        x = torch.cat([v, aggregate(g_e, rec, n)], 1)
        h_n = layers(torch.relu(nn.functional.linear(x, *pad(self.node_in, [(node_in, node_in), (hid, wide)]))),
                     self.node_rest)  # fmt: skip
        g_l = g_e
        for _ in range(self.steps):
            g_l = split(self.prop_edge, h_n, h).addmm_(g_l, pad(self.prop_edge_self, h)[0].T).relu_()
            x = torch.cat([h_n, aggregate(g_l, rec, n)], 1)
            h_n = torch.relu(nn.functional.linear(x, *pad(self.prop_node, h + h))) + h_n  # residual, as DPI-Net
        out = layers(h_n, self.predictor[:-1])[:, :hid].contiguous()
        return self.norm.displacement_inverse(self.predictor[-1](out))

    def padded_displacement(self, g: Graph) -> torch.Tensor:
        """``raw_displacement`` run ``padded_width(hidden)`` wide (no autograd): every
        layer's weights get zero rows and columns (``pad_linear``), so the extra channels
        stay exactly zero and this is the same network, its sums in another order (tests).
        The edges are taken in receiver order, for segment sums (``receiver_segments``),
        which training does not do (``padded_train_displacement``)."""
        order, offsets = receiver_segments(g.receivers, g.nodes)
        g = dataclasses.replace(g, receivers=g.receivers[order], senders=g.senders[order])
        v, e = self.node_features(g), self.edge_features(g)
        bags, w = end_bags(g.receivers, g.senders), self.padded_weights()

        def layers(x: torch.Tensor, wbs: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
            for weight, bias in wbs:  # each followed by a ReLU
                x = linear_relu(x, weight, bias)
            return x

        g_e = gather_ends(v, bags, *w["edge_in"]).addmm_(e, w["edge_in_edge"].T).relu_()
        g_e = layers(g_e, w["edge_rest"])
        h = layers(torch.cat([v, aggregate_sorted(g_e, offsets)], 1), w["node"])
        g_l = g_e
        for _ in range(self.steps):
            g_l = gather_ends(h, bags, *w["prop_edge"]).addmm_(g_l, w["prop_edge_self"].T).relu_()
            h = layers(torch.cat([h, aggregate_sorted(g_l, offsets)], 1), w["prop_node"]) + h  # residual, as DPI-Net
        # the object nodes only, as turned_displacement: the shapes take their known step (_predict)
        objects = torch.nonzero(g.cls != SHAPE_CLASS).squeeze(1)
        h = layers(h.index_select(0, objects), w["predictor"])
        out = torch.zeros_like(g.pos)
        out[objects] = self.norm.displacement_inverse(nn.functional.linear(h, *w["predictor_out"]))
        return out

    def padded_weights(self) -> dict:
        """Every layer's weights for ``padded_displacement``, padded once per parameter
        change (``_kept``): a rollout steps 60 times with the same."""
        return self._kept(f"padded {padded_width(self.hidden)}", self._padded_weights)

    def _padded_weights(self) -> dict:
        hid, wide = self.hidden, padded_width(self.hidden)
        node_in, edge_in = self.edge_in.receiver.in_features, self.edge_in.edge.in_features
        h = [(hid, wide)]

        def pad(layer: nn.Linear, segments: list[tuple[int, int]], out: int = wide) -> tuple:
            bias = None if layer.bias is None else layer.bias.detach()
            return pad_linear(layer.weight.detach(), bias, out, segments)

        def ends(layer: SplitLinear, segments: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
            (w_rec, b_rec), (w_snd, _) = pad(layer.receiver, segments), pad(layer.sender, segments)
            return stack_ends(w_rec, b_rec, w_snd)

        return {
            "edge_in": ends(self.edge_in, [(node_in, node_in)]),
            "edge_in_edge": pad(self.edge_in.edge, [(edge_in, edge_in)])[0],
            "edge_rest": [pad(m, h) for m in self.edge_rest[::2]],  # its Linear layers, each followed by a ReLU
            "node": [pad(self.node_in, [(node_in, node_in), (hid, wide)])] + [pad(m, h) for m in self.node_rest[::2]],
            "prop_edge": ends(self.prop_edge, h),
            "prop_edge_self": pad(self.prop_edge_self, h)[0],
            "prop_node": [pad(self.prop_node, h + h)],
            "predictor": [pad(m, h) for m in self.predictor[:-1:2]],
            "predictor_out": pad(self.predictor[-1], h, 3),
        }  # fmt: skip

    def forward_naive(self, g: Graph) -> torch.Tensor:
        """``forward`` as Algorithm 1 reads: every edge layer on its concatenated inputs,
        messages summed by a loop over the receivers. Slow; for the tests."""
        v, e = self.node_features(g), self.edge_features(g)
        rec, snd, n = g.receivers, g.senders, g.nodes
        g_e = self.edge_rest(torch.relu(self.edge_in.full(torch.cat([v[rec], v[snd], e], 1))))
        h = self.node_rest(torch.relu(self.node_in(torch.cat([v, aggregate_naive(g_e, rec, n)], 1))))
        g_l = g_e
        for _ in range(self.steps):
            g_l = torch.relu(self.prop_edge.full(torch.cat([h[rec], h[snd]], 1)) + self.prop_edge_self(g_l))
            h = torch.relu(self.prop_node(torch.cat([h, aggregate_naive(g_l, rec, n)], 1))) + h
        return self._predict(g, self.norm.displacement_inverse(self.predictor(h)))

    def _predict(self, g: Graph, disp: torch.Tensor) -> torch.Tensor:
        # shapes take their known step; objects the network's on top of their prior one
        # (zero unless base_motion: then an untrained model moves them with their nearest shape)
        shape = (g.cls == SHAPE_CLASS)[:, None]
        disp = torch.where(shape, g.next_disp, disp + g.next_disp)
        return rigid_project(g.pos, disp, g.instance)


@functools.cache
def padded_training_exact(history: int, hidden: int, steps: int, threads: int) -> bool:
    """Whether ``padded_train_displacement`` gives ``plain_displacement``'s values and
    gradients bit for bit on this CPU, for a network of this size on this many threads:
    a padded zero adds an exact zero to a product's sums, but a reduction's vector tail
    need not round alike (on an AVX2 CPU the column sums of a bias gradient at 30 wide
    differ from 32 in the last bit; at 150 against 152 they agree). Probed once, on a
    random graph of 400 nodes (11 neighbours each on average, 30 of them shape nodes, a
    rigid body of 27; 4,254 edges), the global RNG left as it was."""
    rng = np.random.default_rng(0)
    pos = rng.uniform(0.0, 1.0, (400, 3)).astype(np.float32)
    rec, snd = radius_edges(pos, 0.2)
    cls = np.full(400, FLUID_CLASS)
    cls[:27], cls[-30:] = RIGID_CLASS, SHAPE_CLASS
    keep = cls[rec] != SHAPE_CLASS  # shapes only send
    instance = np.where(cls == RIGID_CLASS, 0, -1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = DynamicsNet(history, hidden, steps, displacement_scale=0.03, radius=0.2)
        nn.init.normal_(net.predictor[-1].weight, std=0.1)
        x = torch.from_numpy(pos).requires_grad_(True)  # a fed-back step's positions carry gradients
        edges = torch.from_numpy(rec[keep]), torch.from_numpy(snd[keep])
        g = Graph(x, torch.randn(400, history, 3) * 0.01, torch.randn(400, 3) * 0.01, torch.from_numpy(cls),
                  torch.from_numpy(instance), *edges, 370)  # fmt: skip
        with torch.enable_grad():
            runs = []
            for path in (net.plain_displacement, net.padded_train_displacement):
                out = path(g)
                runs.append([out, *torch.autograd.grad(out.square().sum(), [x, *net.parameters()])])
    return all(torch.equal(a, b) for a, b in zip(*runs, strict=True))


def _turn(angle: float, like: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation by ``angle`` about z, of ``like``'s dtype and device."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=like.dtype, device=like.device)


# --- the rigid constraint -------------------------------------------------------------
class _TopEigenvector(torch.autograd.Function):
    """The eigenvector of a symmetric matrix's largest eigenvalue. torch's eigh backward
    divides by every eigenvalue gap, and Horn's matrix of a cube's points has three equal
    small eigenvalues; the top eigenvector's gradient needs only the gaps to the top one:
    dv = -(N - lambda I)^+ dN v."""

    @staticmethod
    def forward(ctx, n: torch.Tensor) -> torch.Tensor:
        vals, vecs = torch.linalg.eigh(n)
        ctx.save_for_backward(vals, vecs)
        return vecs[:, -1]

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:
        vals, vecs = ctx.saved_tensors
        gaps = (vals[:-1] - vals[-1]).clamp(max=-1e-12)
        others = vecs[:, :-1]
        w = others @ ((others.T @ g) / gaps)
        grad = -torch.outer(w, vecs[:, -1])
        return 0.5 * (grad + grad.T)


def rigid_fit(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation R (3, 3) and translation t (3,) minimising sum |R src + t - dst|^2 (Horn's
    quaternion method). Differentiable, and stable where an SVD is not: a cube's points
    have a nearly isotropic spread, whose repeated singular values make the SVD's
    gradient infinite, while the largest eigenvalue of Horn's matrix stays apart
    from the others."""
    cs, cd = src.mean(0), dst.mean(0)
    m = (src - cs).T @ (dst - cd)  # (3, 3) cross-covariance
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = m.reshape(-1)
    n = torch.stack([
        torch.stack([sxx + syy + szz, syz - szy, szx - sxz, sxy - syx]),
        torch.stack([syz - szy, sxx - syy - szz, sxy + syx, szx + sxz]),
        torch.stack([szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy]),
        torch.stack([sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz]),
    ])  # fmt: skip
    w, x, y, z = _TopEigenvector.apply(n)
    r = torch.stack([
        torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]),
    ])  # fmt: skip
    return r, cd - r @ cs


def rigid_project(pos: torch.Tensor, disp: torch.Tensor, instance: torch.Tensor) -> torch.Tensor:
    """Displacements with each rigid body's replaced by the rigid motion that best fits
    them (a body of fewer than 3 points moves by its mean displacement)."""
    out = disp
    for k in torch.unique(instance[instance >= 0]).tolist():
        idx = torch.nonzero(instance == k).squeeze(1)
        src, dst = pos[idx], pos[idx] + disp[idx]
        if not torch.isfinite(dst).all():
            moved = dst  # left for the training's NaN guard to name; eigh would raise
        elif len(idx) < 3:
            moved = src + disp[idx].mean(0)
        else:
            r, t = rigid_fit(src, dst)
            moved = src @ r.T + t
        out = out.index_copy(0, idx, moved - src)
    return out
