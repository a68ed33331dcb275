"""The nightly matrix and its accepted baselines: ``nightly``, ``baseline accept``, ``baseline list``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from libero_ivra.cli.arms import DryRun, checked
from libero_ivra.cli.console import console
from libero_ivra.cli.executor import NIGHTLY, Executor
from libero_ivra.cli.options import Server, Wait
from libero_ivra.errors import UserError

baseline_app = typer.Typer(no_args_is_help=True, help="Accepted baselines of the nightly store.")

def nightly(
    config: Path = typer.Option(Path("nightly.toml"), help="Nightly matrix (TOML)."),
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default: the config's, else "
                                                    "~/.cache/libero-ivra/nightly)."),
    server: Server = None,
    wait: Wait = False,
    dry_run: DryRun = False,
) -> None:
    """Run the nightly matrix, judge each configuration against its baseline; exit 1 on a regression.

    A night that does not finish (interrupted, or failed) writes no report; a night whose episodes
    ended with errors exits 3 after its report."""
    from libero_ivra.campaigns.nightly import load_config, night, write_night
    from libero_ivra.report.terminal import print_nightly

    cfg = load_config(config, store, server)
    if checked(cfg.specs(), cfg.execution, cfg.store, True, dry_run):
        return
    with Executor(cfg.execution, fresh=True, wait=wait, hints=NIGHTLY) as execute:
        result = night(cfg, execute)
        print_nightly(console, result, write_night(cfg.report, result))
    execute.exit_on_errors()  # a night with error episodes measured the infrastructure, not (only) the policy
    sys.exit(result.exit_code)  # a return value would be dropped by main()'s standalone_mode=False




def _nightly_store(store: Path | None, config: Path | None) -> Path:
    from libero_ivra.campaigns.nightly import DEFAULT_STORE, load_config

    if store is not None:
        return store.expanduser().resolve()
    return load_config(config).store if config is not None else DEFAULT_STORE.expanduser()


@baseline_app.command("accept")
def baseline_accept(
    runs: Optional[list[str]] = typer.Argument(None, help="Run name(s) to accept."),
    latest: bool = typer.Option(False, "--latest", help="Accept the latest run of every configuration."),
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default ~/.cache/libero-ivra/nightly)."),
    config: Optional[Path] = typer.Option(None, help="Take the store folder from this nightly config."),
    allow_unfinished: bool = typer.Option(False, "--allow-unfinished",
                                          help="Also accept runs that stopped before their last episode."),
) -> None:
    """Make runs the accepted baselines of their configurations."""
    from libero_ivra.campaigns.baselines import accept, latest_runs
    from libero_ivra.store import STORE_NAME, Store

    folder = _nightly_store(store, config)
    with Store.open(folder / STORE_NAME) as db:
        chosen = list(runs or []) + (latest_runs(db, allow_unfinished) if latest else [])
        if not chosen:
            if latest:
                raise UserError(f"{folder / STORE_NAME} holds no finished run to accept")
            raise UserError("name the run(s) to accept, or pass --latest")
        for b in accept(folder, db, chosen, allow_unfinished):
            console.print(f"accepted {b.run} as the baseline of {b.label}", highlight=False)


@baseline_app.command("list")
def baseline_list(
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default ~/.cache/libero-ivra/nightly)."),
    config: Optional[Path] = typer.Option(None, help="Take the store folder from this nightly config."),
) -> None:
    """The accepted baseline of each configuration."""
    from libero_ivra.campaigns.baselines import load_baselines
    from libero_ivra.report.fmt import when

    baselines = load_baselines(_nightly_store(store, config))
    if not baselines:
        console.print("no accepted baselines")
    for b in sorted(baselines.values(), key=lambda b: b.label):
        console.print(f"{b.label}: {b.run} (accepted {when(b.accepted_at)})", highlight=False)
