"""The ``workbench`` commands that run the diagnostics headless (the table is ``workbench/cli.py``).

- ``common``: what every diagnostics command shares: the policy a ``--policy`` names (through the
  policy contract), episodes and frames of ``--episodes``, one-line input errors (exit status 2),
  JSON output
- ``diagnostics``: ``workbench attention | swap | saliency | support | profile | depth-edit | deletion``
- ``probe_study``: ``workbench probe-study``: the probes over a dataset as resumable per-episode
  units, in process or on Ray, aggregated with intervals over frames and episodes, and a plot

The numbers come from ``workbench.diagnostics`` (the pure analyses); these modules parse, load,
print and write. Heavy imports (torch, the policy) happen inside the commands, so ``--help`` stays
instant.
"""
