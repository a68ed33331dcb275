"""Configuration data: suite protocols, policy presets and IVRA settings.

Suite protocols (``suites/*.toml``) and policy presets (``policies/*.toml``) are data shipped in
this package (linked from the repository top as ``suites/`` and ``policies/``) and found by
name; a path to a TOML file works too. Nothing here imports torch: the store, the spec, the
reports and the simulator workers read these objects without paying for it.

One module per kind of data: ``ivra_config`` (IVRA settings), ``suite`` (suites), ``protocol``
(protocols), ``policy_preset`` (policy presets), over ``reading`` (the TOML reading they share).
"""

from libero_ivra.kinds import PLUMBING_KINDS
from libero_ivra.presets.ivra_config import POSITIONS, SPANS, IVRAConfig
from libero_ivra.presets.policy_preset import (DEFAULT_NUMERICS, NUMERICS_MODES, PRESET_KEYS, PolicyPreset,
                                               check_numerics, load_policy_preset, policy_names, preset_toml)
from libero_ivra.presets.protocol import (CAMERAS, INSTRUCTION_SOURCES, LAYOUT_REPLAY, LAYOUTS, PRESET_FIELDS,
                                          RECORDED_BEFORE_SETTINGS, REFERENCE_LOOPS, REQUIRED_FIELDS, SIMULATORS,
                                          STATE_KEYS, Protocol,
                                          read_protocol)
from libero_ivra.presets.reading import MAX_IMAGE_SIZE, MAX_SEED, MAX_STEPS, MAX_WAIT_STEPS, check_name, check_range
from libero_ivra.presets.suite import (STANDARD_SUITES, SUITE_KEYS, Suite, benchmark_name, load_suite, suite_for_benchmark,
                                       suite_names)

__all__ = [
    "CAMERAS", "DEFAULT_NUMERICS", "INSTRUCTION_SOURCES", "IVRAConfig", "LAYOUT_REPLAY", "LAYOUTS", "MAX_IMAGE_SIZE",
    "MAX_SEED", "MAX_STEPS",
    "MAX_WAIT_STEPS", "NUMERICS_MODES", "PLUMBING_KINDS", "POSITIONS", "PRESET_FIELDS", "PRESET_KEYS", "PolicyPreset",
    "Protocol", "RECORDED_BEFORE_SETTINGS", "REFERENCE_LOOPS", "REQUIRED_FIELDS", "SIMULATORS", "SPANS", "STANDARD_SUITES",
    "STATE_KEYS", "SUITE_KEYS",
    "Suite", "benchmark_name", "check_name", "check_numerics", "check_range", "load_policy_preset", "load_suite",
    "policy_names", "preset_toml", "read_protocol", "suite_for_benchmark", "suite_names",
]
