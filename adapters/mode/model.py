"""MoDE: the ``MoDeDiT`` mixture-of-denoising-experts transformer and its EDM ``GCDenoiser``.

An independent re-implementation of the denoiser of intuitive-robots/MoDE_Diffusion_Policy
(``mode.models.networks.modedit.MoDeDiT`` wrapped in
``mode.models.edm_diffusion.score_wrappers.GCDenoiser``, commit 72cf8a2). Constructor arguments,
``state_dict`` keys (and their order) and the eval-mode numbers match upstream, so an upstream
checkpoint loads with ``strict=True``.

Structure (names are the ``state_dict`` paths)::

    sigma_emb (Linear 1->D) -> sigma_linear (Linear D->D, no bias)   noise embedding c (B, 1, D)
    tok_emb / goal_emb / action_emb (Linear, no bias) + pos_emb      token embeddings
    gripper_embed                                                    unused (kept for loading)
    blocks: nn.ModuleList[MoDeBlock]                                  the residual stream
    ln (RMSNorm) -> out (Linear D->action_dim) on the last action_seq_len tokens

Token order: ``[noise token c, goal, static, gripper, action_1 .. action_A]``.

Routing (upstream's options, all three modelled):

- ``cond_router=True`` (default): every block's router reads the block condition ``c`` (the same
  tensor for all blocks, *not* the noise token's hidden state), so :meth:`MoDeDiT.router_probs`
  computes it for any sigma without running the blocks. ``cond_router=False``: each router reads
  its block's tokens (after ``ln_2``), so routing is per token and data-dependent.
- ``use_goal_in_routing=True``: the block condition is ``c + goal_emb(goal)`` (noise embedding
  plus the un-positioned goal embedding); it conditions the attention input as well as the
  router, as upstream. The noise token in the sequence stays ``c``. Needs ``goal_seq_len == 1``.
- ``use_shared_expert=True``: one of the ``num_experts`` is an always-on ``shared_mlp`` (weight
  1); the router picks ``top_k - 1`` of the other ``num_experts - 1`` (``experts.expert_0 ..``).

Example:
    >>> import torch
    >>> inner = MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True,
    ...     action_dim=3, embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=4,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3)
    >>> model = GCDenoiser(inner, sigma_data=0.5).eval()
    >>> state = {"state_images": torch.randn(2, 2, 16)}
    >>> out = model(state, torch.randn(2, 5, 3), torch.randn(2, 1, 8), torch.tensor([0.1, 10.0]))
    >>> tuple(out.shape), tuple(inner.blocks[0].last_topk_indices.shape)
    ((2, 5, 3), (2, 2))
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policyprune.errors import InvalidType, check_choice

from .._kwargs import _ATTR as _INIT_KWARGS_ATTR
from .._kwargs import records_init_kwargs

__all__ = [
    "DISPATCHES",
    "CausalSelfAttention",
    "GCDenoiser",
    "MoDeBlock",
    "MoDeDiT",
    "NoiseRouter",
    "RMSNorm",
    "RouterMLP",
    "SwiGLU",
    "SwiGLUExpert",
    "check_dispatch",
]

_INIT_STYLES = ("default", "olmoe", "switch_t")
#: How a block runs its routed experts (see :class:`MoDeBlock`).
DISPATCHES = ("dense", "sparse")


def _tracing() -> bool:
    """True under torch.compile / torch.export, where value checks and attribute writes are off."""
    return torch.compiler.is_compiling()


def check_dispatch(value: Any) -> str:
    """``value`` when it is one of :data:`DISPATCHES`; else InvalidType / InvalidValue.

    >>> check_dispatch("sparse")
    'sparse'
    >>> check_dispatch("fast")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: dispatch: expected one of ['dense', 'sparse'], got 'fast'
    """
    if not isinstance(value, str):  # stricter than check_choice: True is not a dispatch
        raise InvalidType(
            "dispatch", f"one of {list(DISPATCHES)}", f"{type(value).__name__} {value!r}"
        )
    return check_choice("dispatch", value, DISPATCHES)


class _GatherScratch:
    """One reusable buffer for the expert weights sparse dispatch gathers (eager, no autograd).

    Shared by the blocks of one model (they run one after another). Without it every call
    allocates the gathered copy afresh, and a fresh allocation of that size (tens of MB) is
    page-faulted in by the OS on each call: measured slower than running every expert. A
    concurrent call that finds the buffer in use allocates its own (``lock``). A deep copy or
    an unpickled copy gets a new, empty buffer (shared again by the copied blocks).
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.buffer: Tensor | None = None

    def __deepcopy__(self, memo: dict[int, Any]) -> _GatherScratch:
        return _GatherScratch()

    def __reduce__(self) -> tuple[type, tuple[()]]:
        return (_GatherScratch, ())

    def take(self, shape: tuple[int, ...], like: Tensor) -> Tensor:
        """A ``shape`` tensor with ``like``'s dtype/device over the buffer (grown if needed)."""
        numel = 1
        for n in shape:
            numel *= n
        buf = self.buffer
        if (
            buf is None
            or buf.numel() < numel
            or buf.dtype != like.dtype
            or buf.device != like.device
            or buf.is_inference() != torch.is_inference_mode_enabled()
        ):
            self.buffer = None  # free the old one first
            self.buffer = buf = torch.empty(numel, dtype=like.dtype, device=like.device)
        return buf[:numel].view(shape)


def _cache_matches(cache: Any, params: tuple[Tensor, ...], versions: tuple[int, ...]) -> bool:
    """Whether a stacked-experts cache was built from exactly these parameter values."""
    if cache is None or cache[1] != versions:
        return False
    # The cached aliases keep the old storages alive, so no new parameter can reuse a pointer.
    return all(
        a.data_ptr() == p.data_ptr() and a.shape == p.shape and a.dtype == p.dtype
        and a.device == p.device
        for a, p in zip(cache[0], params)
    )  # fmt: skip


