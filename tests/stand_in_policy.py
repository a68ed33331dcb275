"""A test stand-in for a model policy that takes IVRA: uniform random actions, seeded from the episode key.

The campaigns' tests (A/B, nightly, reports) need a cheap policy that accepts ``--ivra``; the plumbing
``random`` policy refuses it, since IVRA cannot change what it does. This class declares IVRA support so
that the pairing machinery runs end to end; IVRA on or off it acts the same, which is what those tests
measure nothing about. Named by import path from ``fixtures/stand-in.toml``.
"""

from __future__ import annotations

from libero_ivra.policies.plumbing import RandomPolicy


class IvraStandIn(RandomPolicy):
    applies_ivra = True  # for the tests of the pairing machinery only: it ignores its IVRA settings

    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        super().__init__(preset.protocol)
