"""Nightly regression: run a matrix of configurations, judge each against its baseline.

The nightly store is a folder (default ``~/.cache/libero-ivra/nightly``) holding the
results database ``results.sqlite``, the accepted baselines ``baselines.json``, the runs
of each night ``nights.json`` and the latest report in ``report/``. Every night adds one new run per configuration
(suites x models x IVRA settings), so the store keeps the whole history.
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from libero_ivra.campaigns.baselines import load_baselines
from libero_ivra.campaigns.history import history, record_night
from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.report.compare import Comparison, RunInfo, compare, compare_runs
from libero_ivra.report.writer import write_nightly
from libero_ivra.report.verdict import (
    NO_BASELINE,
    NOT_COMPARABLE,
    ConfigCheck,
    NightlyReport,
    Thresholds,
    Verdict,
    judge,
)
from libero_ivra.store import STORE_NAME, Store
from libero_ivra.spec import RunSpec, build_spec

DEFAULT_STORE = Path("~/.cache/libero-ivra/nightly")

#: Execution options a nightly config may set (the same as ``libero-ivra run``'s).
_EXECUTION_KEYS = {"device", "workers", "batch_size", "backend", "ray_address", "ray_actors", "video"}
_KEYS = {"store", "report", "suites", "models", "ivra", "tasks", "trials", "max_steps", "checkpoints", "servers",
         "regression", *_EXECUTION_KEYS}
_REGRESSION_KEYS = {"alpha", "min_effect", "fail_on_drift"}


@dataclass(frozen=True)
class NightlyConfig:
    """A nightly matrix, read from TOML (see ``nightly.toml`` at the repository top)."""

    store: Path
    report: Path
    suites: tuple[str, ...]
    models: tuple[str, ...]
    ivra: tuple[bool, ...] = (False, True)
    tasks: tuple[int, ...] | None = None
    trials: int | None = None
    max_steps: int | None = None
    execution: ExecutionOptions = field(default_factory=ExecutionOptions)
    checkpoints: dict[str, str] = field(default_factory=dict)
    servers: dict[str, str] = field(default_factory=dict)  # model -> policy server ws://HOST:PORT
    thresholds: Thresholds = field(default_factory=Thresholds)
    fail_on_drift: bool = False

    def specs(self) -> list[RunSpec]:
        """The matrix, validated before anything runs."""
        return [
            build_spec(suite=s, model=m, tasks=self.tasks, trials=self.trials, max_steps=self.max_steps,
                       checkpoint=self.checkpoints.get(m), ivra=on, server=self.servers.get(m))
            for s in self.suites for m in self.models for on in self.ivra
        ]


def _path(value: Any, base: Path, what: str) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise UserError(f"nightly config: {what} must be a path")
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def _list(d: dict[str, Any], key: str, kind: type, required: bool) -> tuple | None:
    if key not in d:
        if required:
            raise UserError(f"nightly config: {key!r} is required")
        return None
    v = d[key]
    if not isinstance(v, list) or not v or not all(isinstance(x, kind) and not (kind is int and isinstance(x, bool))
                                                    for x in v):
        raise UserError(f"nightly config: {key!r} must be a non-empty list of {kind.__name__} values")
    repeated = [x for i, x in enumerate(v) if x in v[:i]]
    if repeated:
        raise UserError(f"nightly config: {key!r} lists {repeated[0]!r} more than once")
    return tuple(v)


def _int(d: dict[str, Any], key: str) -> int | None:
    v = d.get(key)
    if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
        raise UserError(f"nightly config: {key!r} must be an integer")
    return v


def _execution(d: dict[str, Any]) -> ExecutionOptions:
    given = {k: d[k] for k in _EXECUTION_KEYS if k in d}
    for key in ("batch_size", "ray_actors", "video"):
        _int(given, key)
    for key in ("device", "backend", "ray_address"):
        if key in given and not isinstance(given[key], str):
            raise UserError(f"nightly config: {key!r} must be a string")
    if "workers" in given and not (isinstance(given["workers"], str) or _int(given, "workers")):
        raise UserError("nightly config: 'workers' must be a positive integer or \"auto\"")
    return ExecutionOptions(**given)


def load_config(path: Path, store: Path | None = None, server: str | None = None) -> NightlyConfig:
    """Read and validate a nightly config; ``store`` (the --store flag) overrides the file's, ``server``
    (the --server flag) its ``[servers]`` for a matrix of one model."""
    if not path.is_file():
        raise UserError(f"nightly config not found: {path}")
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"nightly config {path} is not valid TOML: {e}") from None
    unknown = set(d) - _KEYS
    if unknown:
        raise UserError(f"nightly config: unknown keys {', '.join(sorted(unknown))}")
    base = path.resolve().parent
    store_dir = store.expanduser().resolve() if store else _path(d.get("store", str(DEFAULT_STORE)), base, "store")
    reg = d.get("regression", {})
    if not isinstance(reg, dict) or set(reg) - _REGRESSION_KEYS:
        raise UserError(f"nightly config: [regression] takes {', '.join(sorted(_REGRESSION_KEYS))}")
    checkpoints = d.get("checkpoints", {})
    if not isinstance(checkpoints, dict) or not all(isinstance(v, str) for v in checkpoints.values()):
        raise UserError("nightly config: [checkpoints] maps model names to checkpoint paths or hub ids")
    servers = d.get("servers", {})
    if not isinstance(servers, dict) or not all(isinstance(v, str) for v in servers.values()):
        raise UserError("nightly config: [servers] maps model names to policy servers (ws://HOST:PORT)")
    models = _list(d, "models", str, True)
    if server is not None:
        if len(models) != 1:
            raise UserError(f"--server answers one model, this matrix has {len(models)}: name each model's "
                            "server under [servers] in the config")
        servers = {models[0]: server}
    ivra = _list(d, "ivra", bool, False) or (False, True)
    fail_on_drift = reg.get("fail_on_drift", False)
    if not isinstance(fail_on_drift, bool):  # a string such as "no" would read as true
        raise UserError(f"nightly config: fail_on_drift must be true or false, got {fail_on_drift!r}")
    try:
        thresholds = Thresholds(alpha=float(reg.get("alpha", 0.05)), min_effect=float(reg.get("min_effect", 5.0)))
    except (TypeError, ValueError):
        raise UserError("nightly config: alpha and min_effect must be numbers") from None
    return NightlyConfig(
        store=store_dir,
        report=_path(d["report"], base, "report") if "report" in d else store_dir / "report",
        suites=_list(d, "suites", str, True),
        models=models,
        ivra=ivra,
        tasks=_list(d, "tasks", int, False),
        trials=_int(d, "trials"),
        max_steps=_int(d, "max_steps"),
        execution=_execution(d),
        checkpoints={k: str(_path(v, base, f"checkpoint of {k}")) if v.startswith((".", "/", "~")) else v
                     for k, v in checkpoints.items()},
        servers=dict(servers),
        thresholds=thresholds,
        fail_on_drift=fail_on_drift,
    )


Executor = Callable[[RunSpec, Path], str]


def run_matrix(config: NightlyConfig, execute: Executor) -> list[str]:
    """Run every configuration of the matrix as a new run in the store; returns the run names."""
    specs = config.specs()
    return [execute(spec, config.store) for spec in specs]


def _check(store: Store, run: str, baseline: str | None, thresholds: Thresholds) -> ConfigCheck:
    row, episodes = store.get_run(run), store.episodes(run)
    label = row.stored_spec.label
    tonight = dict(tonight=RunInfo.of(row, episodes), successes=sum(e.success and not e.error for e in episodes))
    if baseline is None:
        hint = f"libero-ivra baseline accept {run} --store {store.path.parent}"
        verdict = Verdict(NO_BASELINE, f"no accepted baseline; accept one with `{hint}`")
        return ConfigCheck(label, run, None, None, verdict, **tonight)
    try:
        pair = compare_runs(store, baseline, run, exclude_errors=False)  # errors count as failures
    except UserError as e:
        verdict = Verdict(NOT_COMPARABLE, f"not comparable with its baseline: {e}")
        return ConfigCheck(label, run, baseline, None, verdict, **tonight)
    return ConfigCheck(label, run, baseline, pair, judge(pair.pooled, thresholds), **tonight)


def _ivra_pairs(store: Store, runs: list[str]) -> dict[str, list[tuple[str, str]]]:
    """Tonight's IVRA-off/IVRA-on run pairs, grouped by model."""
    by_config: dict[tuple[str, str, bool], str] = {}
    for run in runs:
        spec = store.get_run(run).stored_spec
        by_config[(spec.model, spec.suite_name, spec.ivra.enabled)] = run
    pairs: dict[str, list[tuple[str, str]]] = {}
    for (model, suite, on), run in by_config.items():
        if not on and (model, suite, True) in by_config:
            pairs.setdefault(model, []).append((run, by_config[(model, suite, True)]))
    return pairs