def _gather_rows(table: Tensor, index: Tensor, scratch: _GatherScratch | None) -> Tensor:
    """``table.index_select(0, index)``, written into ``scratch`` when one is given."""
    if scratch is None:
        return table.index_select(0, index)
    out = scratch.take((index.shape[0], *table.shape[1:]), table)
    return torch.index_select(table, 0, index, out=out)


class RMSNorm(nn.Module):
    """RMS normalisation ``x / clamp(||x|| * dim^-1/2, eps) * g`` over the last dimension.

    The eps clamps the RMS from below; it is not added under a square root (upstream's form).

    >>> RMSNorm(4)(torch.full((1, 4), 3.0))
    tensor([[1., 1., 1., 1.]], grad_fn=<MulBackward0>)
    """

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.scale = dim**-0.5
        self.eps = eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        rms = torch.linalg.vector_norm(x, dim=-1, keepdim=True) * self.scale  # (..., 1)
        return x / rms.clamp(min=self.eps) * self.g


class SwiGLU(nn.Module):
    """``project`` (Linear in->2*hidden, with bias), then ``value * silu(gate)``.

    The first ``hidden`` output rows of ``project.weight`` are the value, the last ``hidden``
    rows the gate.

    >>> SwiGLU(8, 16)(torch.randn(2, 8)).shape
    torch.Size([2, 16])
    """

    def __init__(self, in_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.project = nn.Linear(in_dim, 2 * hidden_dim)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.project(x).chunk(2, dim=-1)  # 2 x (..., hidden)
        return value * F.silu(gate)


class CausalSelfAttention(nn.Module):
    """Multi-head causal self-attention with separate ``query``/``key``/``value`` Linear layers.

    q and k are RMS-normalised per head (``q_norm``/``k_norm``, over the head dimension) before
    the scaled dot product. ``c_proj`` has no bias. Attention dropout only in training.

    >>> CausalSelfAttention(32, 4, attn_pdrop=0.0)(torch.randn(2, 6, 32)).shape
    torch.Size([2, 6, 32])
    """

    def __init__(self, n_embd: int, n_head: int, attn_pdrop: float) -> None:
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"embed_dim ({n_embd}) must be divisible by n_heads ({n_head})")
        # Registration order fixes the state_dict order: key, query, value, c_proj, q/k norms.
        self.key = nn.Linear(n_embd, n_embd)
        self.query = nn.Linear(n_embd, n_embd)
        self.value = nn.Linear(n_embd, n_embd)
        self.c_proj = nn.Linear(n_embd, n_embd, bias=False)
        self.attn_pdrop = attn_pdrop
        self.n_head = n_head
        self.head_dim = n_embd // n_head
        self.q_norm = RMSNorm(self.head_dim, eps=1e-6)
        self.k_norm = RMSNorm(self.head_dim, eps=1e-6)

    def _heads(self, t: Tensor) -> Tensor:
        b, n, _ = t.shape
        return t.reshape(b, n, self.n_head, self.head_dim).transpose(1, 2)  # (B, H, T, hd)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        q = self.q_norm(self._heads(self.query(x)))  # (B, H, T, hd)
        k = self.k_norm(self._heads(self.key(x)))  # (B, H, T, hd)
        v = self._heads(self.value(x))  # (B, H, T, hd)
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.attn_pdrop if self.training else 0.0, is_causal=True
        )  # (B, H, T, hd)
        y = y.transpose(1, 2).reshape(b, n, d)  # (B, T, D)
        return self.c_proj(y)


class SwiGLUExpert(nn.Module):
    """One expert: ``mlp = [SwiGLU(D, 4D), Dropout, Linear(4D, D, bias=False)]``.

    Up projection: ``mlp.0.project`` (8D, D) with bias; down projection: ``mlp.2`` (D, 4D).

    >>> SwiGLUExpert(8, dropout=0.0)(torch.randn(3, 8)).shape
    torch.Size([3, 8])
    """

    def __init__(self, n_embd: int, dropout: float) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            SwiGLU(n_embd, 4 * n_embd),
            nn.Dropout(dropout),
            nn.Linear(4 * n_embd, n_embd, bias=False),
        )

    @property
    def up_proj(self) -> nn.Linear:
        """The (8D, D) up projection; rows [:4D] value, rows [4D:] gate."""
        return self.mlp[0].project

    @property
    def down_proj(self) -> nn.Linear:
        """The (D, 4D) down projection."""
        return self.mlp[2]

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


class RouterMLP(nn.Module):
    """The router network: ``mlp = [Linear(D, 2D), GELU, Dropout(0), Linear(2D, E)]``.

    Initialised N(0, 0.02) with zero biases, as upstream does for its router.
    """

    def __init__(self, in_dim: int, num_experts: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, 2 * in_dim),
            nn.GELU(),
            nn.Dropout(0.0),
            nn.Linear(2 * in_dim, num_experts),
        )
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, mean=0.0, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


