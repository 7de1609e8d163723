"""The MoDE adapter: the EDM ``GCDenoiser`` around a ``MoDeDiT``, ours or upstream's.

Matching is structural: the policy holds an ``inner_model`` whose ``blocks`` is an
``nn.ModuleList`` / ``nn.Sequential`` of blocks with attention ``attn.query/key/value``, a
``router`` and ``experts`` (``expert_0 .. expert_{E-1}``, each a SwiGLU MLP: up projection
``mlp.0.project`` (8D, D), down projection ``mlp.2`` (D, 4D)), and the noise embedding
``sigma_emb`` / ``sigma_linear``. An instance of intuitive-robots/MoDE_Diffusion_Policy's classes
matches without importing that project.

One block group, ``blocks`` (``inner_model.blocks``, 12 at the CALVIN config), ``block(x, c)``.

Identity: a bypassed block returns ``x``, its residual-stream input, unchanged. A MoDE block
normalises the stream itself (``h = ln_2(x + attn)``, then ``h + moe(h)``), so dropping a block
also drops that normalisation: the next block gets the incoming stream at its old scale, not
``ln_2(x)``. That is what physically removing the block does, so the gated model in eval mode
equals the finalized one.

Scored matrices (higher = more important):
    ``attn.query``, ``attn.key``, ``attn.value``                    weight 1;
    ``experts.expert_{e}.up_proj.value`` (4D, D)  rows [:4D] of the up projection,
    ``experts.expert_{e}.up_proj.gate``  (4D, D)  rows [4D:],
    ``experts.expert_{e}.down_proj``     (D, 4D)                    weight ``f_e / top_k``.

The up projection is scored as its two halves, as packed q/k/v are sliced apart: the value and the
gate are two different linear maps (``value * silu(gate)``), and an SVD over the stacked matrix
would mix their spectra. ``f_e`` is the fraction of a fixed exponential grid of 100 noise levels
in [0.001, 80] (MoDE's sampling range) at which the block's router selects expert ``e``
(eval-mode top-k, the sampler's routing). The ``f_e / top_k`` sum to 1 over the experts, so the
experts of a block weigh as much as one dense MLP would, and an expert the router never picks adds
nothing. Routing depends on sigma only, so these weights are data-free like the SVD score.

Upstream's routing options (read off the modules: ``block.cond_router``,
``inner_model.use_goal_in_routing``, ``block.shared_mlp``):

- ``use_shared_expert=True``: the router scores ``num_experts - 1`` experts and picks
  ``top_k - 1`` (:meth:`MoDEAdapter.top_k` is the router's ``top_k``, not the model's); the
  always-on ``shared_mlp`` is scored too, as ``shared_mlp.up_proj.value/gate`` and
  ``shared_mlp.down_proj`` with weight 1.
- ``cond_router=False`` (routers read the tokens) or ``use_goal_in_routing=True`` (routers read
  the goal): routing depends on the data, so no data-free frequency exists; every routed expert
  then gets ``f_e = top_k / E`` (weights ``1 / E``: the experts together still weigh one MLP).

Conditioning: ``{"state_images": (B, 2, obs_dim), "goal": (B, goal_seq_len, goal_dim)}`` (static
camera token then gripper camera token, as CALVIN); the time is the raw EDM ``sigma`` (B,), > 0;
the output is the wrapper's denoised action. MoDE has no sigma-independent encoder: the router
and every block read the noise embedding, so :meth:`Adapter.prepare_condition` is the identity.

Example:
    >>> import torch
    >>> from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
    >>> inner = MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True,
    ...     action_dim=3, embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=4,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3)
    >>> policy = GCDenoiser(inner).eval()
    >>> adapter = MoDEAdapter()
    >>> [(g.name, len(g)) for g in adapter.block_groups(policy)]
    [('blocks', 2)]
    >>> sorted(adapter.score_matrices(policy, adapter.block_groups(policy)[0].blocks[0]))[:4]
    ['attn.key', 'attn.query', 'attn.value', 'experts.expert_0.down_proj']
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from policyprune.adapter import (
    Adapter,
    Block,
    BlockGroup,
    Conditioning,
    DenoiserInputs,
    as_time_tensor,
    check_tensor_entries,
    get_submodule,
)

from .model import MoDeDiT

SIGMA_MIN, SIGMA_MAX = 0.001, 80.0  # MoDE's EDM noise range
ROUTING_GRID_POINTS = 100
N_STATE_TOKENS = 2  # static camera, gripper camera
ATTN = ("query", "key", "value")
CONTAINER = "inner_model.blocks"
DEPTH_ATTRS = ("n_layers", "num_layers")


class ExportUnsupported(RuntimeError):
    """An upstream MoDE reached ``torch.export``; the message says how to convert it."""


def routing_sigmas(points: int = ROUTING_GRID_POINTS, dtype: torch.dtype = torch.float32) -> Tensor:
    """The fixed exponential sigma grid (points,) in [0.001, 80] the expert weights use.

    >>> s = routing_sigmas(3); [round(float(v), 4) for v in (s[0], s[-1])]
    [0.001, 80.0]
    """
    grid = torch.linspace(math.log(SIGMA_MIN), math.log(SIGMA_MAX), points, dtype=torch.float64)
    return grid.exp().to(dtype)


def _linear(module: Any, name: str) -> nn.Linear | None:
    sub = getattr(module, name, None)
    return sub if isinstance(sub, nn.Linear) else None


def expert_projections(expert: nn.Module) -> tuple[nn.Linear, nn.Linear]:
    """``(up (2H, D), down (D, H))`` of one SwiGLU expert, ours (``up_proj``/``down_proj``)
    or by upstream's layout (``mlp.0.project``, ``mlp.2``)."""
    up, down = getattr(expert, "up_proj", None), getattr(expert, "down_proj", None)
    if not (isinstance(up, nn.Linear) and isinstance(down, nn.Linear)):
        mlp = getattr(expert, "mlp", None)
        if not isinstance(mlp, nn.Sequential) or len(mlp) < 3:
            raise ValueError(
                f"expert {type(expert).__name__}: expected `up_proj`/`down_proj` or an "
                "`mlp` Sequential [SwiGLU(project), Dropout, Linear]"
            )
        up, down = _linear(mlp[0], "project"), mlp[2]
        if up is None or not isinstance(down, nn.Linear):
            raise ValueError(
                f"expert {type(expert).__name__}: expected `mlp.0.project` and `mlp.2` nn.Linear"
            )
    if up.out_features % 2 or up.out_features // 2 != down.in_features:
        raise ValueError(
            f"expert {type(expert).__name__}: up projection {tuple(up.weight.shape)} is not "
            f"(2H, D) with H = the down projection's {down.in_features} inputs"
        )
    return up, down


