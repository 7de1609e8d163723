"""Adapters for LeRobot's ``multi_task_dit`` (DDPM or flow matching) and ``pi0`` / ``pi0.5``.

Matching is structural (attribute names, module types), so LeRobot's own classes match without
this package importing LeRobot; the tests run on the stand-ins of
:mod:`policyprune.adapters.lerobot.model`, written from LeRobot's source (commit
``7427f318``).

**multi_task_dit** (``lerobot-multi-task-dit``: the DDPM objective, integer timesteps;
``lerobot-multi-task-dit-flow``: the flow-matching objective, data at ``t = 1``)

* policy: a ``MultiTaskDiTPolicy`` (``observation_encoder``, ``noise_predictor``,
  ``objective``); one block group ``transformer_blocks`` =
  ``noise_predictor.transformer_blocks`` (6 AdaLN-Zero DiT blocks by default), each called as
  ``block(x, features)``; a bypassed block returns ``x``.
* scores read ``attn.qkv_proj`` (rows split into q, k, v; ``multihead_attn.in_proj_weight``
  without RoPE) and ``mlp.0`` / ``mlp.2``; ``adaLN_modulation`` is left out (it maps the
  condition, not the residual stream, as for MDT-V). ``mlp.0`` / ``mlp.2`` are the width pairs.
* one denoiser call: ``noise_predictor(sample, t, conditioning_vec=...)``. The conditioning
  vector depends only on the observations, so :meth:`~LeRobotMultiTaskDiTAdapter.prepare_condition`
  runs ``observation_encoder.encode(batch)`` (CLIP vision + text) once per chunk.
* conditioning: LeRobot's observation batch: ``observation.state`` (B, n_obs_steps, S), one
  ``observation.images.<camera>`` (B, n_obs_steps, 3, H, W) per camera (or them stacked as
  ``observation.images``), ``observation.language.tokens`` / ``.attention_mask`` (B, L).
* after a cut, ``noise_predictor.num_layers`` and ``config.num_layers`` are the new depth, so
  LeRobot's ``save_pretrained`` / ``from_pretrained`` rebuild the pruned architecture.

**pi0 / pi0.5** (``lerobot-pi0``, flow matching, ``x_t = t noise + (1 - t) a``, 10 Euler steps)

* policy: a ``PI0Policy`` / ``PI05Policy`` (or its ``PI0Pytorch`` / ``PI05Pytorch``
  ``model``). The prefix (images + language) runs once through the PaliGemma VLM and leaves a
  key/value cache; each denoiser call runs the Gemma action expert on the suffix, and expert
  layer ``i`` attends to cache slot ``self_attn.layer_idx = i``: the prefix keys/values of VLM
  layer ``i``.
* **the pruning unit is the pair (VLM layer i, expert layer i)**: one block group ``layers``
  whose unit ``i`` has the members
  ``model.paligemma_with_expert.paligemma.model.language_model.layers.i`` and
  ``model.paligemma_with_expert.gemma_expert.model.layers.i``, gated by one gate and cut
  together. Why not the expert alone: LeRobot's training forward walks both towers in lock step
  (``zip(vlm_layers, expert_layers, strict=True)``, one joint attention per layer), so an expert
  cut alone would no longer train in LeRobot; and a dropped expert layer leaves its cache slot
  unread, so the VLM layer that fills it only feeds the later VLM layers. Removing the pair
  keeps every remaining expert layer reading the keys/values of its own VLM layer: after the
  cut both towers' ``self_attn.layer_idx`` are renumbered 0..k-1 (the cache has k slots) and
  both configs' ``num_hidden_layers`` are k. The pruned pi0 no longer fits a Gemma *variant*
  name, so LeRobot's ``PI0Config`` cannot describe it: save it with
  :func:`policyprune.save_pruned`.
* scores read each member's ``self_attn.q_proj/k_proj/v_proj`` and ``mlp.gate_proj/up_proj/
  down_proj`` (pi0.5's AdaRMS ``dense`` maps the time, not the stream: left out); no width
  pairs (Gemma's MLP is gated).
* the prepared condition (computed once per chunk, reused by every Euler step and by the
  exported graphs) is the prefix cache as tensors: ``prefix_keys`` / ``prefix_values``
  (B, layers, kv_heads, P, head_dim), ``prefix_pad_masks`` (B, P) and, for pi0, ``state``.
  One denoiser call is ``model.denoise_step(...)`` on it: the velocity ``noise - a``.
* conditioning (what ``PI0Pytorch.sample_actions`` takes, after ``PI0Policy``'s image
  preprocessing): ``images`` (B, cameras, 3, H, W) in [-1, 1], ``img_masks`` (B, cameras) bool,
  ``lang_tokens`` (B, L) int, ``lang_masks`` (B, L) bool and, for pi0, ``state`` (B,
  max_state_dim); :meth:`LeRobotPi0Adapter.condition` builds it from a LeRobot batch.
* **training with gates**: LeRobot's ``PI0Policy.forward(batch)`` runs the joint lock-step path,
  which calls the layers' submodules but never the layers, so gate hooks cannot act there (the
  library refuses that first training call, naming the blocks).
  :meth:`LeRobotPi0Adapter.flow_matching_loss` is the same loss (same noise and time draws,
  same value) through the prefix-cache path, which calls every layer: use it in place of
  ``policy(batch)`` while gates are attached. The pruned model trains with ``policy(batch)``
  again.

Not supported: SmolVLA (its expert interleaves cross- and self-attention by layer index and may
be shallower than the VLM; its layers are never called as modules, so no hook can gate them);
gradient checkpointing and bfloat16 are not modelled by the stand-ins; real-time chunking.

Example:
    >>> import torch
    >>> import policyprune as pp
    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> policy = build_pi0("small")
    >>> adapter = pp.get_adapter(policy)
    >>> adapter.name, [(g.name, len(g), g.blocks[0].paths[1]) for g in adapter.block_groups(policy)]
    ('lerobot-pi0', [('layers', 4, 'model.paligemma_with_expert.gemma_expert.model.layers.0')])
    >>> inp = adapter.example_inputs(policy, batch=2, generator=torch.Generator().manual_seed(0))
    >>> adapter.denoise(policy.eval(), inp.sample, inp.t, inp.cond).shape
    torch.Size([2, 4, 4])
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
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
    split_packed_qkv,
)
from policyprune.errors import InvalidType, InvalidValue, check_choice

from .model import (
    OBS_IMAGES,
    OBS_LANGUAGE_ATTENTION_MASK,
    OBS_LANGUAGE_TOKENS,
    OBS_STATE,
    make_att_2d_masks,
    prepare_attention_masks_4d,
    reduce_losses,
)

__all__ = [
    "LeRobotMultiTaskDiTAdapter",
    "LeRobotMultiTaskDiTFlowAdapter",
    "LeRobotPi0Adapter",
    "schedule_for",
]

DIT_GROUP, DIT_BLOCKS = "transformer_blocks", "noise_predictor.transformer_blocks"
VLM = "paligemma_with_expert.paligemma.model.language_model"
EXPERT = "paligemma_with_expert.gemma_expert.model"
PI_GROUP = "layers"


def _linear(module: Any, name: str) -> nn.Linear | None:
    sub = getattr(module, name, None)
    return sub if isinstance(sub, nn.Linear) else None


# ---------------------------------------------------------------------------------------------
# multi_task_dit
# ---------------------------------------------------------------------------------------------
def _dit_block_problem(block: nn.Module) -> str | None:
    ada = getattr(block, "adaLN_modulation", None)
    if not (isinstance(ada, nn.Sequential) and len(ada) and isinstance(ada[-1], nn.Linear)):
        return "blocks have no `adaLN_modulation` Sequential ending in an nn.Linear"
    mlp = getattr(block, "mlp", None)
    if not (isinstance(mlp, nn.Sequential) and len(mlp) >= 2
            and isinstance(mlp[0], nn.Linear) and isinstance(mlp[-1], nn.Linear)):
        return "blocks have no `mlp` Sequential (Linear, ..., Linear)"
    if _linear(getattr(block, "attn", None), "qkv_proj") is None and not isinstance(
        getattr(block, "multihead_attn", None), nn.MultiheadAttention
    ):
        return "blocks have neither `attn.qkv_proj` (RoPE) nor `multihead_attn`"
    return None


def _dit_problem(policy: nn.Module) -> str | None:
    """Why ``policy`` is not a LeRobot MultiTaskDiTPolicy (None when it is)."""
    net = getattr(policy, "noise_predictor", None)
    if not isinstance(net, nn.Module):
        return "no `noise_predictor` module (LeRobot's MultiTaskDiTPolicy)"
    if not callable(getattr(getattr(policy, "observation_encoder", None), "encode", None)):
        return "no `observation_encoder.encode`"
    if not callable(getattr(getattr(policy, "objective", None), "compute_loss", None)):
        return "no `objective.compute_loss`"
    blocks = getattr(net, "transformer_blocks", None)
    if not isinstance(blocks, nn.ModuleList) or not len(blocks):
        return "no non-empty `noise_predictor.transformer_blocks` nn.ModuleList"
    for block in blocks:
        why = _dit_block_problem(block)
        if why is not None:
            return f"`{DIT_BLOCKS}`: {why}"
    for attr in ("input_proj", "output_proj"):
        if _linear(net, attr) is None:
            return f"no `noise_predictor.{attr}` nn.Linear"
    return None


class LeRobotMultiTaskDiTAdapter(Adapter):
    """LeRobot ``multi_task_dit`` with the DDPM objective (see the module doc).

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> policy = build_multi_task_dit("small")
    >>> a = LeRobotMultiTaskDiTAdapter()
    >>> a.match(policy), [len(g) for g in a.block_groups(policy)], a.action_shape(policy)
    (None, [4], (4, 2))
    """

    name = "lerobot-multi-task-dit"
    time_kind = "discrete"
    objective: ClassVar[str] = "diffusion"

    def policy_schedule(self, policy: nn.Module) -> Any:
        """The policy's own schedule (:func:`schedule_for`): the samplers' default."""
        return schedule_for(policy)

    # ---- (a) discovery ---------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        why = _dit_problem(policy)
        if why is not None:
            return why
        diffusion = hasattr(policy.objective, "noise_scheduler")
        if self.objective == "diffusion" and not diffusion:
            return "its objective is flow matching (adapter 'lerobot-multi-task-dit-flow')"
        if self.objective == "flow_matching":
            if diffusion:
                return "its objective is DDPM (adapter 'lerobot-multi-task-dit')"
            sigma_min = getattr(getattr(policy, "config", None), "sigma_min", 0.0)
            if sigma_min != 0:
                return (f"config.sigma_min = {sigma_min}: the flow schedules here interpolate "
                        "x_t = t x + (1 - t) noise (sigma_min 0)")
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        blocks = get_submodule(policy, DIT_BLOCKS)
        units = tuple(Block(f"{DIT_BLOCKS}.{i}", i) for i in range(len(blocks)))
        return [BlockGroup(DIT_GROUP, DIT_BLOCKS, units)]

    def denoiser_module(self, policy: nn.Module) -> nn.Module:
        """``noise_predictor``: every call of it is one denoiser call (the loss calls it too)."""
        return get_submodule(policy, "noise_predictor")

    # ---- (b) what scores read --------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        b = get_submodule(policy, block.path)
        qkv = _linear(getattr(b, "attn", None), "qkv_proj")
        if qkv is not None:
            out = split_packed_qkv(qkv.weight, "attn")  # 3 x (D, D)
        else:
            out = split_packed_qkv(b.multihead_attn.in_proj_weight, "multihead_attn")
        out["mlp.0"] = b.mlp[0].weight  # (4D, D)
        out["mlp.2"] = b.mlp[-1].weight  # (D, 4D)
        return out

    def mlp_pairs(self, policy: nn.Module, block: Block) -> list[tuple[nn.Linear, nn.Linear]]:
        b = get_submodule(policy, block.path)
        return [(b.mlp[0], b.mlp[-1])]

    # ---- (c) one denoiser call -------------------------------------------------------------
    @staticmethod
    def check_condition(cond: Any) -> None:
        """Raise naming the entry when ``cond`` is not a multi_task_dit observation batch."""
        check_tensor_entries(cond, {OBS_STATE: "(B, n_obs_steps, state_dim)"},
                             "a LeRobot observation batch (dict of tensors)")
        if cond[OBS_STATE].ndim != 3:
            raise InvalidValue(f"cond[{OBS_STATE!r}]", "a (B, n_obs_steps, state_dim) tensor",
                               f"shape {tuple(cond[OBS_STATE].shape)}")

    def prepare_condition(self, policy: nn.Module, cond: Conditioning) -> Conditioning:
        """``{"conditioning_vec": observation_encoder.encode(batch)}`` (B, C), once per chunk.

        >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
        >>> p, a = build_multi_task_dit("small"), LeRobotMultiTaskDiTAdapter()
        >>> a.prepare_condition(p, a.example_inputs(p, 2).cond)["conditioning_vec"].shape
        torch.Size([2, 100])
        """
        if "conditioning_vec" in cond:
            return {"conditioning_vec": cond["conditioning_vec"]}
        self.check_condition(cond)
        batch = {k: v for k, v in cond.items() if k != "action"}
        if OBS_IMAGES not in batch and callable(getattr(policy, "_prepare_batch", None)):
            batch = policy._prepare_batch(batch)  # stacks the cameras, as upstream's forward
        return {"conditioning_vec": policy.observation_encoder.encode(batch)}  # (B, C)

    def _time(self, sample: Tensor, t: Tensor | float | int) -> Tensor:
        t = as_time_tensor(t, sample.shape[0], sample.device)
        return t.long() if self.time_kind == "discrete" else t.to(sample.dtype)

    def denoise_prepared(self, policy: nn.Module, sample: Tensor, t: Tensor,
                         prepared: Conditioning) -> Tensor:
        if "conditioning_vec" not in prepared:
            prepared = self.prepare_condition(policy, prepared)
        return policy.noise_predictor(sample, self._time(sample, t),
                                      conditioning_vec=prepared["conditioning_vec"])  # (B, T, A)

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        return self.denoise_prepared(policy, sample, t, self.prepare_condition(policy, cond))

    # ---- shapes read off the module ----------------------------------------------------------
    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        net = get_submodule(policy, "noise_predictor")
        return (int(net.horizon), int(net.output_proj.out_features))

    def example_inputs(self, policy: nn.Module, batch: int = 1,
                       generator: torch.Generator | None = None) -> DenoiserInputs:
        """Gaussian state / action, [0, 1] images, random tokens, DDPM steps or flow times."""
        c = policy.config
        w = policy.noise_predictor.input_proj.weight
        s = int(c.n_obs_steps)
        cond: Conditioning = {}
        state = c.robot_state_feature
        cond[OBS_STATE] = torch.randn(batch, s, state.shape[0] if state else 0, generator=generator)
        for key, feature in c.image_features.items():
            cond[key] = torch.rand(batch, s, *feature.shape, generator=generator)
        text = getattr(policy.observation_encoder, "text_encoder", None)
        if text is not None:
            vocab = int(text.text_encoder.config.vocab_size)
            n = int(c.tokenizer_max_length)
            cond[OBS_LANGUAGE_TOKENS] = torch.randint(0, vocab, (batch, n), generator=generator)
            cond[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(batch, n, dtype=torch.long)
        cond = {k: v.to(w.device, w.dtype) if v.is_floating_point() else v.to(w.device)
                for k, v in cond.items()}
        sample = torch.randn(batch, *self.action_shape(policy), generator=generator)
        if self.time_kind == "discrete":
            steps = int(policy.objective.noise_scheduler.config.num_train_timesteps)
            t = torch.randint(0, steps, (batch,), generator=generator)
        else:
            t = torch.rand(batch, generator=generator).to(w.dtype)
        return DenoiserInputs(sample.to(w.device, w.dtype), t.to(w.device), cond)

    # ---- (d) physical removal ----------------------------------------------------------------
    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """``noise_predictor.num_layers`` and ``config.num_layers`` become ``depth``."""
        super().on_depth_changed(policy, group, depth)
        config = getattr(policy, "config", None)
        if isinstance(getattr(config, "num_layers", None), int):
            config.num_layers = depth

    def presets(self) -> dict[str, Callable[..., Any]]:
        """``lerobot-multi-task-dit``: LeRobot's default size (random weights, stand-in CLIP)."""
        from .presets import PRESETS

        return {k: v for k, v in PRESETS.items() if k.startswith("lerobot-multi-task-dit")
                and k.endswith("-flow") == (self.objective == "flow_matching")}


