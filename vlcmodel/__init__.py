"""`vlcmodel`: the Video-Language Critic (model, objectives, streaming trainer, scorer)."""
