"""Drift guard: environment fingerprint and first-frame differences between two runs.

A run records the versions of the simulator and model stack, the GPU and its driver, and a
hash of the first rendered frames of every episode. Two runs of the same protocol should
agree on all of them; when they do not, their success rates may differ for reasons that
have nothing to do with the policy (the MuJoCo 3.3.3 floor change is such a case).
"""

from __future__ import annotations

from collections.abc import Iterable

from libero_ivra.fingerprint import FieldChange
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import EpisodeRow


def frame_mismatches(before: Iterable[EpisodeRow], after: Iterable[EpisodeRow]) -> list[EpisodeKey]:
    """Shared episode keys whose first-frame hashes are both recorded and differ."""
    hashes = {r.key: r.first_frame_hash for r in before if r.first_frame_hash}
    return sorted(r.key for r in after if r.first_frame_hash and r.key in hashes and hashes[r.key] != r.first_frame_hash)


def _key_text(key: EpisodeKey) -> str:
    return f"{key.suite} task {key.task_id} trial {key.trial}"


def drift_warnings(subject: str, reference: str, changes: list[FieldChange], mismatches: list[EpisodeKey],
                   shared: int) -> list[str]:
    """Readable warning lines; ``subject`` and ``reference`` name the runs compared."""
    lines = []
    if changes:
        diffs = ", ".join(f"{c.field} {c.before or 'unknown'} -> {c.after or 'unknown'}" for c in changes)
        lines.append(f"environment drift: {subject} ran with a different environment than {reference}: {diffs}")
    if mismatches:
        shown = "; ".join(_key_text(k) for k in mismatches[:5])
        more = f" and {len(mismatches) - 5} more" if len(mismatches) > 5 else ""
        lines.append(f"rendering drift: {subject} saw different first frames than {reference} on "
                     f"{len(mismatches)} of {shared} shared episodes ({shown}{more})")
    return lines
