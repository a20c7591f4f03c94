"""The world model: the RSSM and its fast kernel, the transformer alternative, encoder / decoders (world_model)
and the loss."""
