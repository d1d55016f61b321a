"""The GNN core's inference pass compiled with numba: the same arithmetic as
:class:`topofold_dynamics.model.GraphNet` and ``run_mlp`` over a stack of primal and tangents,
in one call instead of hundreds of small torch ops.

Why: at the paper's sizes (MLPs 2×32, 64 nodes) a torch pass is bound by per-op dispatch, not
arithmetic (profiled: its 36 matrix products are a fifth of its time), and the frame budget the
dynamics node needs at 30 Hz is ~3 ms for correct + predict + Jacobian (issue 4). Training
stays in torch (autograd); this is inference only, rebuilt from the module whenever a weight or
a normalisation buffer changed (``CompiledCore.for_module`` checks the tensors' versions), and
tested equal to the torch pass (``tests/test_dynamics_pipeline.py``).

Where the time goes (session 33, forward at 64 nodes with three tangents): OpenBLAS's sgemm,
called by numba's ``np.dot``, runs these products at 110-140 GFLOP/s, about a third of the
pass by their sizes at that rate (an estimate, not timed apart); the rest are the loops
(gathers, scatters, bias and ReLU masks), which are fast only when LLVM
vectorises them. Two things are done for that: loops run over slices or rows (a flat array
indexed with a computed offset was 7x slower), and the ReLU's mask goes to a buffer before it
is applied (3x). Two others cut the arithmetic: f_E's first layer applies to the node latents
before the gather (``_message_layer``), and the encoders compute only the tangent rows that
can be nonzero (``_encode``: the grasped node's; the edge inputs carry no tangent).

Layout: every MLP layer's weight is stored transposed ([in, out], C order) in one flat float32
buffer with offsets; layer ``3 m + j`` is layer ``j`` of MLP ``m``, MLPs numbered node encoder
0, edge encoder 1, then f_R, f_E, f_V of step k at 2 + 3k, 3 + 3k, 4 + 3k, then the model's
decoders. Stacks are 2-D and node-major: row i·T + t is tangent t of node (edge, region) i, t = 0
the primal, so a node's primal and tangents lie together and every gather, scatter and mask
runs over contiguous blocks of T·features (the [T, N, ·] order made them strided). A linear
layer adds its bias to the primal rows only and a ReLU multiplies every row of a group by its
primal's mask (forward-mode differentiation, as ``run_mlp``).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit
from torch import nn


@njit(cache=True)
def _bias_relu(y, b, stack, relu):
    """Adds the bias to the primal rows of a node-major [G·T, out] stack and, with ``relu``,
    multiplies every row of a group by its primal's mask (primal > 0), in place, as
    ``run_mlp``. (The mask goes to a buffer first: selecting on one row of ``y`` while writing
    another kept LLVM from vectorising, 3x slower.)"""
    out = y.shape[1]
    keep = np.empty(out, dtype=y.dtype)
    for g in range(y.shape[0] // stack):
        primal = y[g * stack]
        for j in range(out):
            v = primal[j] + b[j]
            keep[j] = 1.0 if v > 0.0 else 0.0
            primal[j] = v
        if relu:
            for t in range(stack):
                row = y[g * stack + t]
                for j in range(out):
                    row[j] *= keep[j]
    return y


@njit(cache=True)
def _weight(wf, woff, wshape, layer):
    return wf[woff[layer]:woff[layer + 1]].reshape(wshape[layer, 0], wshape[layer, 1])


@njit(cache=True)
def _layer(x, wf, woff, wshape, bf, boff, layer, stack, relu):
    """One linear layer (and ReLU) on a node-major stack."""
    y = np.dot(x, _weight(wf, woff, wshape, layer))
    return _bias_relu(y, bf[boff[layer]:boff[layer + 1]], stack, relu)


@njit(cache=True)
def _mlp(x, wf, woff, wshape, bf, boff, m, stack):
    y = _layer(x, wf, woff, wshape, bf, boff, 3 * m, stack, True)
    y = _layer(y, wf, woff, wshape, bf, boff, 3 * m + 1, stack, True)
    return _layer(y, wf, woff, wshape, bf, boff, 3 * m + 2, stack, False)


@njit(cache=True)
def _add_blocks(out, out_block, src, src_block, size, weight):
    """out[out_block[m]·size : +size] += weight[m] · src[src_block[m]·size : +size] over the
    flat arrays, for every m. (Every loop here runs over slices: indexing the flat arrays with
    a computed offset keeps LLVM from vectorising, measured 7x slower.)"""
    for m in range(out_block.shape[0]):
        o, s, w = out_block[m] * size, src_block[m] * size, weight[m]
        ob, sb = out[o:o + size], src[s:s + size]
        for q in range(size):
            ob[q] += w * sb[q]


@njit(cache=True)
def _message_layer(h, e, dst, src, wf, woff, wshape, bf, boff, layer, stack):
    """f_E's first layer (and ReLU) on [h_dst, h_src, e] without building that [T·E, 3L]
    input: its weight's three row blocks apply to the node latents once per node, and the
    products are gathered per edge (the same sums, in another order: 3 products of N, N and
    E rows instead of one of E rows with three times the columns)."""
    lat = h.shape[1]
    w = _weight(wf, woff, wshape, layer)
    at_dst = np.dot(h, w[:lat]).reshape(-1)
    at_src = np.dot(h, w[lat:2 * lat]).reshape(-1)
    y = np.dot(e, w[2 * lat:])
    size = stack * y.shape[1]
    yf = y.reshape(-1)
    for k in range(dst.shape[0]):
        o, a, c = k * size, dst[k] * size, src[k] * size
        yb, db, sb = yf[o:o + size], at_dst[a:a + size], at_src[c:c + size]
        for q in range(size):
            yb[q] += db[q] + sb[q]
    return _bias_relu(y, bf[boff[layer]:boff[layer + 1]], stack, True)


@njit(cache=True)
def _encode(x, wf, woff, wshape, bf, boff, m, n, stack, tan_rows):
    """Encoder MLP ``m`` on inputs whose tangents are nonzero on the rows ``tan_rows`` only:
    ``x`` holds the n primal rows, then for each tangent the rows ``tan_rows`` (none: the
    tangents are zero). Returns the node-major [n·T, out] stack. A tangent row that enters as
    zero leaves every layer as zero (no bias, a linear map, the primal's mask), so only the
    listed rows are computed."""
    h = _mlp(x[:n], wf, woff, wshape, bf, boff, m, 1)
    if stack == 1:
        return h
    out = np.zeros((n * stack, h.shape[1]), dtype=h.dtype)
    for i in range(n):
        out[i * stack] = h[i]
    nr = tan_rows.shape[0]
    if nr == 0:
        return out
    mini = np.empty((nr * stack, x.shape[1]), dtype=x.dtype)  # the listed rows' own stack
    for q in range(nr):
        mini[q * stack] = x[tan_rows[q]]
        for t in range(1, stack):
            mini[q * stack + t] = x[n + (t - 1) * nr + q]
    hm = _mlp(mini, wf, woff, wshape, bf, boff, m, stack)
    for q in range(nr):
        for t in range(1, stack):
            out[tan_rows[q] * stack + t] = hm[q * stack + t]
    return out


@njit(cache=True)
def _core(node, edge, stack, n, node_tan_rows, edge_tan_rows, src, dst, member_node,
          member_region, num_regions, inv_count, steps, use_regions, wf, woff, wshape, bf,
          boff):
    ne = src.shape[0]
    h = _encode(node, wf, woff, wshape, bf, boff, 0, n, stack, node_tan_rows)
    e = _encode(edge, wf, woff, wshape, bf, boff, 1, ne, stack, edge_tan_rows)
    lat = h.shape[1]
    size = stack * lat  # one node's (edge's, region's) block of the flat arrays
    ones = np.ones(max(ne, member_node.shape[0]), dtype=h.dtype)
    member_weight = np.empty(member_node.shape[0], dtype=h.dtype)
    for m in range(member_node.shape[0]):
        member_weight[m] = inv_count[member_node[m]]
    for k in range(steps):
        hf = h.reshape(-1)
        region_mean = np.zeros(n * size, dtype=h.dtype)
        if use_regions:
            sums = np.zeros((num_regions * stack, lat), dtype=h.dtype)
            _add_blocks(sums.reshape(-1), member_region, hf, member_node, size, ones)
            out = _mlp(sums, wf, woff, wshape, bf, boff, 2 + 3 * k, stack)
            _add_blocks(region_mean, member_node, out.reshape(-1), member_region, size,
                        member_weight)
        first = 3 * (3 + 3 * k)  # f_E's first layer
        y = _message_layer(h, e, dst, src, wf, woff, wshape, bf, boff, first, stack)
        y = _layer(y, wf, woff, wshape, bf, boff, first + 1, stack, True)
        msg = _layer(y, wf, woff, wshape, bf, boff, first + 2, stack, False)
        e += msg
        agg = np.zeros(n * size, dtype=h.dtype)
        _add_blocks(agg, dst, msg.reshape(-1), np.arange(ne), size, ones)
        cat2 = np.empty((n * stack, 3 * lat), dtype=h.dtype)  # [h, Σ messages, region mean]
        for r in range(n * stack):
            row, hr = cat2[r], h[r]
            ar, mr = agg[r * lat:(r + 1) * lat], region_mean[r * lat:(r + 1) * lat]
            for j in range(lat):
                row[j] = hr[j]
                row[lat + j] = ar[j]
                row[2 * lat + j] = mr[j]
        h += _mlp(cat2, wf, woff, wshape, bf, boff, 4 + 3 * k, stack)
    return h, e


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    layers = [m for m in seq if isinstance(m, nn.Linear)]
    if len(layers) != 3:
        raise ValueError(f"an MLP of 3 linear layers was expected, got {len(layers)}")
    return layers


class CompiledCore:
    """A snapshot of a GraphNet (and decoder MLPs) for the compiled pass, with the module's
    state (normalisation buffers, embeddings) as numpy arrays for the inputs' featurisation."""

    def __init__(self, core, decoders: tuple[nn.Sequential, ...], versions: tuple,
                 state: dict[str, np.ndarray] | None = None) -> None:
        mlps = [core.node_encoder, core.edge_encoder]
        for k in range(core.cfg.steps):
            mlps += [core.f_r[k], core.f_e[k], core.f_v[k]]
        mlps += list(decoders)
        layers = [lin for seq in mlps for lin in _linears(seq)]
        # the module's precision (float32 as trained; float64 where a test asks for it)
        self.dtype = layers[0].weight.detach().numpy().dtype
        w = [lin.weight.detach().t().contiguous().numpy().ravel() for lin in layers]
        b = [lin.bias.detach().numpy().ravel() for lin in layers]
        self.wf = np.concatenate(w).astype(self.dtype)
        self.woff = np.concatenate([[0], np.cumsum([len(x) for x in w])]).astype(np.int64)
        self.wshape = np.array([[lin.in_features, lin.out_features] for lin in layers],
                               dtype=np.int64)
        self.bf = np.concatenate(b).astype(self.dtype)
        self.boff = np.concatenate([[0], np.cumsum([len(x) for x in b])]).astype(np.int64)
        self.steps = int(core.cfg.steps)
        self.regions = bool(core.cfg.regions)
        self.first_decoder = 2 + 3 * self.steps
        self.versions = versions
        self.state = state or {}

    @staticmethod
    def for_module(module: nn.Module, core, decoders: tuple[nn.Sequential, ...]
                   ) -> CompiledCore:
        """The module's cached snapshot, rebuilt when a parameter or buffer changed since (an
        optimiser step, ``load_state_dict`` or new normalisation statistics bump the tensors'
        versions). The tensor list is kept from the first call: walking the module tree each
        frame cost 0.5 ms (under cProfile)."""
        tensors = getattr(module, "_compiled_tensors", None)
        if tensors is None:
            tensors = module._compiled_tensors = [*module.parameters(), *module.buffers()]
        versions = tuple(p._version for p in tensors)
        cached = getattr(module, "_compiled_core", None)
        if cached is None or cached.versions != versions:
            state = {k: v.detach().numpy().copy() for k, v in module.state_dict().items()}
            cached = CompiledCore(core, decoders, versions, state)
            module._compiled_core = cached
        return cached

    def run(self, node: torch.Tensor | np.ndarray, edge: torch.Tensor | np.ndarray, g,
            stack: int | None = None, node_tan_rows: np.ndarray | None = None,
            edge_tangents: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Latents [N·T, L], [E·T, L] (numpy, node-major: row i·T + t) of ``node`` [T, N, F]
        and ``edge`` [T, E, Fe] (torch stacks), or of numpy rows: ``node`` [N + (T-1)·R, F],
        the primal then each tangent's rows ``node_tan_rows`` (R of them; None: all N), and
        ``edge`` [E, Fe] (``edge_tangents`` False: its tangents are zero) or [T·E, Fe]."""
        src, dst = (x.numpy() for x in g.edge_index)
        n = g.num_nodes
        if isinstance(node, torch.Tensor):
            stack = node.shape[0]
            node, edge = self._rows(node), self._rows(edge)
        elif stack is None:
            raise ValueError("numpy inputs need their stack size T")
        all_nodes = np.arange(n, dtype=np.int64)
        rows = all_nodes if node_tan_rows is None else np.asarray(node_tan_rows, np.int64)
        edge_rows = np.arange(len(src) if edge_tangents else 0, dtype=np.int64)
        mn, mr = g.member_node.numpy(), g.member_region.numpy()
        use_regions = self.regions and len(mn) > 0
        count = np.bincount(mn, minlength=n)
        inv_count = (1.0 / np.maximum(count, 1.0)).astype(self.dtype)
        return _core(node, edge, stack, n, rows, edge_rows, src, dst, mn, mr,
                     int(g.num_regions), inv_count, self.steps, use_regions, self.wf, self.woff,
                     self.wshape, self.bf, self.boff)

    def _rows(self, x: torch.Tensor) -> np.ndarray:
        """[T, rows, F] (torch) → [T·rows, F] (numpy, C order, the snapshot's precision)."""
        x = x.detach().numpy().astype(self.dtype, copy=False)
        return np.ascontiguousarray(x.reshape(x.shape[0] * x.shape[1], -1))

    def decode(self, latent: np.ndarray, which: int, stack: int = 1) -> np.ndarray:
        """Decoder ``which`` (0: the first after the core) on a node-major [rows·T, L] stack
        → [T, rows, out]."""
        out = _mlp(np.ascontiguousarray(latent), self.wf, self.woff, self.wshape, self.bf,
                   self.boff, self.first_decoder + which, stack)
        return by_tangent(out, stack)


def by_tangent(x: np.ndarray, stack: int) -> np.ndarray:
    """A node-major [rows·T, F] stack as [T, rows, F] (a view)."""
    return x.reshape(-1, stack, x.shape[1]).transpose(1, 0, 2)