class NoiseRouter(nn.Module):
    """Picks ``top_k`` of ``num_experts`` experts from the noise embedding.

    ``probs(c)``: softmax of the router logits (max-subtracted, temperature 1), clamped to
    [1e-9, 1-1e-9] as upstream. ``select(probs)``: in eval (or with ``use_argmax``) plain top-k;
    in training a draw of ``top_k`` experts *without replacement* from ``probs`` (one draw per
    row, i.e. per token, as upstream). The chosen probabilities are scattered into a dense
    (..., E) weight tensor and, with ``normalize``, divided by their sum.

    >>> r = NoiseRouter(16, num_experts=4, top_k=2).eval()
    >>> idx, w = r.select(r.probs(torch.randn(3, 16)))
    >>> tuple(idx.shape), torch.allclose(w.sum(-1), torch.ones(3))
    ((3, 2), True)
    """

    def __init__(
        self,
        cond_dim: int,
        num_experts: int,
        top_k: int,
        normalize: bool = True,
        use_argmax: bool = False,
        temperature: float = 1.0,
    ) -> None:
        super().__init__()
        if not 1 <= top_k <= num_experts:
            raise ValueError(
                f"top_k: expected 1 <= top_k <= num_experts ({num_experts}), got {top_k}"
            )
        self.num_experts = num_experts
        self.top_k = top_k
        self.normalize = normalize
        self.use_argmax = use_argmax
        self.temperature = temperature
        self.router = RouterMLP(cond_dim, num_experts)

    def probs(self, c: Tensor) -> Tensor:
        """Router probabilities (..., E) for noise embeddings ``c`` (..., D)."""
        logits = self.router(c)  # (..., E)
        logits = (logits - logits.amax(dim=-1, keepdim=True)) / self.temperature
        return torch.softmax(logits, dim=-1).clamp(min=1e-9, max=1 - 1e-9)

    def select(self, probs: Tensor) -> tuple[Tensor, Tensor]:
        """``(indices (..., k), dense weights (..., E))`` for router probabilities (..., E)."""
        if self.training and not self.use_argmax:
            flat = probs.reshape(-1, probs.shape[-1])  # (N, E)
            idx = torch.multinomial(flat, self.top_k, replacement=False)  # (N, k)
            idx = idx.reshape(*probs.shape[:-1], self.top_k)  # (..., k)
        else:
            idx = probs.topk(self.top_k, dim=-1).indices  # (..., k), highest first
        weights = torch.zeros_like(probs).scatter(-1, idx, probs.gather(-1, idx))  # (..., E)
        if self.normalize:
            weights = weights / weights.sum(dim=-1, keepdim=True)
        return idx, weights


