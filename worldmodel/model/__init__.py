"""The world model.

- ``world_model``: encoder, decoders, heads, precision
- ``layers``: Linear -> LayerNorm -> SiLU blocks and MLPs, float32 or bfloat16 operands
- ``rssm``: the RSSM: observe, imagine, the step (the plain reference loops)
- ``gru``: its recurrent cell, the normalised GRU
- ``latent``: the categorical / Gaussian latent distribution
- ``fused``: the fast filtering and imagination loops, tested against ``rssm`` (tests/test_fused.py)
- ``transformer``: the causal transformer dynamics
- ``loss``: reconstruction + balanced KL
"""
