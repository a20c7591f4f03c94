"""The world model, in two designs (``ModelConfig.design``; ``designs`` picks the class).

- ``anchored``: the anchored RSSM (the default): the last observation enters the recurrence, a robustly fitted
  linear skip, the forecast decoded as its correction
- ``anchored_loss``: its loss: reconstruction, one-step forecast, balanced KL, open-loop imagination, robust
- ``skip``: its linear skip's fit on the training runs (ridge regression with Huber weights) and the scale s
- ``designs``: which class is which design, and their set-up from the training split
- ``world_model``: the dreamer design (DreamerV3): encoder, decoders, heads
- ``precision``: the matmul precision, 'auto' resolved on this CPU (bfloat16 only with AMX)
- ``layers``: Linear -> LayerNorm -> SiLU blocks and MLPs, float32 or bfloat16 operands
- ``rssm``: the RSSM: observe, imagine, the step (the plain reference loops)
- ``gru``: its recurrent cell, the normalised GRU
- ``latent``: the categorical / Gaussian latent distribution
- ``fused``: the fast filtering and imagination loops, tested against ``rssm`` (tests/test_fused.py), and
  ``LatentLinear``, a one-hot latent's first matmul without the dense product
- ``fused_branch``: the anchored loss's open-loop branch as one kernel (tests/test_anchored.py)
- ``transformer``: the causal transformer dynamics
- ``loss``: reconstruction + balanced KL
"""