class LeRobotMultiTaskDiTFlowAdapter(LeRobotMultiTaskDiTAdapter):
    """LeRobot ``multi_task_dit`` with ``objective="flow_matching"``: the network predicts the
    velocity ``x - noise`` at ``x_t = t x + (1 - t) noise`` (``sigma_min = 0``), so its schedule
    is ``FlowSchedule(num_integration_steps, time_convention="data_at_1")``.

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> LeRobotMultiTaskDiTFlowAdapter().match(build_multi_task_dit("small"))
    "its objective is DDPM (adapter 'lerobot-multi-task-dit')"
    """

    name = "lerobot-multi-task-dit-flow"
    time_kind = "flow"
    objective = "flow_matching"


# ---------------------------------------------------------------------------------------------
# pi0 / pi0.5
# ---------------------------------------------------------------------------------------------
def _core(policy: Any) -> tuple[str, nn.Module]:
    """``(path prefix, PI0Pytorch)`` of a PI0Policy (``"model."``) or a bare PI0Pytorch (``""``)."""
    inner = getattr(policy, "model", None)
    if isinstance(inner, nn.Module) and isinstance(
        getattr(inner, "paligemma_with_expert", None), nn.Module
    ):
        return "model.", inner
    if isinstance(getattr(policy, "paligemma_with_expert", None), nn.Module):
        return "", policy
    raise InvalidType("policy", "a LeRobot PI0Policy / PI05Policy or its PI0Pytorch `model`",
                      type(policy).__name__)