class MoDeBlock(nn.Module):
    """One MoDE block: causal attention with the block condition, then a routed SwiGLU MoE.

    ``x = x + attn(ln_1(x) + c)``; ``x = ln_2(x)``; ``x = x + sum_e w_e * expert_e(x)``
    (``+ shared_mlp(x)`` with ``use_shared_expert``).

    Note that ``ln_2`` normalises the residual stream itself (not a branch input): the block
    returns ``h + moe(h)`` with ``h = ln_2(x + attn)``, so it also resets the stream's scale
    (to about ``g``). Bypassing/dropping a block (``x -> x``) therefore also drops that
    normalisation; the next block then gets the incoming stream at its old scale.

    Routing: with ``cond_router`` (default) the router reads only ``c`` (B, 1, D), so in eval
    all tokens of a sample share their experts; without it the router reads the normalised
    tokens ``h`` and picks per token. With ``use_shared_expert`` the router scores
    ``num_experts - 1`` routed experts and picks ``top_k - 1`` of them; ``shared_mlp`` always
    runs with weight 1 (upstream's layout: ``experts.expert_0 .. expert_{E-2}``, ``shared_mlp``).

    Dispatch (``dispatch``, a plain attribute that may be changed at any time; the parameters
    and the ``state_dict`` are the same in both modes, so a checkpoint loads into either):

    - ``"dense"`` (default, upstream's numbers): every routed expert runs on every token and is
      weighted (unselected weights are exactly 0).
    - ``"sparse"``: only the top-k experts run. Each routing group (a sample when the decision
      is per sample, i.e. eval with ``cond_router``; else a token) gathers its k experts'
      weights from the experts stacked along a new first axis, and runs them as batched
      matmuls. Index arithmetic only: no branch on tensor values, no data-dependent shapes,
      so it traces and exports. Equal to dense up to float rounding. Costs: the gathered
      weights are a copy of ``groups x k`` expert weight sets per call (with per-token routing
      that grows with the tokens: prefer dense there and for large batches); in eager mode
      without autograd the stacked copy of the experts is kept between calls (as much memory
      again as the routed experts; rebuilt when a parameter changes) and the gathered copy is
      written into one buffer shared by the model's blocks (a fresh allocation of that size
      each call was measured slower than dense); :meth:`clear_dispatch_cache` frees both.
      With autograd, or under ``torch.export``, the stack is built from the parameters in
      every call, so gradients reach the selected experts (only those: the others get zero
      gradients) and exporters see (and can fold) the stacking. Measured speed at the CALVIN
      config: ``benchmarks/latency/results/mode_sparse.md``.

    Both modes keep the graph free of data-dependent control flow, so both trace/export.

    In eval the last decisions are kept (plain attributes, not buffers; not set while
    tracing): ``last_topk_indices`` (B, k), ``last_router_probs`` (B, E),
    ``last_expert_weights`` (B, E), with ``k``/``E`` the router's. They are per token,
    (B, T, k) / (B, T, E), in training and whenever ``cond_router`` is False.

    Call: ``block(x, c)`` with ``x`` (B, T, D) the residual stream, ``c`` (B, 1, D); returns
    (B, T, D).

    >>> blk = MoDeBlock(32, 4, attn_pdrop=0.0, mlp_pdrop=0.0).eval()
    >>> blk(torch.randn(2, 6, 32), torch.randn(2, 1, 32)).shape
    torch.Size([2, 6, 32])
    >>> shared = MoDeBlock(32, 4, 0.0, 0.0, use_shared_expert=True)
    >>> sorted(shared.experts), shared.router.num_experts, shared.router.top_k
    (['expert_0', 'expert_1', 'expert_2'], 3, 1)
    >>> x, c = torch.randn(2, 6, 32), torch.randn(2, 1, 32)
    >>> dense = blk(x, c)
    >>> blk.dispatch = "sparse"
    >>> torch.allclose(blk(x, c), dense, atol=1e-5)
    True
    """

    def __init__(
        self,
        n_embd: int,
        n_heads: int,
        attn_pdrop: float,
        mlp_pdrop: float,
        num_experts: int = 4,
        top_k: int = 2,
        router_normalize: bool = True,
        use_argmax: bool = False,
        cond_router: bool = True,
        use_shared_expert: bool = False,
        dispatch: str = "dense",
    ) -> None:
        super().__init__()
        if use_shared_expert and not (top_k >= 2 and num_experts >= 2):
            # Upstream's router would then pick 0 experts (a 0/0 weight normalisation).
            raise ValueError(
                "use_shared_expert=True: expected top_k >= 2 and num_experts >= 2 (one slot "
                f"is the shared expert), got top_k={top_k}, num_experts={num_experts}"
            )
        routed, routed_k = (
            (num_experts - 1, top_k - 1) if use_shared_expert else (num_experts, top_k)
        )
        self.cond_router = cond_router
        self.use_shared_expert = use_shared_expert
        # Registration order fixes the state_dict order: ln_1, attn, ln_2, router, experts,
        # shared_mlp.
        self.ln_1 = RMSNorm(n_embd, eps=1e-6)
        self.attn = CausalSelfAttention(n_embd, n_heads, attn_pdrop)
        self.ln_2 = RMSNorm(n_embd, eps=1e-6)
        self.router = NoiseRouter(
            n_embd, routed, routed_k, normalize=router_normalize, use_argmax=use_argmax
        )
        self.experts = nn.ModuleDict(
            {f"expert_{i}": SwiGLUExpert(n_embd, mlp_pdrop) for i in range(routed)}
        )
        if use_shared_expert:
            self.shared_mlp = SwiGLUExpert(n_embd, mlp_pdrop)
        self.last_topk_indices: Tensor | None = None
        self.last_router_probs: Tensor | None = None
        self.last_expert_weights: Tensor | None = None
        # Eager, no-autograd sparse dispatch: (parameter aliases, versions, stacked experts).
        self._expert_cache: tuple[tuple[Tensor, ...], tuple[int, ...], tuple[Tensor, ...]] | None
        self._expert_cache = None
        # Gather buffer; MoDeDiT gives all its blocks one shared scratch.
        self._scratch = _GatherScratch()
        self.dispatch = dispatch

    # ---- dispatch -----------------------------------------------------------------------
    @property
    def dispatch(self) -> str:
        """``"dense"`` or ``"sparse"`` (see the class doc); set it to switch."""
        return self._dispatch

    @dispatch.setter
    def dispatch(self, value: str) -> None:
        self._dispatch = check_dispatch(value)
        self._expert_cache = None

    def clear_dispatch_cache(self) -> None:
        """Drop what eager sparse dispatch keeps between calls: the stacked copy of the experts
        and the (shared) buffer of gathered weights."""
        self._expert_cache = None
        self._scratch.buffer = None

    def __getstate__(self) -> dict[str, Any]:
        # deepcopy / pickling: the cache is a copy of parameters, rebuilt on demand.
        state = dict(super().__getstate__())
        state["_expert_cache"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Blocks pickled before dispatch existed ran dense.
        state = {"_dispatch": "dense", "_scratch": _GatherScratch(), **state}
        state["_expert_cache"] = None
        super().__setstate__(state)

    def _routed_experts(self) -> list[SwiGLUExpert]:
        return [self.experts[f"expert_{e}"] for e in range(self.router.num_experts)]

    def _expert_params(self) -> tuple[Tensor, ...]:
        params: list[Tensor] = []
        for e, expert in enumerate(self._routed_experts()):
            up, down = expert.up_proj, expert.down_proj
            if up.bias is None or down.bias is not None:
                raise ValueError(
                    f"experts.expert_{e}: expected an up projection with bias and a down "
                    "projection without (the SwiGLU expert layout) for dispatch='sparse'"
                )
            params += [up.weight, up.bias, down.weight]
        shapes = {
            tuple(tuple(p.shape) for p in params[i : i + 3]) for i in range(0, len(params), 3)
        }
        if len(shapes) != 1:
            raise ValueError(
                f"dispatch='sparse': expected experts of one shape (they are stacked), got "
                f"{sorted(shapes)}"
            )
        return tuple(params)

    def _stack_experts(self, params: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
        # Transposed once here, so the per-call matmuls need no transpose; an exporter can fold
        # stack + transpose of the initializers into one constant. (Stack first: the dynamo
        # exporter names a folded per-weight `w.t()` "t", which collides with an input "t".)
        up_w = torch.stack(list(params[0::3])).transpose(1, 2).contiguous()  # (E, D, 2H)
        up_b = torch.stack(list(params[1::3]))  # (E, 2H)
        down_w = torch.stack(list(params[2::3])).transpose(1, 2).contiguous()  # (E, H, D)
        return up_w, up_b, down_w

    def stacked_experts(self) -> tuple[Tensor, Tensor, Tensor]:
        """The routed experts stacked: up weights (E, D, 2H), up biases (E, 2H), down weights
        (E, H, D) (value columns of the up projection first, then gate; ``H = 4D``).

        Built from the parameters in every call when autograd needs them or while tracing;
        otherwise a copy kept until a parameter changes (storage or in-place version).

        >>> blk = MoDeBlock(8, 2, 0.0, 0.0, num_experts=3)
        >>> [tuple(t.shape) for t in blk.stacked_experts()]
        [(3, 8, 64), (3, 64), (3, 32, 8)]
        """
        params = self._expert_params()
        if _tracing() or (torch.is_grad_enabled() and any(p.requires_grad for p in params)):
            return self._stack_experts(params)
        versions = tuple(p._version for p in params)  # bumped by every in-place update
        cache = self._expert_cache  # one read: another thread may replace it meanwhile
        if not _cache_matches(cache, params, versions):
            self._expert_cache = cache = None  # free the old copy before building the new one
            with torch.no_grad():
                stacked = self._stack_experts(params)
            cache = (tuple(p.detach() for p in params), versions, stacked)
            self._expert_cache = cache
        return cache[2]

    def _moe_dense(self, x: Tensor, weights: Tensor) -> Tensor:
        mixed = torch.zeros_like(x)  # (B, T, D)
        # Index order as upstream; an unselected expert adds exactly 0 * out.
        for e in range(self.router.num_experts):
            expert = self.experts[f"expert_{e}"]
            mixed = mixed + weights[..., e : e + 1] * expert(x)  # (B, T, D)
        return mixed

    def _moe_sparse(self, x: Tensor, idx: Tensor, weights: Tensor) -> Tensor:
        up_w, up_b, down_w = self.stacked_experts()  # (E, D, 2H), (E, 2H), (E, H, D)
        eager = not _tracing() and not torch.is_grad_enabled()
        scratch = self._scratch if eager else None
        if scratch is not None and scratch.lock.acquire(blocking=False):
            try:
                return self._run_sparse(x, idx, weights, (up_w, up_b, down_w), scratch)
            finally:
                scratch.lock.release()
        return self._run_sparse(x, idx, weights, (up_w, up_b, down_w), None)

    def _run_sparse(
        self,
        x: Tensor,
        idx: Tensor,
        weights: Tensor,
        stacked: tuple[Tensor, Tensor, Tensor],
        scratch: _GatherScratch | None,
    ) -> Tensor:
        up_w, up_b, down_w = stacked  # (E, D, 2H), (E, 2H), (E, H, D)
        b, _, d = x.shape
        r, k = idx.shape[1], idx.shape[2]  # r = 1 (one decision per sample) or T (per token)
        g = b * r  # routing groups
        w = weights.gather(-1, idx).reshape(g, k, 1, 1)  # (G, k, 1, 1): the chosen weights
        flat = idx.reshape(-1)  # (G * k,): expert of each (group, slot)
        xs = x.reshape(g, 1, -1, d)  # (G, 1, T/r, D): a group's tokens share its experts
        wu = _gather_rows(up_w, flat, scratch).reshape(g, k, d, -1)  # (G, k, D, 2H)
        bu = up_b.index_select(0, flat).reshape(g, k, 1, -1)  # (G, k, 1, 2H)
        value, gate = (torch.matmul(xs, wu) + bu).chunk(2, dim=-1)  # 2 x (G, k, T/r, H)
        h = value * F.silu(gate)  # (G, k, T/r, H)
        dropout = self.experts["expert_0"].mlp[1]
        if isinstance(dropout, nn.Dropout):
            h = F.dropout(h, dropout.p, self.training)
        # The up copy is no longer read: the scratch buffer now takes the down weights.
        wd = _gather_rows(down_w, flat, scratch).reshape(g, k, h.shape[-1], d)  # (G, k, H, D)
        y = (torch.matmul(h, wd) * w).sum(dim=1)  # (G, T/r, D): weighted sum over the k slots
        return y.reshape(x.shape)  # (B, T, D)

    def router_probs(self, c: Tensor) -> Tensor:
        """Router probabilities (B, E) for block conditions ``c`` (B, D) or (B, 1, D).

        Only for ``cond_router`` blocks: a token router's decision needs the tokens.
        """
        if not self.cond_router:
            raise ValueError(
                "router_probs: this block routes on its tokens (cond_router=False), not on the "
                "condition; run the model and read last_router_probs instead"
            )
        if c.ndim == 3:
            c = c[:, 0]
        return self.router.probs(c)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x) + c)  # (B, T, D); c (B, 1, D) broadcast over tokens
        x = self.ln_2(x)  # (B, T, D): the stream itself is normalised
        per_token = self.training or not self.cond_router
        if self.cond_router:
            probs = self.router.probs(c)  # (B, 1, E)
            if self.training:
                # Upstream repeats c over the tokens and samples experts per token.
                probs = probs.expand(-1, x.shape[1], -1)  # (B, T, E)
        else:
            probs = self.router.probs(x)  # (B, T, E): upstream's token router
        idx, weights = self.router.select(probs)  # (B, 1|T, k), (B, 1|T, E)
        if not _tracing():
            self.last_topk_indices = (idx if per_token else idx[:, 0]).detach()
            self.last_router_probs = (probs if per_token else probs[:, 0]).detach()
            self.last_expert_weights = (weights if per_token else weights[:, 0]).detach()
        if self._dispatch == "sparse":
            mixed = self._moe_sparse(x, idx, weights)  # (B, T, D)
        else:
            mixed = self._moe_dense(x, weights)  # (B, T, D)
        if self.use_shared_expert:
            mixed = mixed + self.shared_mlp(x)  # always on, weight 1 (after the routed ones)
        return x + mixed


