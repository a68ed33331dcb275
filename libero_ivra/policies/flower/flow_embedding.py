"""The ``<Flow>`` embedding from the base Florence-2 token-embedding table.

FLOWER's ``_create_prompt_embed`` adds ``<Flow>`` to the freshly loaded microsoft/Florence-2-large
with ``resize_token_embeddings`` and keeps the new row as ``prompt_embeds``, which is never saved
(flower.md Addendum). transformers >= 4.46 initialises that row from the float32 mean of the
table's rows: it samples around the mean with ``1e-9 *`` the rows' covariance when that is
positive definite (a spread of about 3e-5 standard deviations, from a draw that cannot be
replayed), else takes the mean itself. The mean is what this module computes. The fine-tuned
table in a checkpoint has moved in training (not frozen, weight decay), so its mean is only a
stand-in (``FLOWER.use_vocabulary_mean_flow_embedding``).

The base weights are read from ``model.safetensors`` when there is one; a pickled
``pytorch_model.bin`` is read only through ``torch.load(weights_only=True)``, which refuses
anything but tensors.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from libero_ivra.errors import UserError

#: Where the token embeddings sit: Microsoft's remote-code naming, then transformers' native one.
TABLE_KEYS = (
    "language_model.model.shared.weight",
    "language_model.model.encoder.embed_tokens.weight",
    "model.language_model.shared.weight",
    "model.language_model.encoder.embed_tokens.weight",
)


def _read_table(path: Path) -> torch.Tensor:
    if path.suffix == ".safetensors":
        try:
            with safe_open(path, framework="pt") as f:
                key = next((k for k in TABLE_KEYS if k in f.keys()), None)
                if key is not None:
                    return f.get_tensor(key)
        except SafetensorError as e:
            raise UserError(f"<Flow> embedding source {path} is not a readable safetensors file: {e}") from None
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except (pickle.UnpicklingError, RuntimeError, OSError) as e:
            raise UserError(f"<Flow> embedding source {path} is not a plain tensor file: {str(e).splitlines()[0]}") from None
        key = next((k for k in TABLE_KEYS if isinstance(state, dict) and k in state), None)
        if key is not None:
            return state[key]
    raise UserError(f"<Flow> embedding source {path} holds no Florence-2 token embeddings ({TABLE_KEYS[0]} or alike)")


def base_table_mean(path: Path, rows: int, width: int) -> torch.Tensor:
    """Float32 mean of the first ``rows`` rows of the base token-embedding table in ``path``.

    ``rows`` is the vocabulary before ``<Flow>`` was added (the checkpoint's rows minus one); a
    native conversion that padded the table to a multiple of 64 keeps those rows first.
    """
    table = _read_table(Path(path))
    if table.dim() != 2 or table.shape[1] != width or table.shape[0] < rows:
        raise UserError(
            f"<Flow> embedding source {path}: token embeddings of shape {tuple(table.shape)} do not fit this "
            f"checkpoint's {rows} rows of width {width}"
        )
    return table[:rows].to(torch.float32).mean(dim=0)
