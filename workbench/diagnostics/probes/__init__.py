"""Counterfactual probes: controlled edits of a policy's inputs, measured on its action (docs/diagnostics.md).

One module per probe: :mod:`.depth_edit` and :mod:`.deletion`; what they share (regions of patch
cells, targets, edits, the batched evaluation of variants, the frames a probe runs on) is in
:mod:`.common`. Every public name is importable from this package.

**Depth edit (metric sensitivity).** A region of patch cells (a box ``R0..R1 x C0..C1``, inclusive)
covers the pixels of its cells (cell ``(r, c)`` covers pixel rows ``[r H / H_p, (r + 1) H / H_p)``,
edges rounded, and likewise columns). For each edit ``h`` (mm) the frame's metric depth gets ``+h``
on the region's valid pixels (invalid pixels stay invalid; RGB, wrist view and state are the
frame's own), and the readout ``y(h)`` of the predicted chunk is taken:

- ``grasp_z`` (default): the predicted grasp height in mm, the z of the first chunk action whose
  gripper command reaches the closing threshold (midpoint of the gripper's range, 0.5 for a 0..1
  command); when an edited chunk never closes, the z at the step where the unedited chunk closes;
- ``z_mean``: the mean z over the first ``k`` chunk actions (mm), used when no probed frame's
  unedited chunk closes at all;
- per action dimension: the mean of that dimension over the first ``k`` chunk actions (robot units;
  x, y, z in mm), reported for every dimension next to the main readout.

Per frame, the slope is the least-squares slope of ``y`` on ``h`` (mm of action per mm of depth);
the reported ``slope`` is the mean of the per-frame slopes (equal to the pooled least-squares slope
with one intercept per frame, since every frame has the same ``h`` grid), with a seeded percentile
bootstrap 95% interval over frames. The same edit on a *control* region (same size, as far from the
target as the grid allows) gives ``control_slope``. A camera looking straight down sees a surface
``h`` mm farther as ``h`` mm lower: a policy that reads metric height has ``slope`` near the
geometric value ``dz_world / d depth`` at the region's centre (``geometric_slope``, -1 for a top
view) and ``control_slope`` near 0.

**Deletion curves (attention faithfulness).** For a query patch ``q`` and fusion block ``b`` the
depth cells are ranked by that block's attention from ``q`` (mean over heads), by action-response
saliency, and in ``n_random`` seeded random orders. Deleting the first ``k`` cells of a ranking
replaces their pixels with a neutral fill (depth: the frame's table plane, taken as its median valid
depth, or a donor frame's pixels; RGB: the frame's mean colour, or a donor frame's pixels). The
curve is ``delta(k) = RMS(A(deleted k) - A(frame))`` over the first ``k_actions`` actions and all
action dimensions (normalised units, as the swaps), for ``k = 1..K``; a random curve is the mean of
its orders' curves, and every curve is averaged over frames. ``auc_X = (1/K) sum_k delta_X(k)``
(the area under the step curve per deleted cell). Attention is faithful when ``auc_attention`` is
well above ``auc_random``. The RGB deletion uses the same rankings on the RGB image.

Both probes run as one batched pass over all (frame, edit) variants (``stereopatch_paths.PolicyPredictor.swaps``:
each distinct RGB image, depth map and wrist view is encoded once, the RGB-only fusion work runs
once per frame); ``loop=True`` is the per-variant reference (one batch-1 prediction each). Noise:
one sampler draw per frame, shared by all its variants (common random numbers).
"""

from __future__ import annotations

from .common import (DEFAULT_H_MM, CellBox, check_box, parse_region, cells_pixel_mask, box_pixel_mask, control_box,
                     box_around_pixels, Target, target_region, geometric_slope, edit_depth, table_depth,
                     mean_colour, Variant, evaluate_variants, bootstrap_mean_ci, approach_frames, ProbeFrame,
                     probe_frames)
from .depth_edit import (ActionDims, closing_index, grasp_height_mm, ls_slope, DepthEditResult, depth_edit,
                         policy_dims, run_depth_edit)
from .deletion import (rank_cells, DeletionFrame, neutral_fills, DeletionResult, deletion_curves, random_orders,
                       analysis_rankings, policy_rankings, run_deletion)

__all__ = ["DEFAULT_H_MM", "CellBox", "check_box", "parse_region", "cells_pixel_mask", "box_pixel_mask",
           "control_box", "box_around_pixels", "Target", "target_region", "geometric_slope", "edit_depth",
           "table_depth", "mean_colour", "Variant", "evaluate_variants", "bootstrap_mean_ci", "approach_frames",
           "ProbeFrame", "probe_frames", "ActionDims", "closing_index", "grasp_height_mm", "ls_slope",
           "DepthEditResult", "depth_edit", "policy_dims", "run_depth_edit", "rank_cells", "DeletionFrame",
           "neutral_fills", "DeletionResult", "deletion_curves", "random_orders", "analysis_rankings",
           "policy_rankings", "run_deletion"]