@records_init_kwargs  # kept for Adapter.model_spec (self-describing saves)
class MoDeDiT(nn.Module):
    """The MoDE denoising transformer (inner network of :class:`GCDenoiser`).

    Arguments are upstream's, with upstream's defaults. Options upstream has but this module
    does not implement raise ``NotImplementedError`` naming the field: ``use_proprio=True``,
    ``use_custom_attn_mask=True``, ``goal_conditioned=False``, ``linear_output=False`` and
    ``causal=False`` (upstream stores ``causal`` but always uses causal attention). The routing
    options ``cond_router``, ``use_goal_in_routing`` and ``use_shared_expert`` are modelled (see
    the module doc); ``use_goal_in_routing=True`` needs ``goal_seq_len == 1`` (upstream adds the
    goal embedding to every token's condition and fails on broadcasting otherwise).
    ``init_style`` is accepted (``default``/``olmoe``/``switch_t``) and, as upstream, does not
    change the initialisation (upstream never applies its ``_init_weights``). ``device`` is
    recorded only; parameters are created on the current default device. ``state_dim`` only
    matters with ``use_proprio``. ``dispatch`` (ours, not upstream's): ``"dense"`` (default) or
    ``"sparse"`` top-k expert dispatch in every block (:class:`MoDeBlock`; same parameters and
    ``state_dict``; switch later with :meth:`set_dispatch`).

    Call: ``model(states, actions, goals, sigma, uncond=False)`` with
    ``states = {"state_images": (B, N_obs, obs_dim)}``, ``actions`` (B, action_seq_len,
    action_dim) (already scaled by c_in), ``goals`` (B, goal_seq_len, goal_dim) or
    (B, goal_dim), ``sigma`` (B,) or 0-d, > 0. Returns (B, action_seq_len, action_dim).

    Training mode: goal elements are zeroed with probability ``goal_drop`` (as upstream),
    dropout is on, and experts are sampled per token (see :class:`NoiseRouter`).

    >>> m = MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True, action_dim=3,
    ...     embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=4,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3).eval()
    >>> m.router_probs(torch.tensor([0.01, 1.0, 80.0])).shape  # (blocks, B, experts)
    torch.Size([2, 3, 4])
    """

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        device: str | torch.device,
        goal_conditioned: bool,
        action_dim: int,
        embed_dim: int,
        embed_pdrob: float,
        attn_pdrop: float,
        n_layers: int,
        n_heads: int,
        goal_seq_len: int,
        obs_seq_len: int,
        action_seq_len: int,
        state_dim: int,
        mlp_pdrop: float = 0.1,
        goal_drop: float = 0.1,
        linear_output: bool = True,
        use_proprio: bool = False,
        cond_router: bool = True,
        num_experts: int = 4,
        top_k: int = 2,
        router_normalize: bool = True,
        use_goal_in_routing: bool = False,
        use_argmax: bool = False,
        causal: bool = True,
        use_shared_expert: bool = False,
        use_noise_token_as_input: bool = True,
        use_custom_attn_mask: bool = False,
        init_style: str = "default",
        dispatch: str = "dense",
    ) -> None:
        super().__init__()
        check_dispatch(dispatch)
        unsupported = {
            "use_proprio": (use_proprio, True),
            "use_custom_attn_mask": (use_custom_attn_mask, True),
            "goal_conditioned": (goal_conditioned, False),
            "linear_output": (linear_output, False),
            "causal": (causal, False),
        }
        for name, (value, bad) in unsupported.items():
            if bool(value) == bad:
                raise NotImplementedError(
                    f"MoDeDiT: {name}={value!r} is not implemented (only {name}={not bad})"
                )
        if init_style not in _INIT_STYLES:
            raise ValueError(f"init_style: expected one of {_INIT_STYLES}, got {init_style!r}")
        for name, value in (
            ("goal_seq_len", goal_seq_len),
            ("obs_seq_len", obs_seq_len),
            ("action_seq_len", action_seq_len),
            ("n_layers", n_layers),
        ):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        if use_goal_in_routing and goal_seq_len != 1:
            raise ValueError(
                "use_goal_in_routing=True: expected goal_seq_len == 1 (the goal embedding is "
                f"added to the (B, 1, D) block condition), got goal_seq_len={goal_seq_len}"
            )

        self.device = device
        self.obs_dim = obs_dim
        self.goal_dim = goal_dim
        self.action_dim = action_dim
        self.embed_dim = embed_dim
        self.state_dim = state_dim
        self.goal_seq_len = goal_seq_len
        self.obs_seq_len = obs_seq_len
        self.action_seq_len = action_seq_len
        self.num_experts = num_experts
        self.top_k = top_k
        self.cond_mask_prob = goal_drop
        self.use_noise_token_as_input = use_noise_token_as_input
        self.init_style = init_style
        self.cond_router = cond_router
        self.use_goal_in_routing = use_goal_in_routing
        self.use_shared_expert = use_shared_expert

        # Registration order fixes the state_dict order (own parameter pos_emb comes first).
        self.sigma_emb = nn.Linear(1, embed_dim)
        self.sigma_linear = nn.Linear(embed_dim, embed_dim, bias=False)
        self.tok_emb = nn.Linear(obs_dim, embed_dim, bias=False)
        # Never used in the forward; kept so that upstream checkpoints load strictly.
        self.gripper_embed = nn.Linear(obs_dim, embed_dim, bias=False)
        self.goal_emb = nn.Linear(goal_dim, embed_dim, bias=False)
        self.action_emb = nn.Linear(action_dim, embed_dim, bias=False)
        seq_size = goal_seq_len + obs_seq_len - 1 + action_seq_len
        self.pos_emb = nn.Parameter(torch.zeros(1, seq_size, embed_dim))
        self.drop = nn.Dropout(embed_pdrob)
        self.blocks = nn.ModuleList(
            MoDeBlock(
                embed_dim,
                n_heads,
                attn_pdrop,
                mlp_pdrop,
                num_experts=num_experts,
                top_k=top_k,
                router_normalize=router_normalize,
                use_argmax=use_argmax,
                cond_router=cond_router,
                use_shared_expert=use_shared_expert,
                dispatch=dispatch,
            )
            for _ in range(n_layers)
        )
        scratch = _GatherScratch()  # the blocks run in turn: one gather buffer for all
        for block in self.blocks:
            block._scratch = scratch
        self._dispatch = dispatch
        self.ln = RMSNorm(embed_dim, eps=1e-6)
        self.out = nn.Linear(embed_dim, action_dim)

    @property
    def dispatch(self) -> str:
        """The blocks' expert dispatch, ``"dense"`` or ``"sparse"``; assigning it is
        :meth:`set_dispatch`."""
        return self._dispatch

    @dispatch.setter
    def dispatch(self, value: str) -> None:
        self.set_dispatch(value)

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__({"_dispatch": "dense", **state})  # pickled before dispatch: dense

    def set_dispatch(self, dispatch: str) -> MoDeDiT:
        """Switch every block to ``"dense"`` or ``"sparse"`` expert dispatch (see
        :class:`MoDeBlock`); returns the model. Parameters and ``state_dict`` are unchanged;
        the recorded constructor arguments (what a self-describing save stores) follow.

        >>> m = MoDeDiT(obs_dim=4, goal_dim=4, device="cpu", goal_conditioned=True, action_dim=2,
        ...     embed_dim=16, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=2,
        ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=3, state_dim=2)
        >>> [b.dispatch for b in m.set_dispatch("sparse").blocks]
        ['sparse', 'sparse']
        """
        check_dispatch(dispatch)
        for block in self.blocks:
            block.dispatch = dispatch
        self._dispatch = dispatch
        saved = vars(self).get(_INIT_KWARGS_ATTR)
        if isinstance(saved, tuple) and isinstance(saved[1], dict) and "dispatch" in saved[1]:
            saved[1]["dispatch"] = dispatch
        return self

    def clear_dispatch_cache(self) -> None:
        """Free what eager sparse dispatch keeps between calls (see :class:`MoDeBlock`).

        >>> m = MoDeDiT(obs_dim=4, goal_dim=4, device="cpu", goal_conditioned=True, action_dim=2,
        ...     embed_dim=16, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=1, n_heads=2,
        ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=3, state_dim=2, dispatch="sparse")
        >>> m.clear_dispatch_cache()
        """
        for block in self.blocks:
            block.clear_dispatch_cache()

    # ---- inputs -------------------------------------------------------------------------
    def validate_inputs(self, states: Any, actions: Tensor, goals: Tensor, sigma: Tensor) -> None:
        """Raise ``ValueError``/``TypeError`` naming the bad argument, expected and received."""
        if not isinstance(states, Mapping):
            raise TypeError(
                f"state: expected a dict with 'state_images', got {type(states).__name__}"
            )
        if "state_images" not in states:
            raise ValueError(
                f"state['state_images']: missing (expected a (B, N_obs, {self.obs_dim}) tensor); "
                f"got keys {sorted(map(str, states))}"
            )
        imgs = states["state_images"]
        _check_tensor("actions", actions, (None, self.action_seq_len, self.action_dim))
        b = actions.shape[0]
        _check_tensor("state['state_images']", imgs, (b, None, self.obs_dim))
        if goals.ndim == 2 and self.goal_seq_len == 1:
            _check_tensor("goals", goals, (b, self.goal_dim))
        else:
            _check_tensor("goals", goals, (b, self.goal_seq_len, self.goal_dim))
        _check_sigma(sigma, b)

    # ---- embeddings / routing -----------------------------------------------------------
    def sigma_embedding(self, sigma: Tensor) -> Tensor:
        """The noise embedding ``c`` (B, 1, D) from ``log(sigma) / 4``; sigma (B,) or 0-d."""
        s = sigma.reshape(-1, 1).to(self.pos_emb.dtype).log() / 4  # (B, 1)
        return self.sigma_linear(self.sigma_emb(s)).unsqueeze(1)  # (B, 1, D)

    def routing_condition(self, sigma: Tensor, goals: Tensor | None = None) -> Tensor:
        """The blocks' condition ``c`` (B, 1, D): the noise embedding, plus ``goal_emb(goals)``
        with ``use_goal_in_routing`` (then ``goals`` (B, goal_dim) or (B, 1, goal_dim) is
        required; eval semantics: no goal dropout)."""
        c = self.sigma_embedding(sigma)  # (B, 1, D)
        if not self.use_goal_in_routing:
            return c
        if goals is None:
            raise ValueError(
                "goals: required with use_goal_in_routing=True (the routers read the goal)"
            )
        if goals.ndim == 2:
            goals = goals.unsqueeze(1)  # (B, 1, goal_dim)
        return c + self.goal_emb(goals)  # (B, 1, D)

    def router_probs(self, sigma: Tensor, goals: Tensor | None = None) -> Tensor:
        """Router probabilities per block for noise levels ``sigma`` (B,): (n_blocks, B, E).

        Cheap: the routers read only the block condition, so no block is run. Iterates the
        current ``blocks`` (a pruned list gives fewer rows). ``E`` is the routed experts (the
        shared one is not scored). Raises for ``cond_router=False`` (token routing).
        """
        c = self.routing_condition(sigma, goals)  # (B, 1, D)
        return torch.stack([blk.router_probs(c) for blk in self.blocks])  # (L, B, E)

    @property
    def routed_top_k(self) -> int:
        """Experts the router picks per token: ``top_k``, less one with a shared expert."""
        return self.top_k - int(self.use_shared_expert)

    def expert_routing(self, sigma: Tensor, goals: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Eval-mode (top-k) routing for ``sigma`` (B,): indices and normalised weights (L, B, k).

        Indices are highest-probability first; the weights are the chosen probabilities
        renormalised (if ``router_normalize``), i.e. what the eval forward uses. ``k`` is
        :attr:`routed_top_k`.
        """
        probs = self.router_probs(sigma, goals)  # (L, B, E)
        idx = probs.topk(self.routed_top_k, dim=-1).indices  # (L, B, k)
        w = probs.gather(-1, idx)  # (L, B, k)
        if self.blocks and self.blocks[0].router.normalize:
            w = w / w.sum(dim=-1, keepdim=True)
        return idx, w

    def expert_selection_frequency(self, sigmas: Tensor, goals: Tensor | None = None) -> Tensor:
        """Fraction of the noise levels ``sigmas`` (S,) for which each routed expert is chosen:
        (L, E).

        Eval-mode top-k; rows sum to :attr:`routed_top_k`. Useful to weight expert matrices
        over a sampler's sigma schedule.
        """
        idx, _ = self.expert_routing(sigmas, goals)  # (L, S, k)
        n_routed = self.num_experts - int(self.use_shared_expert)
        hot = torch.zeros(*idx.shape[:2], n_routed, device=idx.device)  # (L, S, E)
        hot.scatter_(-1, idx, 1.0)
        return hot.mean(dim=1)  # (L, E)

    def _mask_goals(self, goals: Tensor) -> Tensor:
        # Training-time goal dropout as upstream: each element zeroed independently.
        if self.training and self.cond_mask_prob > 0.0:
            keep = torch.bernoulli(torch.full_like(goals, 1.0 - self.cond_mask_prob))
            return goals * keep
        return goals

    # ---- forward ------------------------------------------------------------------------
    def forward(
        self,
        states: Mapping[str, Tensor],
        actions: Tensor,
        goals: Tensor,
        sigma: Tensor,
        uncond: bool = False,
    ) -> Tensor:
        self.validate_inputs(states, actions, goals, sigma)
        b = actions.shape[0]
        g, a = self.goal_seq_len, self.action_seq_len
        if sigma.ndim == 0:
            sigma = sigma.expand(b)  # one noise level for the whole batch
        c = self.sigma_embedding(sigma)  # (B, 1, D): noise token and router/attention condition

        if goals.ndim == 2:
            goals = goals.unsqueeze(1)  # (B, 1, goal_dim)
        goals = self._mask_goals(goals)
        if uncond:
            goals = torch.zeros_like(goals)  # classifier-free guidance: null goal

        state_embed = self.tok_emb(states["state_images"])  # (B, N_obs, D)
        goal_embed = self.goal_emb(goals)  # (B, G, D)
        action_embed = self.action_emb(actions)  # (B, A, D)

        # Positions: goal 0..G-1, all state tokens G, actions G..G+A-1 (first action shares
        # the state position); the noise token has none.
        pos = self.pos_emb[:, : g + a]  # (1, G+A, D)
        goal_x = self.drop(goal_embed + pos[:, :g])  # (B, G, D)
        state_x = self.drop(state_embed + pos[:, g : g + 1])  # (B, N_obs, D)
        action_x = self.drop(action_embed + pos[:, g:])  # (B, A, D)
        parts = [goal_x, state_x, action_x]
        if self.use_noise_token_as_input:
            parts.insert(0, c)
        x = torch.cat(parts, dim=1)  # (B, T, D), T = 1 + G + N_obs + A

        cond = c
        if self.use_goal_in_routing:
            # Upstream adds the (masked) goal embedding, without position, to the condition of
            # every block: router input and attention input alike.
            cond = c + goal_embed  # (B, 1, D)
        # Iterate the list itself: pruning replaces it with a shorter one.
        for block in self.blocks:
            x = block(x, cond)  # (B, T, D)
        x = self.ln(x)  # (B, T, D)
        return self.out(x[:, -a:])  # (B, A, action_dim)


class GCDenoiser(nn.Module):
    """EDM (Karras et al. 2022) preconditioning around an inner denoiser such as :class:`MoDeDiT`.

    ``out = inner(state, action * c_in, goal, sigma) * c_out + action * c_skip`` with
    ``c_skip = sd^2/(sigma^2+sd^2)``, ``c_out = sigma*sd/sqrt(sigma^2+sd^2)``,
    ``c_in = 1/sqrt(sigma^2+sd^2)`` (sd = ``sigma_data``), broadcast as (B, 1, 1). The inner
    network gets the raw sigma. No parameters of its own (keys are ``inner_model.*``).

    Note: upstream's default ``sigma_data`` is 1.0; MoDE's config (and this default) uses 0.5.

    Same name and EDM math as :class:`policyprune.adapters.mdtv.model.GCDenoiser` (upstream
    calls both ``GCDenoiser``), but one plain forward: no encode / decode split and no
    ``uncond`` path; extra keyword arguments go to the inner model unchanged.

    >>> GCDenoiser(nn.Identity()).get_scalings(torch.tensor([0.5]))[0]
    tensor([0.5000])
    """

    def __init__(self, inner_model: nn.Module, sigma_data: float = 0.5) -> None:
        super().__init__()
        if not isinstance(inner_model, nn.Module):
            raise TypeError(f"inner_model: expected an nn.Module, got {type(inner_model).__name__}")
        self.inner_model = inner_model
        self.sigma_data = sigma_data

    def get_scalings(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(c_skip, c_out, c_in)``, each shaped like ``sigma``."""
        sd = self.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2) ** 0.5
        c_in = 1 / (sigma**2 + sd**2) ** 0.5
        return c_skip, c_out, c_in

    def forward(
        self,
        state: Mapping[str, Tensor],
        action: Tensor,
        goal: Tensor,
        sigma: Tensor,
        **kwargs: Any,
    ) -> Tensor:
        validate = getattr(self.inner_model, "validate_inputs", None)
        if validate is not None:
            validate(state, action, goal, sigma)
        else:
            _check_sigma(sigma, action.shape[0])
        # (B,) -> (B, 1, 1); a 0-d sigma becomes (1, 1, 1) and broadcasts.
        c_skip, c_out, c_in = (_append_dims(s, action.ndim) for s in self.get_scalings(sigma))
        inner_out = self.inner_model(state, action * c_in, goal, sigma, **kwargs)  # (B, A, a)
        return inner_out * c_out + action * c_skip


