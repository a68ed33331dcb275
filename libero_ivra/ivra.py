"""IVRA: training-free visual-token relation guidance (Park et al.).

Affinity weights come from the model's own vision-encoder patch features; at a chosen
language-model layer each visual token becomes a convex blend of itself and its
affinity-weighted average over the visual tokens of the same image.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from libero_ivra.presets import IVRAConfig

def affinity_weights(features: torch.Tensor, clip_negative: bool = True, eps: float = 1e-6) -> torch.Tensor:
    """Row-normalised cosine affinity between the patches of each image.

    features: ``[B, N, d]`` or ``[B, V, N, d]`` (V images per sample), any float dtype.
    Returns float32 weights ``[B, N, N]`` (or ``[B, V, N, N]``) with rows summing to 1.

    The cosine is computed in float32 whatever the model dtype (as the released code does),
    so bf16 rounding never enters the weights.

    clip_negative=True (the paper): ``w_ij = max(A_ij, 0) / sum_k max(A_ik, 0)``. A row whose
    clipped sum is at most ``eps`` (only an all-zero feature vector gets there, since
    ``A_ii = 1`` otherwise) has no defined affinity; it becomes the one-hot self weight so
    that the token is left as it is rather than shrunk towards zero.
    clip_negative=False (the released FLOWER code): ``w_ij = A_ij / max(sum_k A_ik, eps)``;
    rows sum to 1 wherever the raw row sum exceeds ``eps``, and weights may be negative.
    """
    if features.dim() not in (3, 4):
        raise ValueError(f"features must be [B, N, d] or [B, V, N, d], got shape {tuple(features.shape)}")
    unit = F.normalize(features.float(), dim=-1, eps=eps)
    cosine = unit @ unit.transpose(-1, -2)
    if not clip_negative:
        return cosine / cosine.sum(dim=-1, keepdim=True).clamp_min(eps)
    positive = cosine.clamp_min(0.0)
    row_sum = positive.sum(dim=-1, keepdim=True)
    weights = positive / row_sum.clamp_min(eps)
    eye = torch.eye(cosine.shape[-1], dtype=weights.dtype, device=weights.device)
    return torch.where(row_sum > eps, weights, eye)


def ivra_mix(tokens: torch.Tensor, weights: torch.Tensor, lam: float) -> torch.Tensor:
    """Blend each visual token with its affinity-weighted average: ``(1-lam) v + lam W v``.

    tokens: ``[B, N, D]`` or ``[B, V, N, D]``; weights: ``[B, N, N]`` or ``[B, V, N, N]``.
    The pooling and the blend run in float32 and the result is cast back to ``tokens.dtype``,
    so a bf16 model gets one rounding instead of one per operation; lam=0 returns the tokens
    bit for bit.
    """
    if tokens.dim() not in (3, 4):
        raise ValueError(f"tokens must be [B, N, D] or [B, V, N, D], got shape {tuple(tokens.shape)}")
    expected = (*tokens.shape[:-1], tokens.shape[-2])
    if tuple(weights.shape) != expected:
        raise ValueError(f"weights must have shape {expected} for tokens {tuple(tokens.shape)}, got {tuple(weights.shape)}")
    if not 0.0 <= float(lam) <= 1.0:
        raise ValueError(f"IVRA lambda must lie in [0, 1], got {lam}")
    values = tokens.float()
    pooled = weights.to(device=values.device, dtype=torch.float32) @ values
    return ((1.0 - lam) * values + lam * pooled).to(tokens.dtype)


# Child-module names that identify a block layout. Matching the full set (not a subset)
# keeps look-alikes with extra norms (e.g. Gemma's sandwich norms, where the residual
# stream is not where these hooks assume it is) out of the structured layouts.
_PRE_NORM_CHILDREN = frozenset({"input_layernorm", "self_attn", "post_attention_layernorm", "mlp"})
_POST_NORM_CHILDREN = frozenset({"self_attn", "self_attn_layer_norm", "fc1", "fc2", "final_layer_norm"})

_GENERIC_POSITIONS = ("P0", "output")


def _block_layout(layer: nn.Module) -> str:
    """'pre_norm' (Llama decoder layer), 'post_norm' (BART encoder layer) or 'generic'."""
    names = {name for name, _ in layer.named_children()}
    if names == _PRE_NORM_CHILDREN:
        return "pre_norm"
    if names - {"activation_fn"} == _POST_NORM_CHILDREN:
        return "post_norm"
    return "generic"


def resolve_layers(n_layers: int, requested: tuple[int, ...]) -> tuple[int, ...]:
    """Map possibly negative indices onto ``range(n_layers)``; they must stay consecutive. A policy's
    check before any episode (``check_policy``) calls it with the layer count its checkpoint config names."""
    resolved = []
    for index in requested:
        if not -n_layers <= index < n_layers:
            raise ValueError(f"IVRA layer {index} is out of range for a model with {n_layers} layers")
        resolved.append(index % n_layers)
    ordered = sorted(resolved)
    if len(set(ordered)) != len(ordered) or any(b - a != 1 for a, b in zip(ordered, ordered[1:])):
        raise ValueError(f"IVRA layers {list(requested)} resolve to {ordered}, which are not distinct consecutive layers")
    return tuple(ordered)


@dataclass
class _Spans:
    """The visual spans of one batch, as flat (sample, position) index pairs."""

    batch_index: torch.Tensor  # [B, V*N]
    positions: torch.Tensor  # [B, V*N]
    weights: torch.Tensor  # [B, V, N, N]
    end: int  # a pass must cover positions [0, end) to contain every span

    @classmethod
    def build(cls, starts: torch.Tensor, weights: torch.Tensor) -> "_Spans":
        if starts.dim() != 2 or starts.dtype.is_floating_point or starts.dtype == torch.bool:
            raise ValueError(f"starts must be an integer tensor [B, V], got {starts.dtype} {tuple(starts.shape)}")
        if weights.dim() != 4 or weights.shape[-1] != weights.shape[-2] or weights.shape[:2] != starts.shape:
            raise ValueError(f"weights must be [B, V, N, N] matching starts {tuple(starts.shape)}, got {tuple(weights.shape)}")
        n_patches = weights.shape[-1]
        starts = starts.to(device="cpu", dtype=torch.long)
        if (starts < 0).any():
            raise ValueError("visual span starts must be non-negative")
        if (starts[:, 1:] - starts[:, :-1] < n_patches).any():
            raise ValueError(f"the images of a sample must be given in order and must not overlap ({n_patches} patches each)")
        positions = (starts[:, :, None] + torch.arange(n_patches)).flatten(1)
        batch_index = torch.arange(starts.shape[0])[:, None].expand_as(positions)
        return cls(batch_index, positions, weights, int(starts.max()) + n_patches)

    def on(self, device: torch.device) -> "_Spans":
        if self.positions.device == device:
            return self
        return _Spans(self.batch_index.to(device), self.positions.to(device), self.weights.to(device), self.end)


def _hidden_from_args(args: tuple, kwargs: dict) -> torch.Tensor:
    return args[0] if args else kwargs["hidden_states"]


def _with_hidden(args: tuple, kwargs: dict, hidden: torch.Tensor) -> tuple[tuple, dict]:
    if args:
        return (hidden, *args[1:]), kwargs
    return args, {**kwargs, "hidden_states": hidden}


def _hidden_from_output(output: Any, layer: nn.Module) -> torch.Tensor:
    if isinstance(output, torch.Tensor):
        return output
    if isinstance(output, (tuple, list)) and output and isinstance(output[0], torch.Tensor):
        return output[0]
    raise TypeError(f"IVRA cannot find the hidden states in the output of {type(layer).__name__} ({type(output).__name__})")


def _with_output_hidden(output: Any, hidden: torch.Tensor) -> Any:
    if isinstance(output, torch.Tensor):
        return hidden
    return type(output)((hidden, *output[1:]))


class IVRAInjector:
    """Applies the IVRA mix inside chosen layers of a model's block list, through hooks.

    Positions, per block layout (x = block input, every other name is the block's own module):

    pre-norm, Llama ``LlamaDecoderLayer``: ``h = x + attn(ln1(x)); out = h + mlp(ln2(h))``
      P0      x: both the residual and ``ln1``'s input (the paper's choice).
      P1      ``ln1(x)``, the self-attention input only; the residual keeps x.
      P2      ``attn(ln1(x))``, the attention output before the residual add.
      P3      ``h``, the residual stream after attention, so both the residual and ``ln2`` see
              the mixed value. A pre-hook on ``ln2`` would not reach the residual, so the
              attention output is shifted by ``mix(h) - h`` on the visual spans instead
              (exact up to one rounding in the model dtype).
      P4      ``ln2(h)``, the MLP input only; the residual keeps h.
      output  ``out``, the block output.
    post-norm, BART ``BartEncoderLayer``: ``h = ln1(x + attn(x)); out = ln2(h + fc2(act(fc1(h))))``
      P0      x, both the residual and the attention input.
      P1      the self-attention input only. Without a pre-norm its value is x itself, but
              the residual keeps the unmixed x, so unlike P0 the mix reaches the block output
              only through attention.
      P2      ``attn(x)``, the attention output before dropout and the residual add.
      P3      ``h = ln1(...)``, the residual stream after attention and its layer norm.
      P4      the MLP input (``fc1``'s input). Its value is h (as at P3), but the residual
              keeps the unmixed h, so the mix reaches the output only through the MLP.
      output  ``out``, the block output (what the released FLOWER code mixes after the last
              encoder layer).
    generic blocks: P0 (block input) and output (block output) only.

    Hooks are attached at construction when the config is enabled and stay inert outside
    ``visual_tokens``; ``remove`` detaches them.
    """

    def __init__(self, layers: nn.ModuleList, config: IVRAConfig):
        self.config = config
        self.layer_indices: tuple[int, ...] = ()
        self._handles: list[torch.utils.hooks.RemovableHandle] = []
        self._spans: _Spans | None = None
        self._block_inputs: dict[int, torch.Tensor] = {}
        self._removed = False
        if not config.enabled:
            return
        self.layer_indices = resolve_layers(len(layers), config.layers)
        attachers = [(index, self._attacher(layers[index])) for index in self.layer_indices]
        for index, attach in attachers:
            attach(index, layers[index])

    def _attacher(self, layer: nn.Module) -> Callable[[int, nn.Module], None]:
        """Pick how to hook ``layer`` at the configured position; unsupported ones raise first."""
        position = self.config.position
        layout = _block_layout(layer)
        if position == "P0":
            return self._attach_block_input
        if position == "output":
            return self._attach_block_output
        if layout == "generic":
            raise ValueError(
                f"IVRA position {position} needs a Llama-style (pre-norm) or BART-style (post-norm) block; "
                f"{type(layer).__name__} supports only {' and '.join(_GENERIC_POSITIONS)}"
            )
        if position == "P2":
            return self._attach_attention_output
        if layout == "pre_norm":
            return {"P1": self._attach_module_output("input_layernorm"),
                    "P3": self._attach_attention_residual,
                    "P4": self._attach_module_output("post_attention_layernorm")}[position]
        return {"P1": self._attach_module_input("self_attn"),
                "P3": self._attach_module_output("self_attn_layer_norm"),
                "P4": self._attach_module_input("fc1")}[position]

    # Mixing on the active spans.

    def _mixed(self, hidden: torch.Tensor) -> torch.Tensor | None:
        """``hidden`` with its visual spans mixed, or None when this pass is not the prefill."""
        spans = self._spans_for(hidden)
        if spans is None:
            return None
        index = (spans.batch_index, spans.positions)
        return hidden.index_put(index, self._mix_values(hidden, spans))

    def _spans_for(self, hidden: torch.Tensor) -> _Spans | None:
        spans = self._spans
        if spans is None or hidden.dim() != 3 or hidden.shape[1] < spans.end:
            return None
        if hidden.shape[0] != spans.batch_index.shape[0]:
            raise RuntimeError(
                f"IVRA spans were given for {spans.batch_index.shape[0]} samples but the model runs "
                f"{hidden.shape[0]} (beam search or other batch expansion is not supported)"
            )
        spans = spans.on(hidden.device)
        self._spans = spans
        return spans

    def _mix_values(self, hidden: torch.Tensor, spans: _Spans) -> torch.Tensor:
        batch, n_views, n_patches, _ = spans.weights.shape
        tokens = hidden[spans.batch_index, spans.positions].view(batch, n_views, n_patches, hidden.shape[-1])
        mixed = ivra_mix(tokens, spans.weights, self.config.lam)
        return mixed.view(batch, n_views * n_patches, hidden.shape[-1])

    # Hook attachment, one method per mechanism.

    def _attach_block_input(self, index: int, layer: nn.Module) -> None:
        def hook(module, args, kwargs):
            mixed = self._mixed(_hidden_from_args(args, kwargs))
            return None if mixed is None else _with_hidden(args, kwargs, mixed)

        self._handles.append(layer.register_forward_pre_hook(hook, with_kwargs=True))

    def _attach_block_output(self, index: int, layer: nn.Module) -> None:
        self._hook_output(layer, layer)

    def _attach_attention_output(self, index: int, layer: nn.Module) -> None:
        self._hook_output(layer.self_attn, layer)

    def _attach_module_output(self, name: str) -> Callable[[int, nn.Module], None]:
        return lambda index, layer: self._hook_output(getattr(layer, name), layer)

    def _attach_module_input(self, name: str) -> Callable[[int, nn.Module], None]:
        def attach(index: int, layer: nn.Module) -> None:
            self._attach_block_input(index, getattr(layer, name))

        return attach

    def _hook_output(self, module: nn.Module, layer: nn.Module) -> None:
        def hook(module, args, output):
            mixed = self._mixed(_hidden_from_output(output, layer))
            return None if mixed is None else _with_output_hidden(output, mixed)

        self._handles.append(module.register_forward_hook(hook))

    def _attach_attention_residual(self, index: int, layer: nn.Module) -> None:
        """Pre-norm P3: shift the attention output so that ``x + attn`` equals ``mix(x + attn)``."""

        def keep_block_input(module, args, kwargs):
            if self._spans is not None:
                self._block_inputs[index] = _hidden_from_args(args, kwargs)

        def shift_attention(module, args, output):
            block_input = self._block_inputs.pop(index, None)
            attention = _hidden_from_output(output, layer)
            spans = None if block_input is None else self._spans_for(attention)
            if spans is None:
                return None
            residual = block_input + attention
            index_pairs = (spans.batch_index, spans.positions)
            shift = self._mix_values(residual, spans) - residual[index_pairs]
            shifted = attention.index_put(index_pairs, attention[index_pairs] + shift)
            return _with_output_hidden(output, shifted)

        self._handles.append(layer.register_forward_pre_hook(keep_block_input, with_kwargs=True))
        self._handles.append(layer.self_attn.register_forward_hook(shift_attention))

    # Public controls.

    @contextlib.contextmanager
    def visual_tokens(self, starts: torch.Tensor, weights: torch.Tensor) -> Iterator[None]:
        """Make the hooks act on these visual spans for the passes run inside the context.

        starts: ``[B, V]`` integer offsets of each image's first patch token, per sample
        (left padding moves them). weights: ``[B, V, N, N]`` from ``affinity_weights``, one
        matrix per image, so several images are mixed block-diagonally, never across images.
        Only a pass whose sequence covers every span (the prefill) is mixed; KV-cache decode
        steps are shorter and pass through untouched.
        """
        if not self.config.enabled:
            yield
            return
        if self._removed:
            raise RuntimeError("this IVRA injector has been removed")
        if self._spans is not None:
            raise RuntimeError("IVRA visual_tokens contexts cannot be nested")
        self._spans = _Spans.build(starts, weights)
        try:
            yield
        finally:
            self._spans = None
            self._block_inputs.clear()

    def remove(self) -> None:
        """Detach every hook; the model then behaves exactly as before the injector."""
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        self._block_inputs.clear()
        self._removed = True
