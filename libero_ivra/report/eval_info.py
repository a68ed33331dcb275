"""A stored run in LeRobot's ``eval_info.json`` layout, so scripts written for ``lerobot-eval`` read our runs.

The layout is lerobot@v0.4.4's ``eval_policy_all`` (src/lerobot/scripts/lerobot_eval.py:680-803; ``eval_main``
writes it, 576-577):
``per_task`` (one entry per task: ``task_group``, ``task_id``, ``metrics`` with the per-episode lists
``sum_rewards``, ``max_rewards``, ``successes``, ``video_paths``), ``per_group`` (per suite:
``avg_sum_reward``, ``avg_max_reward``, ``pc_success``, ``n_episodes``, ``video_paths``) and
``overall`` (the same plus ``eval_s`` and ``eval_ep_s``). What we add, where LeRobot's readers do not look:
each task's ``metrics`` also holds the group aggregates of its own episodes, each task entry a
``per_episode`` list in ``eval_policy``'s per-episode layout (``episode_ix``, ``sum_reward``,
``max_reward``, ``success``, ``seed``; lerobot_eval.py:424-440), and the top level names the ``run``.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from libero_ivra.store import EpisodeRow, Store

EVAL_INFO = "eval_info.json"


def _reward(row: EpisodeRow) -> float:
    # LIBERO's reward is sparse, 1.0 on the step its goal holds, which ends the episode (LeRobot's
    # LiberoEnv: terminated = done or is_success, envs/libero.py:328-331): an episode's sum and max
    # reward are 1.0 for a success and 0.0 otherwise. An episode that ended with an error is a failure.
    return 1.0 if row.success and not row.error else 0.0


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else math.nan  # LeRobot's _agg_from_list: nan for no episodes


def _aggregate(rows: list[EpisodeRow]) -> dict[str, Any]:
    rewards = [_reward(r) for r in rows]
    return {"avg_sum_reward": _mean(rewards), "avg_max_reward": _mean(rewards),
            "pc_success": _mean(rewards) * 100 if rows else math.nan, "n_episodes": len(rows),
            "video_paths": [r.video_path for r in rows if r.video_path]}


def eval_info(store: Store, run: str) -> dict[str, Any]:
    """The run's ``eval_info.json`` content. ``eval_s`` spans the run's start to its end (its last
    commit while unfinished); a resumed run's includes the time between its commands."""
    meta = store.get_run(run)
    rows = store.episodes(run)
    by_task: dict[tuple[str, int], list[EpisodeRow]] = defaultdict(list)
    by_group: dict[str, list[EpisodeRow]] = defaultdict(list)
    for r in rows:
        by_task[(r.suite, r.task_id)].append(r)
        by_group[r.suite].append(r)
    per_task = [{
        "task_group": group, "task_id": task,
        "metrics": {"sum_rewards": [_reward(r) for r in task_rows], "max_rewards": [_reward(r) for r in task_rows],
                    "successes": [_reward(r) == 1.0 for r in task_rows],
                    "video_paths": [r.video_path for r in task_rows if r.video_path],
                    **{k: v for k, v in _aggregate(task_rows).items() if k != "video_paths"}},
        "per_episode": [{"episode_ix": r.trial, "sum_reward": _reward(r), "max_reward": _reward(r),
                         "success": _reward(r) == 1.0, "seed": r.seed} for r in task_rows],
    } for (group, task), task_rows in sorted(by_task.items())]
    eval_s = (meta.ended_at or time.time()) - meta.started_at
    overall = _aggregate(rows)
    overall = {**{k: v for k, v in overall.items() if k != "video_paths"}, "eval_s": eval_s,
               "eval_ep_s": eval_s / max(1, len(rows)), "video_paths": overall["video_paths"]}
    return {"per_task": per_task, "per_group": {g: _aggregate(rs) for g, rs in sorted(by_group.items())},
            "overall": overall, "run": run}


def write_eval_info(store_path: Path, run: str) -> Path:
    """Write ``eval_info.json`` beside the store (the latest ``run`` command's run; video paths are
    relative to that folder); returns its path."""
    path = store_path.parent / EVAL_INFO
    with Store.open(store_path) as store:
        info = eval_info(store, run)
    path.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return path
