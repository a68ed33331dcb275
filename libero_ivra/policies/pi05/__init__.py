"""π0.5 (LeRobot's ``pi05``, Physical Intelligence): PaliGemma (SigLIP so400m + Gemma 2B) with a Gemma
300M flow-matching action expert, from LeRobot's released checkpoints.

``config`` (no torch) reads LeRobot's ``config.json``; ``modeling`` is the network on transformers'
native modules; ``loading`` builds it on the meta device and loads strictly; ``prompt`` builds the
state-in-prompt text and its token ids exactly as LeRobot's preprocessor does.
"""
