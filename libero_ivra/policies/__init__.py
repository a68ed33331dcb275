"""Policies: the contract (base.py), built-in plumbing policies, and the model wrappers.

``locate_checkpoint(preset, suite, checkpoint)`` (``libero_ivra.checkpoints``, re-exported here)
turns a checkpoint value into a folder for every model kind without importing model code; it
lives above the run spec, which calls it, so the spec never imports this package.
``build_policy(spec, options)`` is the one entry point to a policy. It resolves the device
(``auto`` -> CUDA when available) and the checkpoint, then calls the model package's
``build_policy(preset, *, suite, checkpoint, ivra, device)`` with a resolved
``hub.Checkpoint`` and ``torch.device``; a spec with a ``server`` gets a ``remote.RemotePolicy``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from libero_ivra.checkpoints import locate_checkpoint
from libero_ivra.errors import UserError, describe
from libero_ivra.kinds import (CHECKPOINT_FILES, IMPORT_PATH_FORM, MODEL_KINDS, PLUMBING_KINDS, REMOTE_KIND, check_kind,
                               is_import_path,
                               kind_names, takes_ivra)
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies.base import Policy

__all__ = ["CHECKPOINT_FILES", "IMPORT_PATH_FORM", "MODEL_KINDS", "Policy", "build_policy", "check_kind",
           "check_policy", "is_import_path", "kind_names", "loaded_sources", "locate_checkpoint", "policy_class",
           "takes_ivra"]

if TYPE_CHECKING:
    from pathlib import Path

    from libero_ivra.hub import Checkpoint
    from libero_ivra.spec import RunSpec


def policy_class(kind: str) -> type[Policy]:
    """The ``Policy`` subclass an import-path kind names; a UserError when it cannot be had."""
    module_name, _, name = kind.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise UserError(f"policy kind {kind!r}: cannot import {module_name!r} ({e}); is it on PYTHONPATH?") from None
    except SyntaxError as e:
        raise UserError(f"policy kind {kind!r}: {e.filename}:{e.lineno}: SyntaxError: {e.msg}") from None
    except (Exception, SystemExit) as e:  # noqa: BLE001 - one's own module: one line, not its traceback
        raise UserError(f"policy kind {kind!r}: importing {module_name!r} raised {describe(e)}") from None
    cls = getattr(module, name, None)
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise UserError(f"policy kind {kind!r}: {module_name} has no Policy subclass {name!r}")
    return cls


def loaded_sources(kind: str, folder: Path) -> dict[str, tuple[Checkpoint, tuple[str, ...]]]:
    """The folders a model kind reads besides its checkpoint ``folder`` (a LeRobot kind's base VLM or
    tokenizer), each with the files read from it: ``{role: (checkpoint, patterns)}``."""
    if kind not in MODEL_KINDS:
        return {}
    sources = getattr(importlib.import_module(f"libero_ivra.policies.{kind}"), "loaded_sources", None)
    return sources(folder) if sources else {}


def _device(preset, device_name: str):
    """The torch device a policy runs on; a named device must exist, for every policy (plumbing ones
    included, which run on the CPU whatever is named)."""
    from libero_ivra.policies.device import resolve_device

    if preset.kind in PLUMBING_KINDS and device_name in ("auto", "cpu"):
        return None
    return resolve_device(device_name)


def _own_class(spec: RunSpec) -> type[Policy]:
    """The class an import-path kind names, refused with IVRA on when it does not apply it."""
    cls = policy_class(spec.preset.kind)
    if spec.ivra.enabled and not getattr(cls, "applies_ivra", False):
        raise UserError(f"policy {spec.preset.kind} does not apply IVRA (its class sets no applies_ivra = True): "
                        "run it without --ivra")
    return cls


def check_policy(spec: RunSpec, options: ExecutionOptions | None = None) -> None:
    """Everything ``build_policy`` would refuse that is known without loading weights: the device, the
    checkpoint, the model's config files and IVRA against the model's layer count (the model package's
    ``check_policy``), one's own class. A campaign calls it on every arm before its first episode. A served
    arm (``--server``) is the server's to load and check."""
    preset = spec.preset
    if spec.server:
        return
    _device(preset, (options or ExecutionOptions()).device)
    if preset.kind in PLUMBING_KINDS:
        return
    checkpoint = locate_checkpoint(preset, spec.suite, spec.checkpoint)
    if is_import_path(preset.kind):
        _own_class(spec)
        return
    module = importlib.import_module(f"libero_ivra.policies.{preset.kind}")
    module.check_policy(preset, suite=spec.suite, checkpoint=checkpoint, ivra=spec.ivra)


def build_policy(spec: RunSpec, options: ExecutionOptions | None = None) -> Policy:
    """Instantiate the policy a run spec names, on the device the execution options name."""
    preset = spec.preset
    device_name = (options or ExecutionOptions()).device
    if spec.server:  # the server loads the checkpoint, on its own device
        from libero_ivra.policies.remote import RemotePolicy, foreign_policy

        return foreign_policy(spec) if preset.kind == REMOTE_KIND else RemotePolicy(spec)
    if preset.kind in PLUMBING_KINDS:
        from libero_ivra.policies.plumbing import RandomPolicy, ZeroPolicy

        _device(preset, device_name)
        return (ZeroPolicy if preset.kind == "zero" else RandomPolicy)(preset.protocol)
    checkpoint = locate_checkpoint(preset, spec.suite, spec.checkpoint)
    device = _device(preset, device_name)
    if is_import_path(preset.kind):
        cls = _own_class(spec)
        try:
            return cls(preset, suite=spec.suite, checkpoint=checkpoint, ivra=spec.ivra, device=device)
        except UserError:
            raise
        except (Exception, SystemExit) as e:  # noqa: BLE001 - one's own class: one line, not its traceback
            raise UserError(f"policy {preset.kind}: building it raised {describe(e)}") from None
    module = importlib.import_module(f"libero_ivra.policies.{preset.kind}")
    return module.build_policy(preset, suite=spec.suite, checkpoint=checkpoint, ivra=spec.ivra, device=device)
