"""What FLOWER and X-VLA share of Florence-2, on transformers' native classes: the sizes and their
remote-code spellings (``sizes``, torch-free), the vision tower, projector and BART encoder without
the decoder (``encoder``), and the rules from the remote-code state-dict names to the native ones
(``keymap``).

Both policies run Florence-2 the same way up to the encoder: DaViT features, the projection with
its position and temporal embeddings (one pooled token, then the patches row-major), the BART
encoder over ``inputs_embeds``. What each puts into the encoder's sequence is its own.
"""
