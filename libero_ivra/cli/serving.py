"""Policies over the network: ``serve`` (any kind behind openpi's websocket protocol) and ``crosscheck``
(one policy against another, a served one included, on the same observations)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from libero_ivra.cli.console import console
from libero_ivra.cli.options import (EXECUTION, IVRA_OVERRIDES, PRESETS, Checkpoint, Device, MaxSteps, Numerics, Tasks,
                                     listed, parse_ints, with_options)
from libero_ivra.errors import UserError


@with_options(IVRA_OVERRIDES)
def serve(
    model: str = typer.Option(..., help=f"Policy preset ({listed(PRESETS)}) or a preset TOML file."),
    suite: str = typer.Option("goal", help="The suite whose checkpoint the preset names (and whose action "
                                           "statistics OpenVLA un-normalises with)."),
    checkpoint: Checkpoint = None,
    ivra: bool = typer.Option(False, "--ivra/--no-ivra", help="Apply IVRA to requests that name no IVRA "
                                                              "settings (openpi's form); ours send their own."),
    numerics: Numerics = None,
    host: Optional[str] = typer.Option(None, help="Address to bind (default 127.0.0.1); beyond loopback it "
                                                  "needs an API key in $LIBERO_IVRA_API_KEY."),
    port: int = typer.Option(8000, help="Port to listen on (0: any free port)."),
    batch_size: int = typer.Option(1, "--batch-size", help="Most request items in one policy call."),
    max_wait_ms: float = typer.Option(0.0, "--max-wait-ms", help="Longest wait for a batch to fill, in ms."),
    device: Device = "auto",
    ivra_overrides: dict = None,
) -> None:
    """Serve a policy on openpi's websocket protocol, batching concurrent clients (docs/serving.md)."""
    import asyncio

    from libero_ivra.options import ExecutionOptions
    from libero_ivra.serving.client import API_KEY_ENV
    from libero_ivra.serving.hosting import policy_server
    from libero_ivra.spec import build_spec

    spec = build_spec(suite=suite, model=model, trials=1, checkpoint=checkpoint, ivra=ivra, numerics=numerics,
                      **ivra_overrides)
    server = policy_server(spec, ExecutionOptions(device=device), host=host or "127.0.0.1", port=port,
                           api_key=os.environ.get(API_KEY_ENV) or None, batch_size=batch_size,
                           max_wait_ms=max_wait_ms)

    def ready(bound: int) -> None:
        meta: dict[str, Any] = server.metadata
        digest = (meta["checkpoint"] or {}).get("digest", "none")
        console.print(f"serving {meta['model']} ({meta['kind']}, checkpoint {digest}) on ws://{server.host}:{bound} "
                      f"(batch {batch_size}, wait {max_wait_ms:g} ms{', API key' if server.api_key else ''}); "
                      "Ctrl-C stops", highlight=False)

    asyncio.run(server.run(ready))


@with_options(IVRA_OVERRIDES, EXECUTION)
def crosscheck(
    suite: str = typer.Option(..., help="Suite name or a suite TOML file."),
    model: str = typer.Option(..., help=f"Policy preset ({listed(PRESETS)}) or a preset TOML file; drives the episodes."),
    checkpoint: Checkpoint = None,
    against: Optional[str] = typer.Option(None, "--against", help="A policy server ws://HOST:PORT answering alongside."),
    against_checkpoint: Optional[str] = typer.Option(None, "--against-checkpoint",
                                                     help="Or a local checkpoint of the same preset answering alongside."),
    against_model: Optional[str] = typer.Option(None, "--against-model",
                                                help="The answering side's preset (default: --model), e.g. openpi "
                                                     "for openpi's own server."),
    tasks: Tasks = None,
    trials: int = typer.Option(2, help="Trials per task."),
    max_steps: MaxSteps = None,
    ivra: bool = typer.Option(False, "--ivra/--no-ivra", help="Apply IVRA on both sides."),
    numerics: Numerics = None,
    tolerance: float = typer.Option(1e-5, help="Largest absolute difference still counted as agreement."),
    out: Path = typer.Option(Path("runs/crosscheck"), help="Folder for crosscheck.json and crosscheck.html."),
    ivra_overrides: dict = None,
    options: Any = None,
) -> None:
    """Run episodes with one policy while a second answers the same observations; exit 1 where they part."""
    from libero_ivra.campaigns.crosscheck import crosscheck as run_crosscheck
    from libero_ivra.report.crosscheck import print_crosscheck, write
    from libero_ivra.spec import build_spec

    if (against is None) == (against_checkpoint is None):
        raise UserError("crosscheck needs one of --against ws://HOST:PORT or --against-checkpoint DIR")
    if not tolerance >= 0:
        raise UserError(f"--tolerance must be 0 or more, got {tolerance}")
    common = dict(suite=suite, tasks=parse_ints(tasks, "--tasks"), trials=trials, max_steps=max_steps)
    mine = dict(ivra=ivra, numerics=numerics, **ivra_overrides)
    spec = build_spec(**common, **mine, model=model, checkpoint=checkpoint)
    other = build_spec(**common, **({} if against_model else mine), model=against_model or model,
                       checkpoint=against_checkpoint, server=against)
    check = run_crosscheck(spec, other, options, tolerance=tolerance)
    print_crosscheck(console, check, write(out, check))
    sys.exit(0 if check.agree else 1)
