"""The policy presets: one TOML file per model (``policies/*.toml``): its kind, protocol, checkpoint
per suite, IVRA defaults and model settings."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from typing import Any

from libero_ivra.errors import UserError, shorten
from libero_ivra.kinds import PLUMBING_KINDS, check_kind
from libero_ivra.presets.ivra_config import IVRAConfig
from libero_ivra.presets.protocol import PRESET_FIELDS, Protocol, read_protocol
from libero_ivra.presets.reading import check_keys, check_name, package_files, resolve, typed
from libero_ivra.presets.suite import Suite, natural_order

#: Numerics modes of a model policy (``[model] numerics``): ``strict`` decodes every sample in a
#: forward of its own, so its action never depends on which episodes share its batch (the
#: reference evaluates one episode at a time); ``fast`` batches the samples of a step into one
#: padded forward.
NUMERICS_MODES = ("strict", "fast")
DEFAULT_NUMERICS = "strict"


@dataclass(frozen=True)
class PolicyPreset:
    """A model preset: protocol overrides, checkpoint per suite, IVRA defaults, model settings."""

    name: str
    kind: str  # a built-in kind ("openvla", "flower", "zero", ...) or a class by import path "module.path:ClassName"
    protocol: Protocol
    checkpoints: dict[str, str] = field(default_factory=dict)
    ivra: IVRAConfig = field(default_factory=IVRAConfig)
    model: dict[str, Any] = field(default_factory=dict)

    def checkpoint_for(self, suite: Suite) -> str | None:
        return self.checkpoints.get(suite.checkpoint_suite)

    @property
    def numerics(self) -> str | None:
        """The numerics mode of a model preset; None for the plumbing policies."""
        return None if self.kind in PLUMBING_KINDS else self.model["numerics"]

    def with_numerics(self, numerics: str) -> "PolicyPreset":
        """This preset in another numerics mode (plumbing policies have none and stay as they are)."""
        mode = check_numerics(numerics, "--numerics")
        if self.kind in PLUMBING_KINDS:
            return self
        return replace(self, model={**self.model, "numerics": mode})


def check_numerics(value: Any, what: str) -> str:
    """``value`` if it names a numerics mode, else a UserError naming the modes."""
    if value not in NUMERICS_MODES:
        raise UserError(f"{what} must be {' or '.join(NUMERICS_MODES)}, got {value!r}")
    return value


def policy_names() -> list[str]:
    return sorted(package_files("policies"))


PRESET_KEYS = ("name", "kind", "protocol", "checkpoints", "ivra", "model")


def load_policy_preset(name_or_path: str) -> PolicyPreset:
    name, d = resolve(name_or_path, "policies", "model", natural_order)
    what = f"model preset {shorten(name_or_path)!r}"
    check_keys(d, PRESET_KEYS, what)
    protocol = read_protocol(typed(d, "protocol", dict, what), what)
    checkpoints = dict(typed(d, "checkpoints", dict, what, default={}))
    if not all(isinstance(v, str) and v for v in checkpoints.values()):
        raise UserError(f"{what}: [checkpoints] maps benchmark names to checkpoint folders or hub ids")
    try:
        kind = check_kind(typed(d, "kind", str, what, default=name), what)
        model = dict(typed(d, "model", dict, what, default={}))
        if kind not in PLUMBING_KINDS:
            # Stated in every model preset's settings (and so in the policy hash), default or not.
            model["numerics"] = check_numerics(model.get("numerics", DEFAULT_NUMERICS), f"model preset {name!r}: numerics")
        elif "numerics" in model:  # plumbing policies have no numerics, but a value given must still be one
            check_numerics(model["numerics"], f"model preset {name!r}: numerics")
        return PolicyPreset(
            name=check_name(typed(d, "name", str, what, default=name), f"{what}: 'name'"),
            kind=kind,
            protocol=protocol,
            checkpoints=checkpoints,
            ivra=IVRAConfig.from_dict(typed(d, "ivra", dict, what, default={})),
            model=model,
        )
    except (TypeError, ValueError) as e:
        raise UserError(f"{what}: {e}") from None


def _value(v: Any) -> str:
    """A TOML value: strings, numbers, booleans and lists of them are written as JSON writes them."""
    return json.dumps(list(v) if isinstance(v, tuple) else v)


def preset_toml(preset: PolicyPreset) -> str:
    """The whole preset as a TOML file, every default written out: ``load_policy_preset`` reads it back
    as the same preset (``libero-ivra preset show NAME``, a starting point for one's own)."""
    protocol = {f.name: getattr(preset.protocol, f.name) for f in fields(Protocol) if f.name in PRESET_FIELDS}
    steps = dict(protocol.pop("suite_max_steps"))
    lines = [f"name = {_value(preset.name)}", f"kind = {_value(preset.kind)}", "", "[protocol]"]
    for key, v in protocol.items():
        unset = "the limits of [protocol.suite_max_steps] apply, else the suite's" if steps else "the suite's applies"
        lines.append(f"{key} = {_value(v)}" if v is not None else f"# {key} is unset: {unset}")
    if steps:
        lines += ["", "[protocol.suite_max_steps]"] + [f"{k} = {v}" for k, v in steps.items()]
    lines += ["", "[checkpoints]"] + [f"{k} = {_value(v)}" for k, v in preset.checkpoints.items()]
    lines += ["", "[model]"] + [f"{k} = {_value(v)}" for k, v in preset.model.items()]
    ivra = {k: v for k, v in preset.ivra.to_dict().items() if k != "enabled"}  # --ivra turns it on, never a preset
    lines += ["", "[ivra]"] + [f"{k} = {_value(v)}" for k, v in ivra.items()]
    return "\n".join(lines) + "\n"