# ---- helpers ----------------------------------------------------------------------------
def _append_dims(x: Tensor, ndim: int) -> Tensor:
    return x.reshape(x.shape + (1,) * (ndim - x.ndim))


def _check_tensor(name: str, t: Any, expected: tuple[int | None, ...]) -> None:
    """Shape check; ``None`` in ``expected`` accepts any size."""
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a tensor, got {type(t).__name__}")
    shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
    if t.ndim != len(expected) or any(e is not None and s != e for s, e in zip(t.shape, expected)):
        raise ValueError(f"{name}: expected shape {shown}, got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {t.dtype}")


def _check_sigma(sigma: Any, batch: int) -> None:
    if not isinstance(sigma, Tensor):
        raise TypeError(
            f"sigma: expected a tensor of shape ({batch},) or (), got {type(sigma).__name__}"
        )
    if sigma.ndim != 0 and tuple(sigma.shape) != (batch,):
        raise ValueError(f"sigma: expected shape ({batch},) or (), got {tuple(sigma.shape)}")
    if not sigma.is_floating_point():
        raise TypeError(f"sigma: expected a floating-point noise level, got {sigma.dtype}")
    # A value check needs the data, so it is skipped while tracing/exporting.
    if not _tracing() and sigma.device.type != "meta" and not bool((sigma > 0).all()):
        raise ValueError(
            f"sigma: expected every noise level > 0 (log(sigma) is embedded), got "
            f"min {sigma.min().item():.4g}"
        )
