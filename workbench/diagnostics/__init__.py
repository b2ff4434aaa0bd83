"""Diagnostics engine (definitions in docs/diagnostics.md): pure functions from a policy and frames to numpy arrays
and small dataclasses with ``to_dict()`` for JSON. Never imports viser, fastapi or rerun.

- ``attention``: cross-attention maps, head statistics, attended 3-D points (AttentionBundle)
- ``swaps``: RGB/depth input swaps between frames, batched, with automatic stack_extract pairing
- ``saliency``: action-response saliency of the perception and wrist tokens
- ``support``: patch-grid support of a target region (rho, coverage, N_eff)
- ``timing``: warm batch-1 latency per stage against a control budget
- ``pairing``: automatic stack_extract swap pairs (same location and phase, different heights)
- ``probes``: counterfactual probes, batched, one module per probe: ``probes.depth_edit`` (slope of
  the grasp height against a depth edit, and a control region) and ``probes.deletion`` (deletion
  curves: attention vs random vs saliency, depth and RGB); ``probes.common`` what they share
- ``contract``: the policy contract every diagnostic goes through (``DiagnosablePolicy``, observation spec,
  token layouts, capabilities; a missing capability is a one-line ``MissingCapability``); pure protocol
- ``stereopatch_paths``: how a ``stereopatch.model.policy.Policy`` computes (batched predictor, frame tokens,
  one-pass frame analysis: forward with capture + saliency backward, the per-stage latency profile)
- ``adapter``: the contract of a StereoPatch Policy (``StereoPatchDiagnosable``, ``as_diagnosable``)
- ``engine``: the entry points that take any policy (``analyze_frame``, ``frame_attention``,
  ``frame_saliency``, ``predict_fn``, ``noise_fn``, ``profile_policy``)

The commands that run these headless (``workbench attention | swap | ... | probe-study``) are in
``workbench.commands``, beside the other command-line modules.

Import the submodules directly; this package imports nothing heavy on its own.
"""
