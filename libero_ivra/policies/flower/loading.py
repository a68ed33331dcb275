"""Load released FLOWER checkpoints (local folder or Hugging Face id) and the prompt tokenizer.

A checkpoint folder holds ``model.safetensors`` and ``config.yaml`` or ``config.json`` (Hydra
YAML text in either case; flower.md 2.1). Hub ids (``mbreuss/flower_libero_goal``) are fetched
with ``huggingface_hub.snapshot_download``, which honours ``HF_HUB_OFFLINE``.

The tokenizer is Florence-2's BART tokenizer. Released FLOWER repos do not ship it: FLOWER
takes it from microsoft/Florence-2-large through ``AutoProcessor``. It is read from
``tokenizer.json`` next to the weights when present (tiny checkpoints), else from the Hugging
Face cache (or the hub) of microsoft/Florence-2-large. The 1,025 task and location tokens that
Florence2Processor adds, and ``<Flow>``, never occur in a prompt, so the base tokenizer yields
the same ids.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from tokenizers import Tokenizer
from tokenizers.processors import RobertaProcessing

from libero_ivra.errors import UserError
from libero_ivra import hub
from libero_ivra.kinds import CHECKPOINT_FILES
from libero_ivra.policies.device import resolve_device
from libero_ivra.policies.flower import keymap
from libero_ivra.policies.flower.config import PROMPT_MAX_TOKENS, FlowerConfig, flower_config, read_hydra_config
from libero_ivra.policies.flower.flow_embedding import base_table_mean
from libero_ivra.policies.flower.modeling import FLOWER
from libero_ivra.policies.meta_init import assign_tensors, check_materialised, check_untied, parameters_on_meta

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
CONFIG_NAMES = ("config.yaml", "config.json")
HUB_PATTERNS = CHECKPOINT_FILES["flower"]
TOKENIZER_REPO = "microsoft/Florence-2-large"
#: Buffers that are pure functions of the config; computed when a checkpoint lacks them.
COMPUTED_BUFFERS = ("visual_temporal_embed.pos_idx_to_embed",)
#: RoPE tables are never recomputed: the released files carry wavelength-1000 tables in the flow
#: blocks taken from pretraining (0-11) and wavelength 32 in the others (12-17), which no single
#: ``rope_theta`` reproduces.
ROPE_BUFFERS = ("self_attn.cos", "self_attn.sin")


@dataclass
class LoadReport:
    """What loading found: keys ignored on purpose, unknown keys, buffers computed locally, and
    where the ``<Flow>`` embedding came from (a base-table file, or ``checkpoint``)."""

    folder: Path
    ignored: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    computed: list[str] = field(default_factory=list)
    transform_from_config: bool = True
    flow_embedding_source: str = "checkpoint"


def resolve_checkpoint(checkpoint: str | Path) -> Path:
    """A folder with the weights and the Hydra config, from a path (the folder or its weights file) or a hub id."""
    path = Path(checkpoint).expanduser()
    if path.is_file() and path.name == WEIGHTS:
        path = path.parent
    path = hub.resolve(str(path) if path.is_dir() else str(checkpoint), HUB_PATTERNS, "FLOWER checkpoint").folder
    if not (path / WEIGHTS).is_file():
        raise UserError(f"FLOWER checkpoint {checkpoint!r} has no {WEIGHTS}")
    return path


def _config_file(folder: Path) -> Path:
    for name in CONFIG_NAMES:
        if (folder / name).is_file():
            return folder / name
    raise UserError(f"FLOWER checkpoint {folder} has neither config.yaml nor config.json")


def _read_weights(folder: Path) -> dict[str, torch.Tensor]:
    try:
        with safe_open(folder / WEIGHTS, framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except SafetensorError as e:
        raise UserError(f"{folder / WEIGHTS} is damaged or incomplete ({e}); download it again") from None


def load_flower(
    checkpoint: str | Path, device: str | torch.device = "cpu", flow_table: Path | None = None
) -> tuple[FLOWER, LoadReport]:
    """Build FLOWER from a released checkpoint; every weight the forward needs must be present.

    device: a torch device or ``"auto"``. flow_table: a weights file of the base Florence-2
    (flow_embedding.py) whose token embeddings give ``<Flow>`` as the official evaluation gets
    it; None takes the stand-in, the mean of the checkpoint's own rows.
    """
    folder = resolve_checkpoint(checkpoint)
    hydra = read_hydra_config(_config_file(folder))
    mapped = keymap.remap(_read_weights(folder))
    shapes = {k: tuple(v.shape) for k, v in mapped.tensors.items()}
    cfg, transform_found = flower_config(folder, hydra, shapes)
    # Parameters on the meta device, the checkpoint's tensors put in their place: no random init;
    # buffers (RoPE tables, position tables) are computed on ``device`` as usual.
    device = resolve_device(device)
    with torch.device(device), parameters_on_meta():
        model = FLOWER(cfg)
    check_untied(model)
    report = LoadReport(folder, mapped.ignored, mapped.unexpected, transform_from_config=transform_found)
    _load_tensors(model, mapped, report, checkpoint, device)
    if flow_table is None:
        model.use_vocabulary_mean_flow_embedding()
    else:
        rows = model.vlm.encoder.embed_tokens.weight.shape[0] - 1  # the table before <Flow> was added
        model.set_flow_embedding(base_table_mean(flow_table, rows, cfg.context_dim))
        report.flow_embedding_source = str(flow_table)
    model.eval()
    _log_report(report, cfg)
    return model, report


def _load_tensors(model: FLOWER, mapped: keymap.Remapped, report: LoadReport, checkpoint: str,
                  device: str | torch.device) -> None:
    own = model.state_dict()
    own.pop("flow_embedding")
    extra = sorted(set(mapped.tensors) - set(own))
    report.unexpected += [keymap.released_name(k) for k in extra]
    missing = sorted(set(own) - set(mapped.tensors))
    report.computed = [k for k in missing if k.endswith(COMPUTED_BUFFERS)]
    missing = [k for k in missing if k not in report.computed]
    rope = [k for k in missing if k.endswith(ROPE_BUFFERS)]
    if rope:
        more = f" and {len(rope) - 1} more" if len(rope) > 1 else ""
        raise UserError(
            f"FLOWER checkpoint {checkpoint!r} lacks the RoPE table {keymap.released_name(rope[0])}{more}; RoPE tables "
            "are not recomputed, since the released flow blocks carry different wavelengths (1000 from pretraining, 32 after)"
        )
    if missing:
        names = ", ".join(keymap.released_name(k) for k in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise UserError(f"FLOWER checkpoint {checkpoint!r} lacks {len(missing)} weight(s) the model needs: {names}{more}")
    bad = [k for k in own if k in mapped.tensors and tuple(own[k].shape) != tuple(mapped.tensors[k].shape)]
    if bad:
        k = bad[0]
        raise UserError(
            f"FLOWER checkpoint {checkpoint!r}: {keymap.released_name(k)} has shape {tuple(mapped.tensors[k].shape)}, "
            f"the config implies {tuple(own[k].shape)}"
        )
    assign_tensors(model, {k: v for k, v in mapped.tensors.items() if k in own}, device)
    check_materialised(model)


def _log_report(report: LoadReport, cfg: FlowerConfig) -> None:
    if report.unexpected:
        log.warning("FLOWER checkpoint %s: %d unexpected key(s) not used: %s", report.folder, len(report.unexpected),
                    ", ".join(report.unexpected[:10]))
    if report.computed:
        log.info("FLOWER checkpoint %s: computed %d buffer(s) absent from the checkpoint", report.folder, len(report.computed))
    if not report.transform_from_config:
        t = cfg.transform
        log.warning("FLOWER checkpoint %s: no datamodule.transforms.val; assuming FLOWER's LIBERO val transforms: "
                    "Resize(%d, antialias=True), /255, Normalize(mean=%s, std=%s)", report.folder, t.size,
                    list(t.mean), list(t.std))


def load_tokenizer(folder: Path) -> Tokenizer:
    """Florence-2's BART tokenizer, adding ``<s> ... </s>`` and truncating to 77 tokens."""
    local = folder / "tokenizer.json"
    if local.is_file():
        path = local
    else:
        try:
            path = hub.resolve(TOKENIZER_REPO, ["tokenizer.json"], "tokenizer").folder / "tokenizer.json"
        except UserError as e:
            raise UserError(f"FLOWER needs the Florence-2 tokenizer ({TOKENIZER_REPO}, tokenizer.json): {e}") from None
        if not path.is_file():
            raise UserError(f"FLOWER needs the Florence-2 tokenizer, but {TOKENIZER_REPO} has no tokenizer.json in the cache")
    tok = Tokenizer.from_file(str(path))
    bos, eos = tok.token_to_id("<s>"), tok.token_to_id("</s>")
    if bos is None or eos is None:
        raise UserError(f"tokenizer {path} lacks the BART specials <s> and </s>")
    if tok.post_processor is None:
        tok.post_processor = RobertaProcessing(("</s>", eos), ("<s>", bos), add_prefix_space=False)
    tok.no_padding()
    tok.enable_truncation(PROMPT_MAX_TOKENS)
    return tok