def _experts(block: nn.Module) -> list[nn.Module]:
    experts = getattr(block, "experts", None)
    if isinstance(experts, nn.ModuleDict):
        names = [f"expert_{e}" for e in range(len(experts))]
        if sorted(names) != sorted(experts.keys()):
            raise ValueError(
                f"experts: expected keys {names} (router column e is `expert_e`), "
                f"got {list(experts.keys())}"
            )
        return [experts[n] for n in names]
    if isinstance(experts, nn.ModuleList):
        return list(experts)
    raise ValueError(f"block {type(block).__name__}: no `experts` ModuleDict/ModuleList")


def shared_expert(block: nn.Module) -> nn.Module | None:
    """The block's always-on ``shared_mlp`` (upstream's ``use_shared_expert``), else None."""
    shared = getattr(block, "shared_mlp", None)
    if isinstance(shared, nn.Module) and getattr(block, "use_shared_expert", True):
        return shared
    return None


def routing_reads_data(policy: nn.Module, block: nn.Module) -> str | None:
    """Why ``block``'s routing depends on more than sigma (tokens, goal), or None.

    >>> from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
    >>> m = GCDenoiser(MoDeDiT(obs_dim=4, goal_dim=4, device="cpu", goal_conditioned=True,
    ...     action_dim=2, embed_dim=16, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=1, n_heads=2,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=3, state_dim=2, cond_router=False))
    >>> routing_reads_data(m, m.inner_model.blocks[0])
    'cond_router=False (the router reads the tokens)'
    """
    if not getattr(block, "cond_router", True):
        return "cond_router=False (the router reads the tokens)"
    router = getattr(block, "router", None)
    if not getattr(router, "router_context_cond_only", True):
        return "router_context_cond_only=False (the router reads tokens and condition)"
    if getattr(policy.inner_model, "use_goal_in_routing", False):
        return "use_goal_in_routing=True (the router reads the goal)"
    return None


