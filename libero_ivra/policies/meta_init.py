"""Building a model without initialising its weights, then loading the checkpoint into place.

Inside ``parameters_on_meta()`` every parameter a module registers is moved to the meta device
(shape and dtype, no storage), so the initialisers that follow (``reset_parameters``, timm's and
transformers' weight init) cost nothing. Buffers are left where they are built: those computed
at construction (rotary ``inv_freq``, RoPE ``cos``/``sin`` tables, position tables) are therefore
exact, as in a normal build. ``assign_tensors`` then puts the checkpoint's tensors in place
(``load_state_dict(assign=True)``), cast to the dtype the module was built in, so a 7B load costs
reading the files rather than drawing 7.5 B random numbers first.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping

import torch
from torch import nn


@contextlib.contextmanager
def parameters_on_meta() -> Iterator[None]:
    """Modules built inside keep their parameters on the meta device (buffers stay real)."""
    register = nn.Module.register_parameter

    def register_on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        register(module, name, param)
        if param is not None and param.device.type != "meta":
            kind = type(param)
            module._parameters[name] = kind(param.to("meta"), requires_grad=param.requires_grad)

    nn.Module.register_parameter = register_on_meta
    try:
        yield
    finally:
        nn.Module.register_parameter = register


def check_untied(model: nn.Module) -> None:
    """Refuse parameters shared under two names: assigning by name would silently untie them."""
    names: dict[int, str] = {}
    for name, param in model.named_parameters(remove_duplicate=False):
        if id(param) in names:
            raise RuntimeError(f"{names[id(param)]} and {name} share one parameter; meta-device loading would untie them")
        names[id(param)] = name


def assign_tensors(model: nn.Module, tensors: Mapping[str, torch.Tensor], device: str | torch.device) -> None:
    """Put ``tensors`` (module names) in place on ``device``, each cast to its entry's dtype in the model."""
    own = model.state_dict(keep_vars=True)
    model.load_state_dict(
        {k: v.to(device=device, dtype=own[k].dtype) for k, v in tensors.items() if k in own}, strict=False, assign=True
    )


def check_materialised(model: nn.Module) -> None:
    """Every parameter and buffer holds data (none left on the meta device)."""
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.device.type == "meta"]
    if left:
        raise RuntimeError(f"{len(left)} tensors were not loaded, e.g. {left[0]}")