def _gemma_layer_problem(layer: nn.Module) -> str | None:
    attn = getattr(layer, "self_attn", None)
    for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
        if _linear(attn, name) is None:
            return f"layers have no `self_attn.{name}` nn.Linear"
    if not isinstance(getattr(attn, "layer_idx", None), int):
        return "layers have no integer `self_attn.layer_idx` (the cache slot they read)"
    for name in ("gate_proj", "up_proj", "down_proj"):
        if _linear(getattr(layer, "mlp", None), name) is None:
            return f"layers have no `mlp.{name}` nn.Linear"
    for name in ("input_layernorm", "post_attention_layernorm"):
        if not isinstance(getattr(layer, name, None), nn.Module):
            return f"layers have no `{name}`"
    return None


def _towers(core: nn.Module) -> tuple[nn.Module, nn.Module]:
    return get_submodule(core, VLM), get_submodule(core, EXPERT)


class LeRobotPi0Adapter(Adapter):
    """LeRobot ``pi0`` / ``pi0.5``: VLM prefix cache once per chunk, the action expert per
    Euler step, (VLM layer i, expert layer i) pruned as one unit (see the module doc).

    >>> from policyprune.adapters.lerobot.presets import build_pi05
    >>> a = LeRobotPi0Adapter()
    >>> a.match(build_pi05("small")), a.match(torch.nn.Linear(2, 2))
    (None, 'no `model.paligemma_with_expert` (LeRobot pi0 / pi0.5 layout)')
    """

    name = "lerobot-pi0"
    time_kind = "flow"

    def policy_schedule(self, policy: nn.Module) -> Any:
        """The policy's own schedule (:func:`schedule_for`): the samplers' default."""
        return schedule_for(policy)

    # ---- (a) discovery ---------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        try:
            _, core = _core(policy)
        except InvalidType:
            return "no `model.paligemma_with_expert` (LeRobot pi0 / pi0.5 layout)"
        lists = []
        for path in (VLM, EXPERT):
            try:
                layers = core.get_submodule(f"{path}.layers")
            except AttributeError:
                return f"no `{path}.layers`"
            if not isinstance(layers, nn.ModuleList) or not len(layers):
                return f"`{path}.layers` is not a non-empty nn.ModuleList"
            for layer in layers:
                why = _gemma_layer_problem(layer)
                if why is not None:
                    return f"`{path}.layers`: {why}"
            lists.append(layers)
        if len(lists[0]) != len(lists[1]):
            return (f"the VLM has {len(lists[0])} layers and the expert {len(lists[1])}: pi0 "
                    "pairs them by index (SmolVLA's interleaved expert is not supported)")
        for attr in ("action_in_proj", "action_out_proj"):
            if _linear(core, attr) is None:
                return f"no `{attr}` nn.Linear"
        for attr in ("embed_prefix", "denoise_step"):
            if not callable(getattr(core, attr, None)):
                return f"no `{attr}` method"
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        prefix, core = _core(policy)
        vlm, expert = (f"{prefix}{p}.layers" for p in (VLM, EXPERT))
        n = len(get_submodule(policy, vlm))
        units = tuple(Block(f"{vlm}.{i}", i, (f"{vlm}.{i}", f"{expert}.{i}")) for i in range(n))
        return [BlockGroup(PI_GROUP, vlm, units)]

    # ---- (b) what scores read --------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        layer = get_submodule(policy, block.path)  # one member: a VLM or an expert layer
        out = {f"self_attn.{p}": getattr(layer.self_attn, p).weight
               for p in ("q_proj", "k_proj", "v_proj")}
        out.update({f"mlp.{p}": getattr(layer.mlp, p).weight
                    for p in ("gate_proj", "up_proj", "down_proj")})
        return out

    # ---- (c) one denoiser call -------------------------------------------------------------
    @staticmethod
    def is_pi05(policy: nn.Module) -> bool:
        """True for pi0.5 (no ``state_proj``: the state is in the prompt, time via AdaRMS)."""
        return _linear(_core(policy)[1], "state_proj") is None

    def check_condition(self, policy: nn.Module, cond: Any) -> None:
        """Raise naming the entry when ``cond`` is not a pi0 conditioning dict."""
        wanted = {"images": "(B, cameras, 3, H, W)", "img_masks": "(B, cameras)",
                  "lang_tokens": "(B, L)", "lang_masks": "(B, L)"}
        if not self.is_pi05(policy):
            wanted["state"] = "(B, max_state_dim)"
        check_tensor_entries(cond, wanted, f"a dict with {sorted(wanted)}")
        for key, ndim in (("images", 5), ("img_masks", 2), ("lang_tokens", 2), ("lang_masks", 2)):
            if cond[key].ndim != ndim:
                raise InvalidValue(f"cond[{key!r}]", f"a {wanted[key]} tensor",
                                   f"shape {tuple(cond[key].shape)}")

    def condition(self, policy: nn.Module, batch: Mapping[str, Tensor]) -> Conditioning:
        """The conditioning dict of a LeRobot batch, through the policy's own preprocessing
        (image normalisation, missing cameras, state padding).

        >>> from policyprune.adapters.lerobot.presets import build_pi0
        >>> from policyprune.adapters.lerobot.model import pi0_batch
        >>> p = build_pi0("small")
        >>> {k: tuple(v.shape) for k, v in LeRobotPi0Adapter().condition(p, pi0_batch(p, 2)).items()}
        {'images': (2, 1, 3, 8, 8), 'img_masks': (2, 1), 'lang_tokens': (2, 2), 'lang_masks': (2, 2), 'state': (2, 4)}
        """
        if not callable(getattr(policy, "_preprocess_images", None)):
            raise InvalidType("policy", "a PI0Policy / PI05Policy (with _preprocess_images)",
                              type(policy).__name__)
        images, masks = policy._preprocess_images(dict(batch))
        cond: Conditioning = {
            "images": torch.stack(images, dim=1),  # (B, N, 3, H, W)
            "img_masks": torch.stack(masks, dim=1),  # (B, N)
            "lang_tokens": batch[OBS_LANGUAGE_TOKENS],
            "lang_masks": batch[OBS_LANGUAGE_ATTENTION_MASK].bool(),
        }
        if not self.is_pi05(policy):
            cond["state"] = policy.prepare_state(dict(batch))
        return cond

    def prepare_condition(self, policy: nn.Module, cond: Conditioning) -> Conditioning:
        """The prefix run once through the VLM: its cache as ``prefix_keys`` / ``prefix_values``
        (B, layers, kv_heads, P, head_dim), ``prefix_pad_masks`` (B, P), and ``state``.

        >>> from policyprune.adapters.lerobot.presets import build_pi05
        >>> p, a = build_pi05("small"), LeRobotPi0Adapter()
        >>> prep = a.prepare_condition(p, a.example_inputs(p, 2).cond)
        >>> sorted(prep), tuple(prep["prefix_keys"].shape)
        (['prefix_keys', 'prefix_pad_masks', 'prefix_values'], (2, 4, 1, 6, 16))
        """
        if "prefix_keys" in cond:
            return dict(cond)
        self.check_condition(policy, cond)
        _, core = _core(policy)
        pwe = core.paligemma_with_expert
        prefix, pad, att = core.embed_prefix(list(cond["images"].unbind(1)),
                                             list(cond["img_masks"].unbind(1)),
                                             cond["lang_tokens"], cond["lang_masks"])
        mask = prepare_attention_masks_4d(make_att_2d_masks(pad, att))  # (B, 1, P, P)
        vlm_config = getattr(get_submodule(core, VLM), "config", None)
        if hasattr(vlm_config, "_attn_implementation"):
            vlm_config._attn_implementation = "eager"  # as upstream's sample_actions
        _, past = pwe.forward(attention_mask=mask, position_ids=torch.cumsum(pad, dim=1) - 1,
                              past_key_values=None, inputs_embeds=[prefix, None], use_cache=True)
        entries = list(past)  # (keys, values, ...) per VLM layer, slot i = layer_idx i
        out: Conditioning = {
            "prefix_keys": torch.stack([e[0] for e in entries], dim=1),  # (B, L, Hkv, P, Dh)
            "prefix_values": torch.stack([e[1] for e in entries], dim=1),
            "prefix_pad_masks": pad,
        }
        if not self.is_pi05(policy):
            out["state"] = cond["state"]
        return out

    def denoise_prepared(self, policy: nn.Module, sample: Tensor, t: Tensor,
                         prepared: Conditioning) -> Tensor:
        if "prefix_keys" not in prepared:
            prepared = self.prepare_condition(policy, prepared)
        _, core = _core(policy)
        keys, values = prepared["prefix_keys"], prepared["prefix_values"]
        n_slots, n_layers = keys.shape[1], len(get_submodule(core, VLM).layers)
        if n_slots != n_layers:  # a prefix prepared with another (e.g. the unpruned) model
            raise InvalidValue("prepared['prefix_keys']", f"{n_layers} cache slots (one per "
                               "VLM layer)", n_slots, "prepare the condition with this model")
        past = tuple((k, v, None) for k, v in zip(keys.unbind(1), values.unbind(1)))
        t = as_time_tensor(t, sample.shape[0], sample.device).to(torch.float32)
        pad = prepared["prefix_pad_masks"]
        if self.is_pi05(policy):
            return core.denoise_step(prefix_pad_masks=pad, past_key_values=past, x_t=sample,
                                     timestep=t)  # (B, T, A)
        return core.denoise_step(state=prepared["state"], prefix_pad_masks=pad,
                                 past_key_values=past, x_t=sample, timestep=t)  # (B, T, A)

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        return self.denoise_prepared(policy, sample, t, self.prepare_condition(policy, cond))

    def flow_matching_loss(self, policy: nn.Module, batch: Mapping[str, Tensor],
                           reduction: str = "mean") -> tuple[Tensor, dict[str, Any]]:
        """``PI0Policy.forward(batch, reduction)`` through the prefix-cache path: the same noise
        and time draws, the same value, but every layer is called, so gates act. Use it in
        place of ``policy(batch)`` while gates are attached.

        >>> from policyprune.adapters.lerobot.presets import build_pi0
        >>> from policyprune.adapters.lerobot.model import pi0_batch
        >>> p, batch = build_pi0("small"), pi0_batch(build_pi0("small"), 2)
        >>> _ = torch.manual_seed(0); joint = p(batch)[0]
        >>> _ = torch.manual_seed(0); cached = LeRobotPi0Adapter().flow_matching_loss(p, batch)[0]
        >>> torch.allclose(joint, cached)
        True
        """
        check_choice("reduction", reduction, ("mean", "none"))
        if not callable(getattr(policy, "prepare_action", None)):
            raise InvalidType("policy", "a PI0Policy / PI05Policy (with prepare_action)",
                              type(policy).__name__)
        _, core = _core(policy)
        cond = self.condition(policy, batch)
        actions = policy.prepare_action(dict(batch))  # (B, T, max_action_dim)
        noise = core.sample_noise(actions.shape, actions.device)
        time = core.sample_time(actions.shape[0], actions.device)  # (B,)
        te = time[:, None, None]
        v_t = self.denoise(policy, te * noise + (1 - te) * actions, time, cond)  # (B, T, A)
        losses = F.mse_loss(noise - actions, v_t, reduction="none")
        return reduce_losses(losses, policy.config.action_feature.shape[0], reduction)

    # ---- shapes read off the module ----------------------------------------------------------
    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        _, core = _core(policy)
        return (int(core.config.chunk_size), int(core.action_in_proj.in_features))

    def example_inputs(self, policy: nn.Module, batch: int = 1,
                       generator: torch.Generator | None = None) -> DenoiserInputs:
        """Gaussian images (clipped to [-1, 1]), random tokens, full masks, Gaussian state and
        action, flow times in [0.001, 1]."""
        _, core = _core(policy)
        c = core.config
        w = core.action_in_proj.weight
        cams = max(len(getattr(c, "image_features", {}) or {}), 1)
        h, wd = c.image_resolution
        vocab = int(get_submodule(core, VLM).config.vocab_size)
        n = int(c.tokenizer_max_length)
        cond: Conditioning = {
            "images": torch.randn(batch, cams, 3, h, wd, generator=generator).clamp(-1, 1),
            "img_masks": torch.ones(batch, cams, dtype=torch.bool),
            "lang_tokens": torch.randint(0, vocab, (batch, n), generator=generator),
            "lang_masks": torch.ones(batch, n, dtype=torch.bool),
        }
        if not self.is_pi05(policy):
            cond["state"] = torch.randn(batch, core.state_proj.in_features, generator=generator)
        cond = {k: v.to(w.device, w.dtype) if v.is_floating_point() else v.to(w.device)
                for k, v in cond.items()}
        sample = torch.randn(batch, *self.action_shape(policy), generator=generator)
        t = 0.001 + 0.999 * torch.rand(batch, generator=generator)
        return DenoiserInputs(sample.to(w.device, w.dtype), t.to(w.device), cond)

    # ---- (d) physical removal ----------------------------------------------------------------
    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """Both towers: ``self_attn.layer_idx`` renumbered 0..depth-1 (expert layer j reads the
        cache slot VLM layer j fills) and ``config.num_hidden_layers = depth``."""
        _, core = _core(policy)
        for tower in _towers(core):
            if len(tower.layers) != depth:
                raise InvalidValue("pi0 towers", f"{depth} layers each (cut in pairs)",
                                   len(tower.layers))
            for j, layer in enumerate(tower.layers):
                layer.self_attn.layer_idx = j
            config = getattr(tower, "config", None)
            if isinstance(getattr(config, "num_hidden_layers", None), int):
                config.num_hidden_layers = depth

    def presets(self) -> dict[str, Callable[..., Any]]:
        """``lerobot-pi0`` / ``lerobot-pi05``: LeRobot's default sizes (random weights)."""
        from .presets import PRESETS

        return {k: v for k, v in PRESETS.items() if k in ("lerobot-pi0", "lerobot-pi05")}


