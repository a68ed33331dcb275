"""The Prismatic implementation OpenVLA and OpenVLA-OFT share (``policies.openvla``, ``policies.oft``).

- ``config``: the released ``config.json`` (``OpenVLAConfig``, transformers 4.40.1 Llama defaults).
- ``modeling``: the fused DINOv2 + SigLIP backbone on N images, the projector, the Llama LLM
  and IVRA on its layers (``PrismaticVLA``, the base of both models).
- ``loading``: ``config.json``, the safetensors shards, official key names, meta-device builds.
- ``processing``: prompt, tokenizer and per-backbone image normalization (``PrismaticProcessor``).
- ``observation``: the LIBERO image pipeline of both evaluations (JPEG, Lanczos, centre crop).
- ``tiny``: what the tiny random checkpoints of both models share.
"""
