"""Regenerate docs/images/sweep-planted.png: the sweep report of a PLANTED store (made-up outcomes).

    PYTHONPATH=. python docs/images/sweep_example.py

No simulator or model runs: a baseline and six IVRA settings on LIBERO-Goal (10 tasks x 50
trials) get outcomes drawn from fixed success probabilities, then the normal sweep report is
built from the store and screenshotted with headless Chromium.
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

import numpy as np

from libero_ivra.fingerprint import environment_fingerprint
from libero_ivra.report.sweep import sweep
from libero_ivra.report.writer import write_sweep
from libero_ivra.spec import build_spec
from libero_ivra.store import STORE_NAME, EpisodeRecord, Store

IMAGE = Path(__file__).parent / "sweep-planted.png"
# (layer, lambda): planted chance that IVRA flips a baseline failure to success / a success to failure
PLANTED = {(19, 0.3): (0.08, 0.03), (19, 0.7): (0.05, 0.08), (20, 0.3): (0.20, 0.02),
           (20, 0.7): (0.10, 0.04), (21, 0.3): (0.06, 0.04), (21, 0.7): (0.03, 0.10)}


def _store_run(store: Store, spec, outcomes: dict) -> str:
    run = f"{spec.label}-{spec.spec_hash[:8]}-planted"
    store.create_run(run, spec.to_dict(), spec.spec_hash, spec.policy_hash, spec.protocol_hash,
                     environment_fingerprint())
    for key, ok in outcomes.items():
        store.add_episode(run, EpisodeRecord(key, ok, 100, 0.0, None, key.seed(), np.zeros((1, 7)), "planted"))
    store.mark_ended(run)
    return run


def main() -> None:
    rng = np.random.default_rng(0)
    folder = Path(tempfile.mkdtemp(prefix="sweep-planted-"))
    common = dict(suite="goal", model="openvla", checkpoint=str(folder))  # named by the runs, never loaded
    with Store.open(folder / STORE_NAME, create=True) as store:
        base_spec = build_spec(**common)
        base = {k: bool(rng.random() < 0.79) for k in base_spec.episode_keys()}  # the published 79.2 %
        baseline = _store_run(store, base_spec, base)
        cells = []
        for (layer, lam), (gain, loss) in PLANTED.items():
            flips = rng.random(len(base))
            outcome = {k: (f >= loss) if ok else (f < gain) for (k, ok), f in zip(base.items(), flips)}
            cells.append(_store_run(store, build_spec(**common, ivra=True, ivra_layers=(layer,), ivra_lambda=lam),
                                    outcome))
        html = write_sweep(folder / "sweep", folder / STORE_NAME, sweep(store, [(baseline, cells)]))
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--user-data-dir={folder / 'profile'}", f"--screenshot={IMAGE.resolve()}",
                    "--window-size=1000,900", html.resolve().as_uri()], check=True, capture_output=True)
    print(f"wrote {IMAGE} from {html}")


if __name__ == "__main__":
    main()
