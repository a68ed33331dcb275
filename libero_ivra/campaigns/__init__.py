"""Campaigns: what runs many runs and judges them.

Paired A/B runs (``ab``), the nightly matrix (``nightly``), accepted baselines (``baselines``) and
the history of nights (``history``). Campaigns use ``run/`` to execute and hand data objects to
``report/``, which only renders them; ``reports.rerender`` rebuilds a report folder from the store.
"""
