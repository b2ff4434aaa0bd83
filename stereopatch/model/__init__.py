"""The networks: fusion variants and controls, the wrist encoder, perception (encoders -> tokens) and
the Policy (perception + ACT or Diffusion head). The heads live in ``stereopatch.heads``."""