def _block_problem(block: nn.Module) -> str | None:
    for name in ATTN:
        if _linear(getattr(block, "attn", None), name) is None:
            return f"its blocks have no `attn.{name}` nn.Linear"
    if not isinstance(getattr(block, "router", None), nn.Module):
        return "its blocks have no `router`"
    try:
        experts = _experts(block)
        if not experts:
            return "its blocks have no experts"
        for expert in experts:
            expert_projections(expert)
    except ValueError as err:
        return f"its blocks' experts do not fit: {err}"
    return None


class MoDEAdapter(Adapter):
    """Adapter for MoDE (EDM ``GCDenoiser`` around ``MoDeDiT``); see the module doc."""

    name = "mode"
    time_kind = "sigma"

    # ---- (a) discovery ---------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        inner = getattr(policy, "inner_model", None)
        if not isinstance(inner, nn.Module):
            return "no `inner_model` module (the EDM GCDenoiser wrapper)"
        blocks = getattr(inner, "blocks", None)
        if not isinstance(blocks, (nn.ModuleList, nn.Sequential)) or not len(blocks):
            return f"no non-empty `{CONTAINER}` nn.ModuleList/nn.Sequential"
        for block in blocks:
            why = _block_problem(block)
            if why is not None:
                return f"`{CONTAINER}`: {why}"
        for attr in ("sigma_emb", "sigma_linear", "tok_emb", "goal_emb", "action_emb"):
            if _linear(inner, attr) is None:
                return f"no `inner_model.{attr}` nn.Linear"
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        blocks = get_submodule(policy, CONTAINER)
        return [
            BlockGroup(
                "blocks", CONTAINER, tuple(Block(f"{CONTAINER}.{i}", i) for i in range(len(blocks)))
            )
        ]

    # ---- (b) what scores read --------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        layer = get_submodule(policy, block.path)
        out = {f"attn.{p}": getattr(layer.attn, p).weight for p in ATTN}  # 3 x (D, D)
        for e, expert in enumerate(_experts(layer)):
            up, down = expert_projections(expert)
            value, gate = up.weight.chunk(2, dim=0)  # 2 x (4D, D)
            out[f"experts.expert_{e}.up_proj.value"] = value
            out[f"experts.expert_{e}.up_proj.gate"] = gate
            out[f"experts.expert_{e}.down_proj"] = down.weight  # (D, 4D)
        shared = shared_expert(layer)
        if shared is not None:
            up, down = expert_projections(shared)
            value, gate = up.weight.chunk(2, dim=0)  # 2 x (4D, D)
            out["shared_mlp.up_proj.value"] = value
            out["shared_mlp.up_proj.gate"] = gate
            out["shared_mlp.down_proj"] = down.weight  # (D, 4D)
        return out

    def top_k(self, policy: nn.Module) -> int:
        """Routed experts each token uses: the first router's ``top_k`` (with a shared expert
        that is the model's ``top_k - 1``), else ``inner_model.top_k`` less the shared one."""
        inner = policy.inner_model
        k = getattr(get_submodule(policy, f"{CONTAINER}.0.router"), "top_k", None)
        if not isinstance(k, int):
            k = getattr(inner, "top_k", None)
            if isinstance(k, int) and getattr(inner, "use_shared_expert", False):
                k -= 1
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"{type(inner).__name__}: no int `top_k` (experts per token)")
        return k

    def noise_embedding(self, policy: nn.Module, sigmas: Tensor) -> Tensor:
        """The routers' input ``sigma_linear(sigma_emb(log(sigma) / 4))``: (S,) -> (S, D)."""
        inner = policy.inner_model
        weight = inner.sigma_emb.weight
        s = sigmas.to(weight.device, weight.dtype)
        return inner.sigma_linear(inner.sigma_emb(s.log()[:, None] / 4))  # (S, D)

    def block_selection_frequency(
        self, policy: nn.Module, index: int, sigmas: Tensor | None = None
    ) -> Tensor:
        """Fraction of ``sigmas`` (default: :func:`routing_sigmas`) at which block ``index``'s
        router picks each expert, eval-mode top-k: (E,), summing to ``top_k``.

        Computed from the modules (router logits' top-k: softmax and a positive temperature
        keep the order), so upstream instances work; equals a row of
        ``MoDeDiT.expert_selection_frequency``. Routing that reads tokens or the goal
        (:func:`routing_reads_data`) gives ``top_k / E`` for every expert.
        """
        sigmas = routing_sigmas() if sigmas is None else sigmas
        block = get_submodule(policy, f"{CONTAINER}.{index}")
        k = self.top_k(policy)
        if routing_reads_data(policy, block) is not None:
            # No data-free routing: every routed expert equally likely (see the module doc).
            n = len(_experts(block))
            return torch.full((n,), k / n)
        with torch.no_grad():
            logits = block.router.router(self.noise_embedding(policy, sigmas))  # (S, E)
            top = logits.topk(k, dim=-1).indices  # (S, k)
            hot = torch.zeros_like(logits).scatter_(-1, top, 1.0)  # (S, E)
        return hot.mean(dim=0).float()  # (E,)

    def selection_frequency(self, policy: nn.Module, sigmas: Tensor | None = None) -> Tensor:
        """:meth:`block_selection_frequency` of every block: (n_blocks, E)."""
        n = len(get_submodule(policy, CONTAINER))
        return torch.stack([self.block_selection_frequency(policy, i, sigmas) for i in range(n)])

    def active_parameters(self, policy: nn.Module) -> int:
        """Parameters one eval-mode denoiser call reads when only the ``top_k`` routed experts
        run: all of ``policy``'s parameters (shared ones once) less ``E - k`` routed experts per
        block (``E``, ``k``: the router's; an always-on ``shared_mlp`` counts) and less ``inner_model.gripper_embed`` (defined, never called: kept
        so checkpoints load). Experts of a block have equal sizes unless width-pruned; then
        the smallest ones are subtracted (an upper bound over routings).

        (Our forward evaluates every expert densely with exact-zero weights for the unselected
        ones, so a parameter-read count would include them; this is the sparse MoE's count.)
        """
        from policyprune.prune import count_parameters

        k = self.top_k(policy)
        total = count_parameters(policy)
        for block in get_submodule(policy, CONTAINER):
            sizes = sorted(sum(p.numel() for p in e.parameters()) for e in _experts(block))
            total -= sum(sizes[: max(len(sizes) - k, 0)])
        unused = getattr(policy.inner_model, "gripper_embed", None)
        if isinstance(unused, nn.Module):
            total -= sum(p.numel() for p in unused.parameters())
        return int(total)

    def matrix_weights(
        self, policy: nn.Module, block: Block, names: list[str]
    ) -> dict[str, float] | None:
        """Attention 1; expert ``e``'s matrices ``f_e / top_k`` (see the module doc)."""
        freq = self.block_selection_frequency(policy, block.index) / self.top_k(policy)  # (E,)
        weights: dict[str, float] = {}
        for name in names:
            if name.startswith("shared_mlp."):
                weights[name] = 1.0  # always on
            elif name.startswith("experts.expert_"):
                e = int(name.split(".")[1].removeprefix("expert_"))
                weights[name] = float(freq[e])
            else:
                weights[name] = 1.0
        return weights

    # ---- (c) one denoiser call -------------------------------------------------------------
    @staticmethod
    def check_condition(cond: Any) -> None:
        """Raise naming the entry when ``cond`` is not a MoDE conditioning dict."""
        check_tensor_entries(
            cond,
            {"state_images": "(B, 2, obs_dim)", "goal": "(B, goal_seq_len, goal_dim)"},
            "a dict with 'state_images' and 'goal'",
        )

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        self.check_condition(cond)
        if not (isinstance(t, Tensor) and t.ndim == 1):
            t = as_time_tensor(t, sample.shape[0], sample.device).to(sample.dtype)
        args = ({"state_images": cond["state_images"]}, sample, cond["goal"], t)
        if not torch.compiler.is_compiling() or isinstance(policy.inner_model, MoDeDiT):
            return policy(*args)  # (B, A, a)
        try:
            return policy(*args)  # (B, A, a)
        except Exception as err:
            # Upstream's expert dispatch (`if mask.any(): out[mask] += ...`) cannot be traced.
            # Advice first: exporters keep only the first ~300 characters of the root cause.
            first = str(err).splitlines()[0][:80] if str(err) else ""
            raise ExportUnsupported(
                "convert first with `policy = policyprune.adapters.mode.to_reference(policy)` "
                f"(same weights): {type(policy.inner_model).__name__}'s data-dependent expert "
                f"dispatch cannot be traced ({type(err).__name__}: {first})"
            ) from None

    # ---- shapes read off the module, so upstream instances work too ------------------------
    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        inner = policy.inner_model
        return (int(inner.action_seq_len), int(inner.action_emb.in_features))

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        """Gaussian action / states / goal; sigma log-uniform in [0.001, 80]."""
        inner = policy.inner_model
        weight = inner.action_emb.weight
        device, dtype = weight.device, weight.dtype
        goal_len = int(getattr(inner, "goal_seq_len", 1))
        sample = torch.randn(batch, *self.action_shape(policy), generator=generator)
        states = torch.randn(batch, N_STATE_TOKENS, inner.tok_emb.in_features, generator=generator)
        goal = torch.randn(batch, goal_len, inner.goal_emb.in_features, generator=generator)
        u = torch.rand(batch, generator=generator, dtype=torch.float64)
        sigma = torch.exp(math.log(SIGMA_MIN) + u * (math.log(SIGMA_MAX) - math.log(SIGMA_MIN)))
        cond: Conditioning = {
            "state_images": states.to(device, dtype),
            "goal": goal.to(device, dtype),
        }
        return DenoiserInputs(sample.to(device, dtype), sigma.to(device, dtype), cond)

    # ---- (d) physical removal --------------------------------------------------------------
    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """Update ``inner_model.n_layers`` / ``num_layers`` where present. Ours and upstream's
        ``MoDeDiT`` store none (the forward and ``router_probs`` iterate ``blocks``)."""
        inner = policy.inner_model
        for attr in DEPTH_ATTRS:
            if isinstance(getattr(inner, attr, None), int):
                setattr(inner, attr, depth)

    def presets(self) -> dict[str, Callable[..., Any]]:
        """Built-in paper-config models for ``policyprune analyze`` (random weights, stand-ins)."""
        from .presets import PRESETS

        return PRESETS

    def model_spec(
        self, policy: nn.Module, depth: Mapping[str, int] | None = None
    ) -> dict[str, Any] | None:
        """``{"class": "GCDenoiser", "sigma_data": ..., "inner": {"class": "MoDeDiT",
        "kwargs": {...}}}`` for the reference classes (recorded constructor arguments, the
        depth from ``depth``; ``device`` recorded as ``"cpu"``);
        ``None`` for upstream's and other classes.

        >>> from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
        >>> inner = MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True,
        ...     action_dim=3, embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2,
        ...     n_heads=4, goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3)
        >>> spec = MoDEAdapter().model_spec(GCDenoiser(inner))
        >>> spec["class"], spec["inner"]["class"], spec["sigma_data"]
        ('GCDenoiser', 'MoDeDiT', 0.5)
        """
        # absolute imports: the class identity check must see the installed module's class
        from policyprune.adapters._kwargs import edm_wrapped_spec
        from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT

        names = {"blocks": "n_layers"}
        return edm_wrapped_spec(policy, GCDenoiser, MoDeDiT, depth, names, self.name, "cpu")

    def build_model(self, spec: Mapping[str, Any]) -> nn.Module:
        """``GCDenoiser(MoDeDiT(**kwargs), sigma_data)`` (see :meth:`model_spec`)."""
        from policyprune.adapters._kwargs import build_edm_wrapped
        from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT

        return build_edm_wrapped(spec, GCDenoiser, MoDeDiT)