def build_report(store_dir: Path, night: str, checks: list[tuple[str, str | None]], thresholds: Thresholds,
                 fail_on_drift: bool) -> NightlyReport:
    """Judge each (tonight's run, baseline run or None) pair from the stored episodes."""
    with Store.open(store_dir / STORE_NAME) as store:
        results = [_check(store, run, baseline, thresholds) for run, baseline in checks]
        effect: list[Comparison] = []
        for pairs in _ivra_pairs(store, [run for run, _ in checks]).values():
            effect.append(compare(store, pairs, exclude_errors=False))
    return NightlyReport(night, str(store_dir), thresholds, fail_on_drift, results, effect)


def night(config: NightlyConfig, execute: Executor) -> NightlyReport:
    """Run the matrix, record the night, and judge it against the accepted baselines."""
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    runs = run_matrix(config, execute)
    record_night(config.store, started, runs)
    baselines = load_baselines(config.store)
    with Store.open(config.store / STORE_NAME) as store:
        hashes = [store.get_run(r).spec_hash for r in runs]
    checks = [(r, baselines[h].run if h in baselines else None) for r, h in zip(runs, hashes)]
    return build_report(config.store, started, checks, config.thresholds, config.fail_on_drift)


def write_night(report_dir: Path, report: NightlyReport) -> Path:
    """Write a night's report folder with the store's history page; returns the HTML path."""
    with Store.open(Path(report.store) / STORE_NAME) as store:
        nights, series = history(store)
    return write_nightly(report_dir, report, nights, series)
