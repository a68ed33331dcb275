"""Where a checkpoint is (the files each kind needs are in the kind registry, ``libero_ivra.kinds``).

``locate_checkpoint(preset, suite, checkpoint)`` is the one place that turns a checkpoint value
(the run's, else the preset's for the suite; a local folder or a hub id through the Hugging
Face cache) into a folder, for every model kind and without importing model code: the run
spec calls it before anything that depends on the checkpoint, ``policies.build_policy`` to load
it. Resource resolution, above the spec: it imports neither the spec nor the policies.
"""

from __future__ import annotations

from libero_ivra import hub
from libero_ivra.errors import UserError
from libero_ivra.kinds import PLUMBING_KINDS, REMOTE_KIND, check_kind, checkpoint_files, is_import_path
from libero_ivra.presets import PolicyPreset, Suite


def locate_checkpoint(preset: PolicyPreset, suite: Suite, checkpoint: str | None) -> hub.Checkpoint | None:
    """The folder of the checkpoint a policy loads (``checkpoint``, else the preset's for ``suite``); None
    for the plumbing policies and a foreign server's policy, which load nothing here. A hub id comes from the cache or is fetched."""
    if preset.kind in PLUMBING_KINDS or preset.kind == REMOTE_KIND:
        return None
    source = checkpoint or preset.checkpoint_for(suite)
    if is_import_path(preset.kind):  # a policy of one's own loads a checkpoint only when one is named
        return hub.resolve(source, checkpoint_files(preset.kind)) if source else None
    check_kind(preset.kind, f"model preset {preset.name!r}")
    ways_out = (f"pass --checkpoint DIR, or try it without weights: libero-ivra make-tiny {preset.kind} "
                f"tiny/{preset.kind}, then --checkpoint tiny/{preset.kind}")
    if not source:
        raise UserError(f"there is no released {preset.name} checkpoint for {suite.checkpoint_suite}; {ways_out}")
    try:
        return hub.resolve(source, checkpoint_files(preset.kind))
    except UserError as e:
        if checkpoint:  # the user named it: the hub's line says what is wrong with it
            raise
        raise UserError(f"{e} (--checkpoint DIR); without weights: libero-ivra make-tiny {preset.kind} "
                        f"tiny/{preset.kind}, then --checkpoint tiny/{preset.kind}") from None
