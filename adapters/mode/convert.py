"""Convert an upstream MoDE module into this package's reference classes, same weights.

Upstream's ``NoiseBlockMoE`` dispatches tokens to experts with data-dependent Python control
flow (``if mask.any(): out[mask] += ...``), which ``torch.export`` (and so ONNX / Core ML
export) cannot trace: it stops with ``GuardOnDataDependentSymNode``. The reference
:class:`~policyprune.adapters.mode.model.MoDeDiT` evaluates the same experts densely with exact
zero weights for the unselected ones, so it computes the same outputs and exports.
:func:`to_reference` reads the constructor arguments off an upstream instance (its attributes
and module shapes), builds the reference model, loads the ``state_dict`` strictly and checks
that both give the same outputs.

Example:
    >>> import torch
    >>> from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
    >>> src = GCDenoiser(MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True,
    ...     action_dim=3, embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=4,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3))
    >>> ref = to_reference(src)
    >>> type(ref.inner_model).__name__, len(ref.inner_model.blocks)
    ('MoDeDiT', 2)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from policyprune.errors import InvalidType, InvalidValue

from .model import GCDenoiser, MoDeDiT

__all__ = ["reference_kwargs", "to_reference"]

#: Max abs difference accepted between the source and the converted model (outputs of order 1).
PARITY_ATOL = 1e-4


def _dropout_p(module: Any, default: float = 0.0) -> float:
    return float(module.p) if isinstance(module, nn.Dropout) else default


def _first_expert(block: nn.Module) -> nn.Module:
    experts = getattr(block, "experts", None)
    if not isinstance(experts, nn.ModuleDict) or "expert_0" not in experts:
        raise InvalidValue(
            "blocks[0].experts", "an nn.ModuleDict with 'expert_0'", type(experts).__name__
        )
    for name, expert in experts.items():
        if not isinstance(getattr(expert, "mlp", None), nn.Sequential):
            raise InvalidValue(
                f"blocks[0].experts.{name}",
                "a SwiGLU expert with an `mlp` Sequential (upstream's identity expert is not "
                "supported)",
                type(expert).__name__,
            )
    return experts["expert_0"]


def reference_kwargs(inner: nn.Module) -> dict[str, Any]:
    """Constructor arguments of :class:`MoDeDiT` that rebuild ``inner`` (upstream's or ours).

    Sizes come from module shapes (``n_layers`` from the current ``blocks``, so a depth-pruned
    model converts to its pruned depth); flags from upstream's attribute names, with upstream's
    defaults where an attribute is absent.

    >>> m = MoDeDiT(obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True, action_dim=3,
    ...     embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=2, n_heads=4,
    ...     goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3, top_k=2)
    >>> kw = reference_kwargs(m); kw["n_layers"], kw["top_k"], kw["obs_seq_len"]
    (2, 2, 1)
    """
    blocks = getattr(inner, "blocks", None)
    if not isinstance(blocks, (nn.ModuleList, nn.Sequential)) or not len(blocks):
        raise InvalidValue("inner_model.blocks", "a non-empty nn.ModuleList", type(blocks).__name__)
    for attr in ("tok_emb", "goal_emb", "action_emb", "sigma_emb"):
        if not isinstance(getattr(inner, attr, None), nn.Linear):
            raise InvalidValue(
                f"inner_model.{attr}",
                "an nn.Linear (a MoDeDiT)",
                type(getattr(inner, attr, None)).__name__,
            )
    pos = getattr(inner, "pos_emb", None)
    if not isinstance(pos, Tensor) or pos.ndim != 3:
        raise InvalidValue("inner_model.pos_emb", "a (1, seq, D) parameter", type(pos).__name__)
    b0 = blocks[0]
    router = getattr(b0, "router", None)
    temperature = float(getattr(router, "temperature", 1.0))
    if temperature != 1.0:
        raise InvalidValue("blocks[0].router.temperature", "1.0", temperature)
    cond_router = bool(getattr(b0, "cond_router", getattr(inner, "cond_router", True)))
    if cond_router and not bool(getattr(router, "router_context_cond_only", True)):
        raise InvalidValue(
            "blocks[0].router.router_context_cond_only",
            "True (the router reads the condition only, as MoDeDiT builds it)",
            False,
        )
    expert = _first_expert(b0)
    goal_seq_len = int(inner.goal_seq_len)
    action_seq_len = int(inner.action_seq_len)
    state_embed = getattr(inner, "state_embed", None)
    return {
        "obs_dim": inner.tok_emb.in_features,
        "goal_dim": inner.goal_emb.in_features,
        "device": "cpu",
        "goal_conditioned": bool(getattr(inner, "goal_conditioned", True)),
        "action_dim": inner.action_emb.in_features,
        "embed_dim": int(pos.shape[-1]),
        "embed_pdrob": _dropout_p(getattr(inner, "drop", None)),
        "attn_pdrop": _dropout_p(getattr(b0.attn, "attn_dropout", None))
        if hasattr(b0.attn, "attn_dropout")
        else float(getattr(b0.attn, "attn_pdrop", 0.0)),
        "n_layers": len(blocks),
        "n_heads": int(b0.attn.n_head),
        "goal_seq_len": goal_seq_len,
        "obs_seq_len": int(pos.shape[1]) - goal_seq_len - action_seq_len + 1,
        "action_seq_len": action_seq_len,
        "state_dim": state_embed.in_features
        if isinstance(state_embed, nn.Linear)
        else int(getattr(inner, "state_dim", inner.tok_emb.in_features)),
        "mlp_pdrop": _dropout_p(expert.mlp[1]) if len(expert.mlp) > 1 else 0.0,
        "goal_drop": float(getattr(inner, "cond_mask_prob", 0.1)),
        "linear_output": bool(getattr(inner, "linear_output", True)),
        "use_proprio": bool(getattr(inner, "use_proprio", False)),
        "cond_router": cond_router,
        "num_experts": int(inner.num_experts),
        "top_k": int(inner.top_k),
        "router_normalize": bool(getattr(router, "normalize", True)),
        "use_goal_in_routing": bool(getattr(inner, "use_goal_in_routing", False)),
        "use_argmax": bool(getattr(router, "use_argmax", False)),
        "causal": bool(getattr(inner, "causal", True)),
        "use_shared_expert": bool(getattr(inner, "use_shared_expert", False)),
        "use_noise_token_as_input": bool(getattr(inner, "use_noise_token_as_input", True)),
        "use_custom_attn_mask": bool(getattr(inner, "use_custom_attn_mask", False)),
        "init_style": str(getattr(inner, "init_style", "default")),
    }


def _max_diff(src: nn.Module, ref: nn.Module, wrapped: bool) -> float:
    from .adapter import MoDEAdapter

    adapter = MoDEAdapter()
    probe = ref if wrapped else GCDenoiser(ref)
    inp = adapter.example_inputs(probe, batch=2, generator=torch.Generator().manual_seed(0))
    state = {"state_images": inp.cond["state_images"]}
    args = (state, inp.sample, inp.cond["goal"], inp.t)
    with torch.no_grad():
        diff = (src(*args) - ref(*args)).abs().max()  # (B, A, a) outputs
    return float(diff)


def to_reference(module: nn.Module, *, check: bool = True) -> nn.Module:
    """The reference twin of an upstream MoDE ``module``: same class shape, same weights.

    ``module`` is the EDM ``GCDenoiser`` (has ``inner_model``; returns our
    :class:`~policyprune.adapters.mode.model.GCDenoiser` with the same ``sigma_data``) or a bare
    ``MoDeDiT`` (returns our :class:`MoDeDiT`). Weights load with ``strict=True`` onto the
    source's device and dtype; the result is in the source's training mode. With ``check``,
    both run in eval mode on two random draws and must agree within :data:`PARITY_ATOL`
    (else :class:`~policyprune.errors.InvalidValue`); the source's mode is restored.

    Use it before exporting an upstream MoDE (``torch.export`` cannot trace upstream's expert
    dispatch). Options the reference class lacks raise ``NotImplementedError`` naming them.

    >>> to_reference(torch.nn.Linear(2, 2))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: inner_model.blocks: expected a non-empty nn.ModuleList, got NoneType
    """
    if not isinstance(module, nn.Module):
        raise InvalidType("module", "an nn.Module (a MoDE policy)", type(module).__name__)
    inner = getattr(module, "inner_model", None)
    wrapped = isinstance(inner, nn.Module)
    inner = inner if wrapped else module
    kwargs = reference_kwargs(inner)
    params = list(module.parameters())
    device = params[0].device if params else torch.device("cpu")
    dtype = params[0].dtype if params else torch.float32
    with torch.device("cpu"):
        ref_inner = MoDeDiT(**kwargs)
    ref: nn.Module = (
        GCDenoiser(ref_inner, sigma_data=float(getattr(module, "sigma_data", 0.5)))
        if wrapped
        else ref_inner
    )
    result = ref.load_state_dict(module.state_dict(), strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise InvalidValue(
            f"{type(module).__name__} state_dict",
            "the keys of the reference MoDeDiT built from its attributes",
            f"missing {result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]}",
        )
    ref.to(device=device, dtype=dtype)
    modes = {m: m.training for m in module.modules()}
    if check:
        try:
            module.eval()
            ref.eval()
            diff = _max_diff(module, ref, wrapped)
        finally:
            for m, training in modes.items():
                m.training = training
        if not diff <= PARITY_ATOL:
            raise InvalidValue(
                "to_reference parity",
                f"max |diff| <= {PARITY_ATOL} between {type(module).__name__} and its conversion",
                f"{diff:.3g}",
                "an option the reference class models differently?",
            )
    ref.train(modes[module])
    return ref
