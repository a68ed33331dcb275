"""The options and parsers shared by the commands: each option is declared once here, so names,
defaults and help texts cannot drift apart between the commands that take it."""

from __future__ import annotations

import functools
import inspect
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from libero_ivra.errors import UserError

_INTEGER = re.compile(r"[+-]?[0-9]+")  # ASCII digits only: int() would also take "٣" or "1_0"
_NUMBER = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")  # finite: no nan, no inf


def _entries(value: str | None, what: str) -> list[str] | None:
    """The comma-separated entries of an option; None when it is absent. A given list must be whole:
    no list at all would mean "all", and an empty entry between commas is a typo, never skipped."""
    if value is None:
        return None
    entries = [v.strip() for v in value.split(",")]
    if not any(entries):
        raise UserError(f"{what} must list at least one value, got {value!r}")
    if "" in entries:
        raise UserError(f"{what} has an empty entry between its commas: {value!r}")
    return entries


def _parse_numbers(value: str | None, what: str, pattern: re.Pattern, kind: type, plural: str) -> tuple | None:
    entries = _entries(value, what)
    if entries is None:
        return None
    if not all(pattern.fullmatch(e) for e in entries):
        raise UserError(f"{what} must be a comma-separated list of {plural}, got {value!r}")
    return tuple(kind(e) for e in entries)


def parse_ints(value: str | None, what: str) -> tuple[int, ...] | None:
    return _parse_numbers(value, what, _INTEGER, int, "integers")


def parse_floats(value: str | None, what: str) -> tuple[float, ...] | None:
    return _parse_numbers(value, what, _NUMBER, float, "numbers")


def parse_names(value: str | None, what: str) -> tuple[str, ...] | None:
    entries = _entries(value, what)
    if entries is None:
        return None
    repeated = sorted({e for e in entries if entries.count(e) > 1})
    if repeated:
        raise UserError(f"{what} lists {repeated[0]!r} more than once")
    return tuple(entries)


def whole_run_names(store_file: Path, names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Run names as stored: a name is taken as it is, a unique prefix of one stored run as that run's name."""
    from libero_ivra.store import Store

    with Store.open(store_file) as store:
        stored = store.run_names()
    whole = []
    for name in names:
        matches = [r for r in stored if r.startswith(name)]
        if name in stored or not matches:
            whole.append(name)  # an unknown name is the store's to refuse, listing the runs
        elif len(matches) == 1:
            whole.append(matches[0])
        else:
            raise UserError(f"{name!r} is the start of {len(matches)} run names ({', '.join(matches[:5])}"
                            f"{', ...' if len(matches) > 5 else ''}): give more of it")
    return tuple(whole)


# Options shared by every command that runs episodes or builds an IVRA configuration: each is
# declared once here, so their names, defaults and help texts cannot drift apart.
Tasks = Annotated[Optional[str], typer.Option(help="Comma-separated task ids (default: all).")]
Trials = Annotated[Optional[int], typer.Option(help="Trials per task (default: the suite's 50).")]
MaxSteps = Annotated[Optional[int], typer.Option("--max-steps", help="Policy-step limit (default: the protocol's).")]
Checkpoint = Annotated[Optional[str], typer.Option(help="Local checkpoint folder or hub id (default: the preset's).")]
IvraLayer = Annotated[Optional[str], typer.Option("--ivra-layer", help="IVRA's LLM layer(s), e.g. 20 or 19,20.")]
IvraLambda = Annotated[Optional[float], typer.Option("--ivra-lambda", help="IVRA's mixing weight in [0, 1].")]
IvraPosition = Annotated[Optional[str], typer.Option("--ivra-position", help="IVRA's position: P0..P4 or output.")]
IvraSource = Annotated[Optional[str], typer.Option("--ivra-source", help="IVRA's affinity features, e.g. dino:-2.")]
IvraClip = Annotated[Optional[bool], typer.Option("--ivra-clip/--no-ivra-clip", help="Clip negative affinities.")]
IvraSpans = Annotated[Optional[str], typer.Option(
    "--ivra-spans", help="Tokens IVRA mixes per image: patches, or released (FLOWER's released IVRA code).")]
FlowEmbeddingSource = Annotated[Optional[str], typer.Option(
    "--flow-embedding-source",
    help="FLOWER's <Flow> embedding: base Florence-2 weights (folder, file or hub id), or checkpoint.")]
Numerics = Annotated[Optional[str], typer.Option(
    "--numerics", help="strict (one sample per forward, batch-invariant, as the reference; the preset default) "
                       "or fast (one batched forward per step).")]
Server = Annotated[Optional[str], typer.Option(
    "--server", help="A policy server ws://HOST:PORT (libero-ivra serve) answers the policy steps; protocol, "
                     "store and reports stay as they are (docs/serving.md).")]
InstructionSource = Annotated[Optional[str], typer.Option(
    "--instruction-source", help="A LIBERO-Plus task's instruction: bddl (its BDDL's clean language; the default) "
                                 "or file_name (the reference's words of the file name, upstream issues #46, #64).")]
NActionSteps = Annotated[Optional[int], typer.Option(
    "--n-action-steps", help="SmolVLA and π0.5: actions executed per predicted chunk (lerobot-eval's "
                             "--policy.n_action_steps; default: the preset's, else the checkpoint's config.json).")]
Device = Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")]
Workers = Annotated[str, typer.Option(help="Simulator processes (N or auto: one per usable core), per actor with Ray.")]
BatchSize = Annotated[Optional[int], typer.Option(
    "--batch-size", help="Env slots per batched policy call (default: one per worker).")]
Backend = Annotated[str, typer.Option(help="local, or ray (Ray actors, one GPU each, pull episodes from one queue).")]
RayAddress = Annotated[Optional[str], typer.Option(
    "--ray-address", help="Existing Ray cluster (host:port, ray://host:port, auto); default: start a local one.")]
RayActors = Annotated[Optional[int], typer.Option(
    "--ray-actors", help="Ray actors (default: one per GPU, or one per node without GPUs).")]
Video = Annotated[int, typer.Option("--video", help="Save the first N episodes of each task as MP4 under OUT/videos/.")]
Fresh = Annotated[bool, typer.Option("--fresh", help="Start new runs instead of resuming.")]
Wait = Annotated[bool, typer.Option("--wait", help="Wait while another process writes the same store (default: exit 2).")]
RenderEveryStep = Annotated[bool, typer.Option(
    "--render-every-step", help="Render the cameras on every step, read or not (slower; same episodes).")]
HardReset = Annotated[bool, typer.Option(
    "--hard-reset", help="Start trials with LIBERO's hard reset, the scene rebuilt (slower; same episodes).")]


@dataclass(frozen=True)
class OptionGroup:
    """Command-line options that travel together and reach a command as one object."""

    name: str  # the keyword the command receives the built object as
    params: tuple[inspect.Parameter, ...]
    build: Callable[..., Any]

    @classmethod
    def of(cls, name: str, build: Callable[..., Any], **options: tuple[Any, Any]) -> "OptionGroup":
        params = tuple(inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, annotation=kind, default=default)
                       for k, (kind, default) in options.items())
        return cls(name, params, build)


