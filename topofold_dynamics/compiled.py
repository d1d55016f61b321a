"""The GNN core's inference pass compiled with numba: the same arithmetic as
:class:`topofold_dynamics.model.GraphNet` and ``run_mlp`` over a [T, N, ·] stack of primal and
tangents, in one call instead of hundreds of small torch ops.

Why: at the paper's sizes (MLPs 2×32, 64 nodes) a torch pass is bound by per-op dispatch, not
arithmetic (profiled: its 36 matrix products are a fifth of its time), and the frame budget the
dynamics node needs at 30 Hz is ~3 ms for correct + predict + Jacobian (issue 4). Training
stays in torch (autograd); this is inference only, rebuilt from the module whenever a weight
changed (``CompiledCore.for_module`` checks the parameters' versions), and tested equal to the
torch pass (``tests/test_dynamics_model.py``).

Layout: every MLP layer's weight is stored transposed ([in, out], C order) in one flat float32
buffer with offsets; layer ``3 m + j`` is layer ``j`` of MLP ``m``, MLPs numbered node encoder
0, edge encoder 1, then f_R, f_E, f_V of step k at 2 + 3k, 3 + 3k, 4 + 3k, then the model's
decoders. Stacks are 2-D, [T·N, features], the primal's rows first; a linear layer adds its bias
to the primal rows only and a ReLU zeroes every row of the stack where the primal is ≤ 0
(forward-mode differentiation, as ``run_mlp``).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit
from torch import nn


@njit(cache=True)
def _layer(x, wf, woff, wshape, bf, boff, layer, n, relu):
    """One linear layer (and ReLU) on a [T·n, in] stack."""
    w = wf[woff[layer]:woff[layer + 1]].reshape(wshape[layer, 0], wshape[layer, 1])
    y = np.dot(x, w)
    b = bf[boff[layer]:boff[layer + 1]]
    out = y.shape[1]
    stack = y.shape[0] // n
    for i in range(n):
        for j in range(out):
            y[i, j] += b[j]
    if relu:
        for i in range(n):
            for j in range(out):
                if y[i, j] <= 0.0:
                    for t in range(stack):
                        y[t * n + i, j] = 0.0
    return y


@njit(cache=True)
def _mlp(x, wf, woff, wshape, bf, boff, m, n):
    y = _layer(x, wf, woff, wshape, bf, boff, 3 * m, n, True)
    y = _layer(y, wf, woff, wshape, bf, boff, 3 * m + 1, n, True)
    return _layer(y, wf, woff, wshape, bf, boff, 3 * m + 2, n, False)


@njit(cache=True)
def _add_rows(out, out_rows, src, src_rows):
    """out[out_rows[m]] += src[src_rows[m]] for every m (loops: no temporaries)."""
    cols = out.shape[1]
    for m in range(out_rows.shape[0]):
        o, s = out_rows[m], src_rows[m]
        for j in range(cols):
            out[o, j] += src[s, j]


@njit(cache=True)
def _core(node, edge, stack, src, dst, member_node, member_region, num_regions, inv_count,
          steps, use_regions, wf, woff, wshape, bf, boff):
    n = node.shape[0] // stack
    ne = edge.shape[0] // stack
    h = _mlp(node, wf, woff, wshape, bf, boff, 0, n)
    e = _mlp(edge, wf, woff, wshape, bf, boff, 1, ne)
    lat = h.shape[1]
    nm = member_node.shape[0]
    # the index lists over the whole stack: row t·rows + i of each stacked array
    m_node = np.empty(stack * nm, np.int64)
    m_region = np.empty(stack * nm, np.int64)
    e_dst = np.empty(stack * ne, np.int64)
    e_src = np.empty(stack * ne, np.int64)
    for t in range(stack):
        for m in range(nm):
            m_node[t * nm + m] = t * n + member_node[m]
            m_region[t * nm + m] = t * num_regions + member_region[m]
        for i in range(ne):
            e_dst[t * ne + i] = t * n + dst[i]
            e_src[t * ne + i] = t * n + src[i]
    for k in range(steps):
        cat2 = np.zeros((stack * n, 3 * lat), dtype=h.dtype)  # [h, Σ messages, region mean]
        if use_regions:
            sums = np.zeros((stack * num_regions, lat), dtype=h.dtype)
            _add_rows(sums, m_region, h, m_node)
            out = _mlp(sums, wf, woff, wshape, bf, boff, 2 + 3 * k, num_regions)
            for m in range(stack * nm):
                r, i = m_region[m], m_node[m]
                w = inv_count[i % n]
                for j in range(lat):
                    cat2[i, 2 * lat + j] += w * out[r, j]
        cat = np.empty((stack * ne, 3 * lat), dtype=h.dtype)
        for i in range(stack * ne):
            a, b = e_dst[i], e_src[i]
            for j in range(lat):
                cat[i, j] = h[a, j]
                cat[i, lat + j] = h[b, j]
                cat[i, 2 * lat + j] = e[i, j]
        msg = _mlp(cat, wf, woff, wshape, bf, boff, 3 + 3 * k, ne)
        e = e + msg
        for i in range(stack * n):
            for j in range(lat):
                cat2[i, j] = h[i, j]
        for i in range(stack * ne):
            a = e_dst[i]
            for j in range(lat):
                cat2[a, lat + j] += msg[i, j]
        h = h + _mlp(cat2, wf, woff, wshape, bf, boff, 4 + 3 * k, n)
    return h, e


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    layers = [m for m in seq if isinstance(m, nn.Linear)]
    if len(layers) != 3:
        raise ValueError(f"an MLP of 3 linear layers was expected, got {len(layers)}")
    return layers


class CompiledCore:
    """A snapshot of a GraphNet (and decoder MLPs) for the compiled pass."""

    def __init__(self, core, decoders: tuple[nn.Sequential, ...], versions: tuple) -> None:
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

    @staticmethod
    def for_module(module: nn.Module, core, decoders: tuple[nn.Sequential, ...]
                   ) -> CompiledCore:
        """The module's cached snapshot, rebuilt when a parameter changed since (an optimiser
        step or ``load_state_dict`` bumps the tensors' versions). The parameter list is kept
        from the first call: walking the module tree each frame cost 0.5 ms (under cProfile)."""
        params = getattr(module, "_compiled_params", None)
        if params is None:
            params = module._compiled_params = list(module.parameters())
        versions = tuple(p._version for p in params)
        cached = getattr(module, "_compiled_core", None)
        if cached is None or cached.versions != versions:
            cached = CompiledCore(core, decoders, versions)
            module._compiled_core = cached
        return cached

    def run(self, node: torch.Tensor, edge: torch.Tensor, g) -> tuple[np.ndarray, np.ndarray]:
        """``node`` [T, N, F], ``edge`` [T, E, Fe] (torch) → latents [T·N, L], [T·E, L]
        (numpy, the primal's rows first)."""
        stack, n, _ = node.shape
        src, dst = (x.numpy() for x in g.edge_index)
        mn, mr = g.member_node.numpy(), g.member_region.numpy()
        use_regions = self.regions and len(mn) > 0
        count = np.bincount(mn, minlength=n)
        inv_count = (1.0 / np.maximum(count, 1.0)).astype(self.dtype)
        return _core(self._rows(node), self._rows(edge),
                     stack, src, dst, mn, mr, int(g.num_regions), inv_count, self.steps,
                     use_regions, self.wf, self.woff, self.wshape, self.bf, self.boff)

    def _rows(self, x: torch.Tensor) -> np.ndarray:
        """[T, rows, F] (torch) → [T·rows, F] (numpy, C order, the snapshot's precision)."""
        x = x.detach().numpy().astype(self.dtype, copy=False)
        return np.ascontiguousarray(x.reshape(x.shape[0] * x.shape[1], -1))

    def decode(self, latent: np.ndarray, which: int, rows: int) -> np.ndarray:
        """Decoder ``which`` (0: the first after the core) on a [T·rows, L] stack."""
        return _mlp(latent, self.wf, self.woff, self.wshape, self.bf, self.boff,
                    self.first_decoder + which, rows)
