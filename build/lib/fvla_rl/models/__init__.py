"""FutureVLA networks: plain nn.Modules (tokenizer, gated encoder, reconstruction, heads, teacher,
student) and the TensorDict graphs that wire them (:mod:`fvla_rl.models.graphs`).

Heavy dependencies (diffusers, transformers) are imported inside the functions that need them.
"""
