"""The action space a bridge server enforces: the driver's declared bounds, checked in float64.

A ``step`` action must be a float array (float16, float32 or float64) of shape ``(A,)``, every value
finite and inside ``[spec.action_low, spec.action_high]``. The check runs on the float64 values as
they arrived, *before* any cast: a float64 ``1e39`` is refused as out of bounds instead of becoming
``inf`` in float32, and ``1e30`` is refused instead of being forwarded. Out-of-bounds actions are
**refused, not clipped** (``POLICY``): a value outside the robot's range means the client's own
safety filter failed or the client is broken, and clipping would still move the robot to the edge
of its range in one step. The bridge announces the limits and the policy in ``welcome`` and answers
a refused action with an ``out_of_bounds`` (or ``bad_request``) error naming the dimensions.

Only after the check is the action cast to float32 (what drivers receive); bounds that float32
cannot represent exactly are tightened to the nearest float32 inside them, so the cast never
rounds a value out of range.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stereopatch.envs.base import EnvSpec

POLICY = "reject"


class ActionRefused(ValueError):
    """An action the server will not send (``code``: ``bad_request`` or ``out_of_bounds``;
    ``dims``: the names of the offending dimensions, empty when the whole array is wrong)."""

    def __init__(self, code: str, message: str, dims: list[str] | None = None):
        super().__init__(message)
        self.code, self.dims = code, list(dims or [])


def _inside_f32(bound: np.ndarray, toward: float) -> np.ndarray:
    """float32 versions of float64 ``bound`` that lie on the inner side (toward ``toward``)."""
    b32 = bound.astype(np.float32)
    outside = (b32.astype(np.float64) < bound) if toward > 0 else (b32.astype(np.float64) > bound)
    return np.where(outside, np.nextafter(b32, np.float32(toward)), b32)


class ActionLimits:
    """The declared action space of ``spec`` as the server enforces it."""

    def __init__(self, spec: EnvSpec):
        self.names = [str(n) for n in spec.action_names]
        self.low = np.asarray(spec.action_low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(spec.action_high, dtype=np.float64).reshape(-1)
        if self.low.shape != (len(self.names),) or self.high.shape != (len(self.names),):
            raise ValueError(f"action bounds must have {len(self.names)} values ({self.names}), got "
                             f"{self.low.shape[0]} and {self.high.shape[0]}")
        if np.isnan(self.low).any() or np.isnan(self.high).any() or (self.low > self.high).any():
            raise ValueError(f"action bounds must satisfy low <= high, got {self.low.tolist()} / {self.high.tolist()}")
        self._low32 = _inside_f32(self.low, np.inf)
        self._high32 = _inside_f32(self.high, -np.inf)

    def to_dict(self) -> dict[str, Any]:
        """What ``welcome`` announces as ``action_limits``."""
        return {"policy": POLICY, "names": list(self.names), "low": [float(x) for x in self.low],
                "high": [float(x) for x in self.high]}

    def check(self, action: Any) -> np.ndarray:
        """The float32 action to send, or ActionRefused saying what is wrong."""
        n = len(self.names)
        if not isinstance(action, np.ndarray) or action.dtype.kind != "f":
            got = action.dtype.name if isinstance(action, np.ndarray) else type(action).__name__
            raise ActionRefused("bad_request", f"action must be a float array (float16/32/64), got {got}")
        if action.shape != (n,):
            raise ActionRefused("bad_request", f"action must have shape ({n},) {self.names}, got {list(action.shape)}")
        x = action.astype(np.float64)  # exact for every float dtype that travels
        bad = ~np.isfinite(x)
        if bad.any():
            dims = [self.names[i] for i in np.flatnonzero(bad)]
            raise ActionRefused("bad_request", f"action has non-finite values ({', '.join(dims)})", dims)
        out = (x < self.low) | (x > self.high)
        if out.any():
            idx = np.flatnonzero(out)
            what = "; ".join(f"{self.names[i]} = {x[i]:.6g} outside [{self.low[i]:g}, {self.high[i]:g}]" for i in idx)
            raise ActionRefused("out_of_bounds", f"action out of bounds: {what} (limits are enforced by rejection)",
                                [self.names[i] for i in idx])
        return np.clip(x.astype(np.float32), self._low32, self._high32)