def schedule_for(policy: nn.Module) -> Any:
    """The teacher's schedule read off a LeRobot policy: the DDPM scheduler of a diffusion
    multi_task_dit, ``FlowSchedule(num_integration_steps, "data_at_1")`` for its flow objective,
    ``FlowSchedule(num_inference_steps)`` (noise at ``t = 1``) for pi0 / pi0.5.

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit, build_pi0
    >>> schedule_for(build_multi_task_dit("small")).num_steps, schedule_for(build_pi0("small"))
    (100, FlowSchedule(num_steps=10, time_convention='noise_at_1', time_scale=1.0, shift=1.0))
    """
    from policyprune.sampling import DiscreteSchedule, FlowSchedule

    if LeRobotPi0Adapter().matches(policy):
        return FlowSchedule(int(_core(policy)[1].config.num_inference_steps))
    if LeRobotMultiTaskDiTAdapter().matches(policy):
        return DiscreteSchedule.from_scheduler(policy.objective.noise_scheduler)
    if LeRobotMultiTaskDiTFlowAdapter().matches(policy):
        return FlowSchedule(int(policy.config.num_integration_steps), "data_at_1")
    raise InvalidType("policy", "a LeRobot multi_task_dit or pi0 / pi0.5 policy",
                      type(policy).__name__)
