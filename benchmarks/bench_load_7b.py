"""OpenVLA-7B load time on a GPU: meta-device build + tensors assigned, versus random init + copy.

    .venv/bin/python benchmarks/bench_load_7b.py [CHECKPOINT]   # folder or hub id (default: the goal fine-tune)

Needs CUDA and the checkpoint in the Hugging Face cache (or a local folder); without either it
says so in one line and exits with status 2. Each way loads the model once in bfloat16 with
sdpa, as ``build_policy`` does on CUDA; file reading is warmed up by a first untimed read so
both ways read from the page cache.
"""

from __future__ import annotations

import sys
import time

import torch

from libero_ivra.errors import UserError
from libero_ivra.presets import load_policy_preset


def main(argv: list[str]) -> None:
    if not torch.cuda.is_available():
        raise UserError("bench_load_7b needs a CUDA GPU; none is visible to torch")
    from safetensors.torch import load_file

    from libero_ivra.policies.openvla import OpenVLA
    from libero_ivra.policies.openvla.loading import load_config, load_from_folder, resolve_checkpoint
    from libero_ivra.policies.prismatic.loading import default_dtype, from_official_key, weight_files

    source = argv[0] if argv else load_policy_preset("openvla").checkpoints["libero_goal"]
    folder, local = resolve_checkpoint(source)
    config = load_config(folder, local)
    files = weight_files(folder)
    for file in files:  # warm the page cache so both ways read from memory
        with open(file, "rb") as f:
            while f.read(1 << 26):
                pass
    device, dtype = torch.device("cuda"), torch.bfloat16

    def meta() -> None:
        model = load_from_folder(folder, config, device=device, dtype=dtype)
        del model

    def former() -> None:
        with torch.device(device), default_dtype(dtype):
            model = OpenVLA(config, attn_implementation="sdpa")
        for file in files:
            model.load_state_dict({from_official_key(k): v for k, v in load_file(str(file)).items()}, strict=False)
        del model

    for name, fn in (("meta device", meta), ("random init + copy", former)):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        print(f"{name}: {time.perf_counter() - t0:.1f} s, peak GPU memory "
              f"{torch.cuda.max_memory_allocated() / 2**30:.1f} GiB ({torch.cuda.get_device_name()})")


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