def with_options(*groups: OptionGroup):
    """Give a command every option of ``groups``; it receives each group built, as one keyword argument.

    Every command that runs episodes takes the same execution options this way, and every command
    that configures IVRA the same overrides: one declaration, no copies to drift apart.
    """
    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        signature = inspect.signature(fn, eval_str=True)
        own = [p for p in signature.parameters.values() if p.name not in {g.name for g in groups}]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            for g in groups:
                kwargs[g.name] = g.build(**{p.name: kwargs.pop(p.name) for p in g.params})
            return fn(**kwargs)

        params = own + [p for g in groups for p in g.params]
        command.__signature__ = signature.replace(parameters=params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        return command
    return wrap


def _ivra_overrides(ivra_layer: str | None, ivra_lambda: float | None, ivra_position: str | None,
                    ivra_source: str | None, ivra_clip: bool | None, ivra_spans: str | None) -> dict[str, Any]:
    """The IVRA settings given on the command line, as ``build_spec`` keywords."""
    return dict(ivra_layers=parse_ints(ivra_layer, "--ivra-layer"), ivra_lambda=ivra_lambda,
                ivra_position=ivra_position, ivra_source=ivra_source, ivra_clip=ivra_clip, ivra_spans=ivra_spans)


def _execution(**options: Any):
    from libero_ivra.options import ExecutionOptions

    return ExecutionOptions(**options)


IVRA_OVERRIDES = OptionGroup.of(
    "ivra_overrides", _ivra_overrides, ivra_layer=(IvraLayer, None), ivra_lambda=(IvraLambda, None),
    ivra_position=(IvraPosition, None), ivra_source=(IvraSource, None), ivra_clip=(IvraClip, None),
    ivra_spans=(IvraSpans, None))
EXECUTION = OptionGroup.of(
    "options", _execution, device=(Device, "auto"), workers=(Workers, "1"), batch_size=(BatchSize, None),
    backend=(Backend, "local"), ray_address=(RayAddress, None), ray_actors=(RayActors, None), video=(Video, 0),
    render_every_step=(RenderEveryStep, False), hard_reset=(HardReset, False))


def listed(names: tuple[str, ...] | list[str], last: str = ", ") -> str:
    return ", ".join(names[:-1]) + last + names[-1] if len(names) > 1 else "".join(names)


def _registry() -> tuple[list[str], tuple[str, ...]]:
    """The shipped policy presets and the model kinds, read from the registry so help texts never go stale."""
    from libero_ivra.kinds import MODEL_KINDS
    from libero_ivra.presets import policy_names

    return policy_names(), MODEL_KINDS


PRESETS, KINDS = _registry()
