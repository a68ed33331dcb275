"""π0.5's state-in-prompt text, exactly as LeRobot's ``Pi05PrepareStateTokenizerProcessorStep`` builds it.

``processor_pi05.py:55-84`` (lerobot@v0.4.4): the normalised state (float32) is zero-padded to 32
dimensions, then ``np.digitize(x, linspace(-1, 1, 257)[:-1]) - 1``:

- no clipping: a z-score below -1 gives ``-1``, one at or above 0.9921875 gives 255;
- a value exactly on an edge goes to the upper bin (``np.digitize``'s ``right=False``), so every
  zero pad is 128 (``torch.bucketize`` would give 127);
- the pad length is 32 whatever ``max_state_dim`` says: the saved processor step stores ``{}``
  for its config, so a loaded pipeline always uses the step's default.

The prompt is ``f"Task: {task}, State: {bins};\\nAction: "`` (trailing space) with the task
stripped and ``_`` and newlines replaced by spaces. No torch here.
"""

from __future__ import annotations

import numpy as np

#: ``Pi05PrepareStateTokenizerProcessorStep.max_state_dim`` default; the saved step loses any other value.
PROMPT_STATE_DIM = 32
BIN_EDGES = np.linspace(-1.0, 1.0, 256 + 1)[:-1]


def state_bins(state_norm: np.ndarray) -> np.ndarray:
    """Bins of a normalised state ``[..., d]`` (d <= 32), zero-padded to 32 -> int64 ``[..., 32]``."""
    state = np.asarray(state_norm, dtype=np.float32)
    if state.shape[-1] > PROMPT_STATE_DIM:
        raise ValueError(f"π0.5 prompts hold at most {PROMPT_STATE_DIM} state dimensions, got {state.shape[-1]}")
    padded = np.zeros((*state.shape[:-1], PROMPT_STATE_DIM), dtype=np.float32)
    padded[..., : state.shape[-1]] = state
    return (np.digitize(padded, bins=BIN_EDGES) - 1).astype(np.int64)


def clean_task(task: str) -> str:
    return task.strip().replace("_", " ").replace("\n", " ")


def build_prompt(task: str, bins: np.ndarray) -> str:
    """``Task: ..., State: b0 b1 ... b31;\\nAction: `` for one sample."""
    state = " ".join(str(int(b)) for b in np.asarray(bins).reshape(-1))
    return f"Task: {clean_task(task)}, State: {state};\nAction: "
