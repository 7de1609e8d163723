"""The MDT-V adapter: the EDM ``GCDenoiser`` around an ``MDTVTransformer``, ours or upstream's.

Matching is structural: the policy holds an ``inner_model`` whose ``encoder.blocks`` and
``decoder.blocks`` are ``nn.ModuleList`` / ``nn.Sequential`` s of blocks with attention
``attn.query/key/value`` and MLP ``mlp.c_fc/c_proj`` (decoder blocks also cross-attention
``cross_att.query/key/value``). An instance of intuitive-robots/mdt_policy's classes therefore
matches without importing that project (upstream's encoder list is an ``nn.Sequential``). The bare
inner network is refused: its forward takes the ``c_in``-scaled action, so wrap it in
``GCDenoiser`` first.

Block groups, in forward order (paper E3-D3 = ``{"encoder": "3:4", "decoder": "3:4"}``, or "3:4"
for both):
    ``encoder``  ``inner_model.encoder.blocks``, ``block(x)``;
    ``decoder``  ``inner_model.decoder.blocks``, ``block(x, c, context)``.
A bypassed block returns its residual-stream input ``x`` (the first argument).

Scored matrices (the paper: attention q/k/v and the FFN's MLP layers): ``attn.query``,
``attn.key``, ``attn.value``, ``mlp.c_fc``, ``mlp.c_proj``, and in decoder blocks
``cross_att.query``, ``cross_att.key``, ``cross_att.value``.

AdaLN modulation (``adaLN_zero.modulation.1``, (6D, D)) is **not** scored. It is the conditioning
pathway (noise embedding -> shift/scale/gate), not the block's own transform of the residual
stream: its rows are six different maps stacked (shift, scale, gate for attention, then for the
MLP), so one truncated SVD over the stack mixes unrelated spectra, and the same residual norm says
nothing about what the block does to ``x``. Being 6x the size of one D x D projection it would
also dominate the score of every decoder block and make encoder and decoder scores incomparable.
A block whose AdaLN gates are near zero is near the identity; the data-driven ``bi`` score sees
that, the weight-only SVD score cannot.

Conditioning: ``{"state_images": (B, n_obs_token * obs_seq_len, obs_dim), "goal": (B,
goal_seq_len, goal_dim), "modality": "lang" | other str}`` (``modality`` optional: absent or any
string but ``"lang"`` routes the goal through ``goal_emb``; it is a static value, baked at export).
The time is the raw EDM ``sigma`` (B,), > 0; the output is the wrapper's denoised action.

The encoder sees neither sigma nor the action, so :meth:`MDTVAdapter.prepare_condition` runs
``policy.encode(state, goal)`` once per action chunk and :meth:`~MDTVAdapter.denoise_prepared`
runs only the decoder (``policy.denoise_encoded``). Policies without ``encode`` /
``denoise_encoded`` (upstream's wrapper) fall back to the plain forward, as does a stand-in that
is not an ``nn.Module`` (the distiller's forward-through proxy of a DDP-wrapped student, whose
forward must run through the wrapper). With ``use_ada_conditioning=False`` (upstream's default; sigma is the encoder's first token)
nothing is hoisted: every call runs the plain forward.

Gates resample at each call of ``inner_model.encoder`` (:meth:`MDTVAdapter.denoiser_module`): it
runs once per plain denoiser call and once per chunk on the hoisted path, before any gated block.
The wrapper itself is not called on the hoisted path, so resetting there would leave training
draws stale.

Example:
    >>> import torch
    >>> from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer
    >>> inner = MDTVTransformer(obs_dim=16, goal_dim=12, device="cpu", n_obs_token=3,
    ...     goal_conditioned=True, action_dim=7, proprio_dim=8, embed_dim=32, embed_pdrob=0.0,
    ...     attn_pdrop=0.0, resid_pdrop=0.0, mlp_pdrop=0.0, n_dec_layers=2, n_enc_layers=2,
    ...     n_heads=4, goal_seq_len=1, obs_seq_len=1, action_seq_len=10,
    ...     use_ada_conditioning=True, use_modality_encoder=True, use_mlp_goal=True)
    >>> policy = GCDenoiser(inner).eval()
    >>> adapter = MDTVAdapter()
    >>> [(g.name, len(g)) for g in adapter.block_groups(policy)]
    [('encoder', 2), ('decoder', 2)]
    >>> inp = adapter.example_inputs(policy, batch=2, generator=torch.Generator().manual_seed(0))
    >>> adapter.denoise(policy, inp.sample, inp.t, inp.cond).shape
    torch.Size([2, 10, 7])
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

SIGMA_MIN, SIGMA_MAX = 0.001, 80.0  # MDT-V's EDM noise range
ATTN = ("query", "key", "value")
GROUPS = (("encoder", "inner_model.encoder.blocks"), ("decoder", "inner_model.decoder.blocks"))
#: layer-count attributes kept equal to the depth after removal, where a model has them.
DEPTH_ATTRS = {"encoder": ("n_enc_layers",), "decoder": ("n_dec_layers",)}
CONTAINER_DEPTH_ATTRS = ("n_layers", "num_layers")


def _linear(module: Any, name: str) -> nn.Linear | None:
    sub = getattr(module, name, None)
    return sub if isinstance(sub, nn.Linear) else None


def _block_problem(block: nn.Module, cross: bool) -> str | None:
    """Why ``block`` is not an MDT-V block (None when it is)."""
    parts = [("attn", ATTN), ("mlp", ("c_fc", "c_proj"))]
    if cross:
        parts.append(("cross_att", ATTN))
    for owner, names in parts:
        sub = getattr(block, owner, None)
        for name in names:
            if _linear(sub, name) is None:
                return f"its blocks have no `{owner}.{name}` nn.Linear"
    return None


def _block_list(policy: nn.Module, path: str) -> nn.ModuleList | nn.Sequential | None:
    try:
        module = policy.get_submodule(path)
    except AttributeError:
        return None
    return module if isinstance(module, (nn.ModuleList, nn.Sequential)) else None


def _first_linear(module: nn.Module) -> nn.Linear:
    """The module itself or the first ``nn.Linear`` inside it (the goal MLP's input layer)."""
    if isinstance(module, nn.Linear):
        return module
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            return sub
    raise ValueError(f"{type(module).__name__}: expected an nn.Linear inside, found none")


class MDTVAdapter(Adapter):
    """Adapter for MDT-V (EDM ``GCDenoiser`` around ``MDTVTransformer``); see the module doc."""

    name = "mdtv"
    time_kind = "sigma"

    # ---- (a) discovery ---------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        inner = getattr(policy, "inner_model", None)
        if not isinstance(inner, nn.Module):
            if _block_list(policy, "encoder.blocks") is not None:
                return "no `inner_model` (a bare MDTVTransformer: wrap it in GCDenoiser)"
            return "no `inner_model` module (the EDM GCDenoiser wrapper)"
        for name, path in GROUPS:
            blocks = _block_list(policy, path)
            if blocks is None:
                return f"no `{path}` nn.ModuleList/nn.Sequential"
            for block in blocks:
                why = _block_problem(block, cross=name == "decoder")
                if why is not None:
                    return f"`{path}`: {why}"
        if not len(policy.get_submodule(GROUPS[1][1])):
            return f"`{GROUPS[1][1]}` is empty"
        for attr, kind in (("tok_emb", nn.Linear), ("action_emb", nn.Linear)):
            if not isinstance(getattr(inner, attr, None), kind):
                return f"no `inner_model.{attr}` of type {kind.__name__}"
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        groups = []
        for name, path in GROUPS:
            blocks = _block_list(policy, path)
            if blocks is None:
                raise ValueError(f"{type(policy).__name__}: no `{path}` block list")
            if len(blocks):  # an encoder pruned to nothing has no group left
                groups.append(
                    BlockGroup(
                        name, path, tuple(Block(f"{path}.{i}", i) for i in range(len(blocks)))
                    )
                )
        return groups

    def denoiser_module(self, policy: nn.Module) -> nn.Module:
        """``inner_model.encoder``: called once per plain call and once per hoisted chunk."""
        return get_submodule(policy, "inner_model.encoder")

    # ---- (b) what scores read --------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        layer = get_submodule(policy, block.path)
        out = {f"attn.{p}": getattr(layer.attn, p).weight for p in ATTN}  # 3 x (D, D)
        cross = getattr(layer, "cross_att", None)
        if cross is not None:
            out.update({f"cross_att.{p}": getattr(cross, p).weight for p in ATTN})  # 3 x (D, D)
        out["mlp.c_fc"] = layer.mlp.c_fc.weight  # (4D, D)
        out["mlp.c_proj"] = layer.mlp.c_proj.weight  # (D, 4D)
        return out

    # ---- (c) one denoiser call -------------------------------------------------------------
    @staticmethod
    def check_condition(cond: Any) -> None:
        """Raise naming the entry when ``cond`` is not an MDT-V conditioning dict."""
        check_tensor_entries(
            cond,
            {
                "state_images": "(B, n_obs_token * obs_seq_len, obs_dim)",
                "goal": "(B, goal_seq_len, goal_dim)",
            },
            "a dict with 'state_images', 'goal' (and optionally 'modality')",
        )
        if "modality" in cond and not isinstance(cond["modality"], str):
            raise TypeError(
                "cond['modality']: expected a str ('lang' or another modality name), "
                f"got {type(cond['modality']).__name__}"
            )

    @staticmethod
    def _state(cond: Conditioning) -> dict[str, Any]:
        state: dict[str, Any] = {"state_images": cond["state_images"]}
        if "modality" in cond:
            state["modality"] = cond["modality"]
        return state

    @staticmethod
    def _sigma(sample: Tensor, sigma: Tensor | float) -> Tensor:
        if isinstance(sigma, Tensor) and sigma.ndim == 1:
            return sigma  # the model checks shape and values
        return as_time_tensor(sigma, sample.shape[0], sample.device).to(sample.dtype)

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        self.check_condition(cond)
        return policy(self._state(cond), sample, cond["goal"], self._sigma(sample, t))  # (B, T, A)

    def prepare_condition(self, policy: nn.Module, cond: Conditioning) -> Conditioning:
        """``{**cond, "context": policy.encode(state, goal)}``; ``cond`` as is without ``encode``."""
        self.check_condition(cond)
        encode = getattr(policy, "encode", None)
        if not isinstance(policy, nn.Module) or not callable(encode):
            return dict(cond)
        if not getattr(getattr(policy, "inner_model", None), "use_ada_conditioning", True):
            return dict(cond)  # the encoder reads sigma (its noise token): nothing to hoist
        return {**cond, "context": encode(self._state(cond), cond["goal"])}  # (B, S, D)

    def denoise_prepared(
        self, policy: nn.Module, sample: Tensor, t: Tensor, prepared: Conditioning
    ) -> Tensor:
        decode = getattr(policy, "denoise_encoded", None)
        if "context" in prepared and isinstance(policy, nn.Module) and callable(decode):
            return decode(sample, self._sigma(sample, t), prepared["context"])  # (B, T, A)
        return self.denoise(policy, sample, t, prepared)

    # ---- shapes read off the module, so upstream instances work too ------------------------
    @staticmethod
    def _inner(policy: nn.Module) -> nn.Module:
        inner = getattr(policy, "inner_model", None)
        if not isinstance(inner, nn.Module):
            raise TypeError(f"{type(policy).__name__}: no `inner_model` (expected GCDenoiser)")
        return inner

    def n_state_tokens(self, policy: nn.Module) -> int:
        """Tokens ``state_images`` holds: ``n_obs_token * obs_seq_len``."""
        inner = self._inner(policy)
        return int(inner.n_obs_token) * int(getattr(inner, "obs_seq_len", 1))

    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        inner = self._inner(policy)
        return (int(inner.action_seq_len), int(inner.action_emb.in_features))

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        """Gaussian action / states / goal; sigma log-uniform in [0.001, 80]; modality "lang"."""
        inner = self._inner(policy)
        weight = inner.action_emb.weight
        device, dtype = weight.device, weight.dtype
        obs_dim = inner.tok_emb.in_features
        goal_dim = _first_linear(inner.goal_emb).in_features
        goal_len = int(getattr(inner, "goal_seq_len", 1))
        sample = torch.randn(batch, *self.action_shape(policy), generator=generator)
        states = torch.randn(batch, self.n_state_tokens(policy), obs_dim, generator=generator)
        goal = torch.randn(batch, goal_len, goal_dim, generator=generator)
        u = torch.rand(batch, generator=generator, dtype=torch.float64)
        sigma = torch.exp(math.log(SIGMA_MIN) + u * (math.log(SIGMA_MAX) - math.log(SIGMA_MIN)))
        cond: Conditioning = {
            "state_images": states.to(device, dtype),
            "goal": goal.to(device, dtype),
            "modality": "lang",
        }
        return DenoiserInputs(sample.to(device, dtype), sigma.to(device, dtype), cond)

    # ---- (d) physical removal --------------------------------------------------------------
    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """Update layer counts where present (``inner_model.n_enc_layers`` / ``n_dec_layers``,
        ``n_layers`` / ``num_layers`` on the encoder / decoder). Ours and upstream's modules
        store none: their forwards iterate the block list itself."""
        inner = self._inner(policy)
        for attr in DEPTH_ATTRS.get(group.name, ()):
            if isinstance(getattr(inner, attr, None), int):
                setattr(inner, attr, depth)
        parent = get_submodule(policy, group.container.rpartition(".")[0])
        for attr in CONTAINER_DEPTH_ATTRS:
            if isinstance(getattr(parent, attr, None), int):
                setattr(parent, attr, depth)

    def presets(self) -> dict[str, Callable[..., Any]]:
        """Built-in paper-config models for ``policyprune analyze`` (random weights, stand-ins)."""
        from .presets import PRESETS

        return PRESETS

    def model_spec(
        self, policy: nn.Module, depth: Mapping[str, int] | None = None
    ) -> dict[str, Any] | None:
        """``{"class": "GCDenoiser", "sigma_data": ..., "inner": {"class": "MDTVTransformer",
        "kwargs": {...}}}`` for the reference classes (recorded constructor arguments, the
        depth from ``depth``; the device is not recorded);
        ``None`` for upstream's and other classes.

        >>> from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer
        >>> inner = MDTVTransformer(obs_dim=16, goal_dim=12, device="cpu", n_obs_token=3,
        ...     goal_conditioned=True, action_dim=7, proprio_dim=8, embed_dim=32,
        ...     embed_pdrob=0.0, attn_pdrop=0.0, resid_pdrop=0.0, mlp_pdrop=0.0, n_dec_layers=2,
        ...     n_enc_layers=2, n_heads=4, goal_seq_len=1, obs_seq_len=1, action_seq_len=10,
        ...     use_ada_conditioning=True)
        >>> spec = MDTVAdapter().model_spec(GCDenoiser(inner), {"encoder": 2, "decoder": 2})
        >>> spec["class"], spec["inner"]["class"], spec["sigma_data"]
        ('GCDenoiser', 'MDTVTransformer', 0.5)
        """
        # absolute imports: the class identity check must see the installed module's class
        from policyprune.adapters._kwargs import edm_wrapped_spec
        from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer

        names = {"encoder": "n_enc_layers", "decoder": "n_dec_layers"}
        return edm_wrapped_spec(policy, GCDenoiser, MDTVTransformer, depth, names, self.name, None)

    def build_model(self, spec: Mapping[str, Any]) -> nn.Module:
        """``GCDenoiser(MDTVTransformer(**kwargs), sigma_data)`` (see :meth:`model_spec`)."""
        from policyprune.adapters._kwargs import build_edm_wrapped
        from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer

        return build_edm_wrapped(spec, GCDenoiser, MDTVTransformer)
