"""The policy server protocol (version 1): WebSocket + msgpack, shared by the server and every client.

Both sides use this module: the server (``server.py``) validates requests with
:func:`check_request` and builds replies with the ``*_result`` builders; a client builds requests
with :func:`hello` / :func:`infer` / :func:`capture` / ... and checks replies with
:func:`check_reply`, which raises :class:`ProtocolError` for an ``error`` frame. It imports numpy and
msgpack only. docs/policies.md ("Protocol") is the same text for people.

Transport
    One WebSocket connection per client (``ws://HOST:PORT``, any path). Every message is a
    **binary** frame holding one msgpack map with a string ``type``. Text frames, msgpack ext
    types (timestamps included), non-string map keys and nesting deeper than 32 levels are
    ``malformed``. Nothing is ever unpickled. permessage-deflate is off.

Arrays
    ``{"__nd__": "float32", "shape": [H, W], "data": <bin: little-endian, C order>}``. Allowed
    dtypes: bool, (u)int8/16/32/64, float16/32/64 (:data:`DTYPES`); object, string, void, complex
    never travel. ``len(data)`` must equal ``prod(shape) * itemsize``; at most 8 dimensions.
    Decoding copies (a writable array in native byte order); a round trip is bit-exact (NaN
    payloads and signed zeros included).

Observation (a map)
    ``images``  {camera name: uint8 (H, W, 3)}, every camera of the spec
    ``depth``   {camera name: float32 (H, W) metres, registered to that camera's image; 0 or
                non-finite = invalid}, optional, only cameras whose spec says ``has_depth``
    ``state``   float32 (S,) in robot units (S = spec ``state_dim``)
    ``prompt``  str, optional (a language instruction, for policies that take one)
    ``extras``  map of plain values, optional (passed to the adapter as is)

Spec (what the policy observes and outputs; in the server's ``hello``)
    ``cameras``  [{``name``, ``image_shape`` [H, W, 3], ``has_depth`` bool, ``intrinsics`` 3x3 list
                 or nil}], ``state_dim``, ``action_dim``, ``chunk`` (actions per inference),
    ``state_units``, ``action_units`` (str), ``grid`` [rows, cols] or nil (the scene camera's patch
    grid), ``action_names`` / ``state_names`` (lists or nil), ``normalization`` (map of plain values
    or nil: e.g. ``{"action": {"mean": [...], "std": [...]}}``), ``extras`` (map).

Token layout (the action head's memory, keys of every captured attention map)
    ``{"length": N, "counts": {kind: n}, "grids": [{"camera", "stream", "grid": [r, c]}],
    "slots": [{"kind", "camera", "cell": [row, col] or nil, "stream", "step"}]}``; ``kind`` is one
    of :data:`TOKEN_KINDS` (camera_cell, state, latent, wrist, other); a ``camera_cell`` names its
    camera and cell (on that camera's grid of ``grids``), and only a camera_cell does.

Messages (client -> server; every request but ``hello`` and ``bye`` carries an integer ``id``
>= 0 that the reply repeats; one request at a time per connection: a client sends the next one
after the reply)

    hello     {"protocol": 1, "token": str or nil, "client": str}
              -> {"type": "hello", "protocol": 1, "server": "stereopatch-policy-server/0.1.0",
                  "policy": name, "session": int, "capabilities": [...], "spec": spec,
                  "token_layout": layout or nil, "limits": {"max_message_bytes", "max_batch",
                  "max_image_side", "max_reply_bytes"}}
              The first message must be ``hello`` (else ``unauthorized``, fatal); a connection
              silent for 5 s is closed.
    infer     {"id", "observations": [B observations], "seed": int or nil,
               "history": [B lists of earlier observations, oldest first] or nil}
              -> {"type": "infer_result", "id", "actions": float32 (B, chunk, A) robot units,
                  "actions_normalized": float32 (B, chunk, A) or nil, "chunk": [chunk, A],
                  "server_ms": float}
              B <= ``max_batch``; B > 1 needs no capability (a server without ``batched`` loops),
              ``batched`` says the policy runs the batch in one pass. ``seed`` fixes a stochastic
              policy's noise (observation i gets the same noise whatever the batch: ``seeded``).
              ``history`` (needs nothing; used by a ``history`` policy, ignored by others): for each
              observation the steps before it in its rollout, at most 16; a policy that conditions
              on ``n_obs_steps`` (spec extras) steps reads the last ``n_obs_steps - 1`` and pads a
              shorter list in front with its oldest entry (the current observation when empty), as
              LeRobot's queues do after a reset. The server keeps no history: a rollout's client
              sends it (it saw every step), so a reconnect, another connection or a diagnostic call
              cannot change a rollout.
    capture   {"id", "observation": observation, "seed": int or nil, "history": [observations] or nil}
              needs ``attention``
              -> {"type": "capture_result", "id", "token_layout": layout,
                  "layers": [{"name": str, "kind": "cross" | "self", "weights": float32 (heads, Q, K)}],
                  "actions", "actions_normalized" (as infer, B = 1), "server_ms"}
              Per layer and **per head** (never averaged). ``K`` is the layout's length; ``cross``:
              Q = the action queries, ``self``: Q = K (memory tokens attending to memory tokens).
              Rows are softmax weights (non-negative, summing to 1). A capture is an explicit
              inference call: it must not advance a policy's action queue or ensembling.
    saliency  {"id", "observation": observation, "seed": int or nil, "units": "normalized" | "raw",
               "history": [observations] or nil}                                 needs ``saliency``
              -> {"type": "saliency_result", "id", "images": {camera: float32 (H, W, 3)},
                  "depth": {camera: float32 (H, W)}, "state": float32 (S,) or nil,
                  "objective": float, "actions", "actions_normalized", "seed", "server_ms"}
              Gradients of ``0.5 * ||A||_F^2`` over the predicted chunk (normalised units unless
              ``units`` is ``raw``) with respect to each camera image (pixel values scaled to
              [0, 1]), each depth map (per metre; only cameras with depth) and the state. A
              stochastic policy differentiates through its sampler from the noise ``seed`` fixes.
              ``history`` as for infer (the gradients are the current observation's).
    profile   {"id", "observation": observation, "repeats": 1..100}             needs ``profile``
              -> {"type": "profile_result", "id", "stages": [{"name": str, "ms": float}],
                  "total_ms": float, "repeats": int, "server_ms"}   (median over repeats, per stage)
    reset     {"id"}  -> {"type": "reset_result", "id"}   (clears a policy's queue / history)
    bye       {}      -> the server closes the connection (1000), nothing is answered

Errors
    ``{"type": "error", "id": request id or nil, "code": str, "message": one line, "fatal": bool}``;
    after a fatal one the server closes the connection. Codes (:data:`ERROR_CODES`):

    ==================  =====  =====================================================================
    version_mismatch    fatal  ``hello.protocol`` is not :data:`PROTOCOL_VERSION` (close 1002)
    unauthorized        fatal  missing / wrong token, or anything but ``hello`` first (close 1008)
    too_large           no     a message above ``max_message_bytes`` (checked before decoding), a
                               batch above ``max_batch``, an image side above ``max_image_side``;
                               a message above 4x ``max_message_bytes`` is cut off by the WebSocket
                               layer (close 1009)
    malformed           no     not msgpack, not a map with a string ``type``, a bad array, missing
                               or wrong fields, images that do not match the spec
    unknown_type        no     a ``type`` this protocol does not have
    capability_missing  no     the policy lacks what the request needs (``capture`` without
                               ``attention``, ...); the message names it
    policy_error        no     the adapter raised (the message is its one line)
    nan_output          no     the policy returned non-finite actions (nothing is sent on)
    ==================  =====  =====================================================================

    A client also raises :class:`ProtocolError` with the local codes :data:`LOCAL_ERROR_CODES`
    (``connection_lost``: the server went away mid-request; ``timeout``), never sent on the wire.

Versioning
    ``PROTOCOL_VERSION`` changes when a message changes incompatibly; new optional fields and new
    capabilities do not change it. Both sides ignore fields they do not know.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from .wire import (  # noqa: F401 - the wire layer, part of this module's API
    DTYPES, ERROR_CODES, FATAL_CODES, LOCAL_ERROR_CODES, MAX_DEPTH, MAX_DIM, MAX_ELEMENTS, MAX_NDIM, ND,
    ProtocolError, _int_or_none, _malformed, _short, decode_array, encode_array, error, pack, unpack)

PROTOCOL_VERSION = 1
SERVER_NAME = "stereopatch-policy-server"

DEFAULT_MAX_MESSAGE_BYTES = 64 << 20  # what the server accepts from a client (a batch of images)
DEFAULT_MAX_BATCH = 64
DEFAULT_MAX_IMAGE_SIDE = 2048
DEFAULT_MAX_REPLY_BYTES = 256 << 20  # what a client accepts (attention maps, saliency)
HARD_LIMIT_FACTOR = 4  # above this multiple of max_message_bytes the WebSocket layer closes (1009)
HELLO_TIMEOUT_S = 5.0
MAX_PROFILE_REPEATS = 100

REQUEST_TYPES = ("hello", "infer", "capture", "saliency", "profile", "reset", "bye")
REPLY_TYPES = {"hello": "hello", "infer": "infer_result", "capture": "capture_result",
               "saliency": "saliency_result", "profile": "profile_result", "reset": "reset_result"}
CAPABILITIES = ("batched", "normalized_actions", "attention", "saliency", "depth_input", "profile", "reset",
                "seeded", "history")
MAX_HISTORY = 16  # earlier observations per observation (a request's ``history``)
NEEDS = {"capture": "attention", "saliency": "saliency", "profile": "profile", "reset": "reset"}
TOKEN_KINDS = ("camera_cell", "state", "latent", "wrist", "other")
ATTENTION_KINDS = ("cross", "self")
# WebSocket close codes (RFC 6455)
CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_PROTOCOL, CLOSE_POLICY, CLOSE_TOO_BIG, CLOSE_INTERNAL = (
    1000, 1001, 1002, 1008, 1009, 1011)
CLOSE_FOR = {"version_mismatch": CLOSE_PROTOCOL, "unauthorized": CLOSE_POLICY}

@dataclass(frozen=True)
class Limits:
    """What a server accepts (announced in its ``hello``)."""

    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    max_batch: int = DEFAULT_MAX_BATCH
    max_image_side: int = DEFAULT_MAX_IMAGE_SIDE
    max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES

    def __post_init__(self):
        for k in ("max_message_bytes", "max_batch", "max_image_side", "max_reply_bytes"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"limit {k} must be a positive int, got {v!r}")

    def to_dict(self) -> dict[str, int]:
        return {"max_message_bytes": self.max_message_bytes, "max_batch": self.max_batch,
                "max_image_side": self.max_image_side, "max_reply_bytes": self.max_reply_bytes}

    @classmethod
    def from_dict(cls, d: Any) -> "Limits":
        if not isinstance(d, dict):
            raise _malformed("hello.limits must be a map")
        try:
            return cls(**{k: d[k] for k in ("max_message_bytes", "max_batch", "max_image_side") if k in d},
                       **({"max_reply_bytes": d["max_reply_bytes"]} if "max_reply_bytes" in d else {}))
        except ValueError as e:
            raise _malformed(f"hello.limits: {e}") from None


# ----------------------------------------------------------------------------------------------
# observations


def observation(images: Mapping[str, Any], state: Any, depth: Mapping[str, Any] | None = None,
                prompt: str | None = None, extras: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """An observation map (arrays converted: images uint8, depth and state float32)."""
    obs: dict[str, Any] = {"images": {str(k): np.asarray(v) for k, v in images.items()},
                           "state": np.asarray(state, np.float32)}
    if depth:
        obs["depth"] = {str(k): np.asarray(v, np.float32) for k, v in depth.items()}
    if prompt is not None:
        obs["prompt"] = str(prompt)
    if extras:
        obs["extras"] = dict(extras)
    return obs


def check_observation(obs: Any, spec: Mapping[str, Any] | None = None, limits: Limits | None = None,
                      where: str = "observation") -> dict[str, Any]:
    """Validate one observation map (against ``spec`` and ``limits`` when given): images uint8
    (H, W, 3), depth float32 (H, W) of the same H, W, state float32 (S,). Raises ProtocolError
    (``malformed``; ``too_large`` for an image side above the limit). Returns the observation with
    ``depth`` always a map."""
    if not isinstance(obs, dict):
        raise _malformed(f"{where} must be a map")
    images, depth, state = obs.get("images"), obs.get("depth") or {}, obs.get("state")
    if not isinstance(images, dict) or not isinstance(depth, dict):
        raise _malformed(f"{where}.images and {where}.depth must be maps of camera name -> array")
    side = limits.max_image_side if limits is not None else None
    for name, im in images.items():
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
            raise _malformed(f"{where}.images.{name} must be a uint8 (H, W, 3) array, got {_desc(im)}")
        if side is not None and max(im.shape[:2]) > side:
            raise ProtocolError("too_large", f"{where}.images.{name} is {im.shape[0]}x{im.shape[1]}, "
                                             f"the largest image side served is {side}")
    for name, d in depth.items():
        if name not in images:
            raise _malformed(f"{where}.depth.{name} has no image of that camera")
        if not isinstance(d, np.ndarray) or d.dtype != np.float32 or d.shape != images[name].shape[:2]:
            raise _malformed(f"{where}.depth.{name} must be a float32 (H, W) array matching its image "
                             f"{images[name].shape[:2]}, got {_desc(d)}")
    if not isinstance(state, np.ndarray) or state.dtype != np.float32 or state.ndim != 1:
        raise _malformed(f"{where}.state must be a float32 (S,) array, got {_desc(state)}")
    if "prompt" in obs and obs["prompt"] is not None and not isinstance(obs["prompt"], str):
        raise _malformed(f"{where}.prompt must be a string")
    if "extras" in obs and obs["extras"] is not None and not isinstance(obs["extras"], dict):
        raise _malformed(f"{where}.extras must be a map")
    if spec is not None:
        cams = {c["name"]: c for c in spec["cameras"]}
        if set(images) != set(cams):
            raise _malformed(f"{where} has cameras {sorted(images)}, the policy reads {sorted(cams)}")
        for name, im in images.items():
            want = tuple(cams[name]["image_shape"])
            if im.shape != want:
                raise _malformed(f"{where}.images.{name} is {list(im.shape)}, the policy reads {list(want)}")
        for name in depth:
            if not cams[name].get("has_depth"):
                raise _malformed(f"{where}.depth.{name}: the policy reads no depth from camera {name!r}")
        if state.shape[0] != spec["state_dim"]:
            raise _malformed(f"{where}.state has {state.shape[0]} values, the policy reads {spec['state_dim']}")
    return {**obs, "depth": depth}


def _desc(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} {list(x.shape)}"
    return type(x).__name__


# ----------------------------------------------------------------------------------------------
# spec and token layout


def camera_spec(name: str, image_shape: Sequence[int], has_depth: bool = False,
                intrinsics: Any = None) -> dict[str, Any]:
    return {"name": str(name), "image_shape": [int(s) for s in image_shape], "has_depth": bool(has_depth),
            "intrinsics": None if intrinsics is None else np.asarray(intrinsics, np.float64).tolist()}


def make_spec(cameras: Sequence[Mapping[str, Any]], state_dim: int, action_dim: int, chunk: int = 1, *,
              state_units: str = "robot units", action_units: str = "robot units",
              grid: Sequence[int] | None = None, action_names: Sequence[str] | None = None,
              state_names: Sequence[str] | None = None, normalization: Mapping[str, Any] | None = None,
              extras: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A spec map (see the module docstring), validated."""
    return check_spec({"cameras": [dict(c) for c in cameras], "state_dim": int(state_dim),
                       "action_dim": int(action_dim), "chunk": int(chunk), "state_units": state_units,
                       "action_units": action_units, "grid": None if grid is None else [int(g) for g in grid],
                       "action_names": None if action_names is None else [str(n) for n in action_names],
                       "state_names": None if state_names is None else [str(n) for n in state_names],
                       "normalization": None if normalization is None else dict(normalization),
                       "extras": dict(extras or {})})


def _pos_int(x: Any, what: str, zero: bool = False) -> int:
    if not isinstance(x, int) or isinstance(x, bool) or x < (0 if zero else 1):
        raise _malformed(f"{what} must be a {'non-negative' if zero else 'positive'} int, got {_short(x)}")
    return x


def check_spec(spec: Any) -> dict[str, Any]:
    """Validate a spec map; raises ProtocolError (malformed) naming the field."""
    if not isinstance(spec, dict):
        raise _malformed("spec must be a map")
    cams = spec.get("cameras")
    if not isinstance(cams, list):
        raise _malformed("spec.cameras must be a list")
    seen = set()
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not c["name"]:
            raise _malformed(f"spec.cameras[{i}] must be a map with a non-empty string name")
        if c["name"] in seen:
            raise _malformed(f"spec.cameras: camera {c['name']!r} appears twice")
        seen.add(c["name"])
        shp = c.get("image_shape")
        if (not isinstance(shp, list) or len(shp) != 3 or shp[2] != 3
                or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shp)):
            raise _malformed(f"spec.cameras[{i}].image_shape must be [H, W, 3], got {_short(shp)}")
        if not isinstance(c.get("has_depth", False), bool):
            raise _malformed(f"spec.cameras[{i}].has_depth must be a bool")
        K = c.get("intrinsics")
        if K is not None:
            try:
                Ka = np.asarray(K, np.float64)
            except (TypeError, ValueError):
                Ka = None
            if Ka is None or Ka.shape != (3, 3) or not np.isfinite(Ka).all():
                raise _malformed(f"spec.cameras[{i}].intrinsics must be a finite 3x3 list or nil")
    _pos_int(spec.get("state_dim"), "spec.state_dim", zero=True)
    _pos_int(spec.get("action_dim"), "spec.action_dim")
    _pos_int(spec.get("chunk", 1), "spec.chunk")
    for k in ("state_units", "action_units"):
        if not isinstance(spec.get(k, ""), str):
            raise _malformed(f"spec.{k} must be a string")
    g = spec.get("grid")
    if g is not None and (not isinstance(g, list) or len(g) != 2
                          or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in g)):
        raise _malformed(f"spec.grid must be [rows, cols] or nil, got {_short(g)}")
    for k, n in (("action_names", spec["action_dim"]), ("state_names", spec["state_dim"])):
        v = spec.get(k)
        if v is not None and (not isinstance(v, list) or len(v) != n or not all(isinstance(s, str) for s in v)):
            raise _malformed(f"spec.{k} must be nil or {n} strings")
    for k in ("normalization", "extras"):
        if spec.get(k) is not None and not isinstance(spec[k], dict):
            raise _malformed(f"spec.{k} must be a map or nil")
    return {"chunk": 1, "state_units": "robot units", "action_units": "robot units", "grid": None,
            "action_names": None, "state_names": None, "normalization": None, "extras": {}, **spec}


def token_slot(kind: str, camera: str | None = None, cell: Sequence[int] | None = None, stream: str | None = None,
               step: int = 0) -> dict[str, Any]:
    return {"kind": kind, "camera": camera, "cell": None if cell is None else [int(c) for c in cell],
            "stream": stream, "step": int(step)}


def camera_cells(camera: str, grid: Sequence[int], stream: str | None = None, step: int = 0) -> list[dict[str, Any]]:
    """A camera's grid cells as token slots, row-major."""
    return [token_slot("camera_cell", camera, (r, c), stream, step) for r in range(grid[0]) for c in range(grid[1])]


def token_layout(slots: Sequence[Mapping[str, Any]],
                 grids: Mapping[tuple[str, str | None], Sequence[int]] | None = None) -> dict[str, Any]:
    """A token layout map from its slots (memory order) and each ``(camera, stream)``'s grid, validated."""
    counts = {k: 0 for k in TOKEN_KINDS}
    for s in slots:
        counts[s["kind"]] = counts.get(s["kind"], 0) + 1
    return check_token_layout({"length": len(slots), "counts": counts,
                               "grids": [{"camera": c, "stream": s, "grid": [int(x) for x in g]}
                                         for (c, s), g in (grids or {}).items()],
                               "slots": [dict(s) for s in slots]})


def check_token_layout(d: Any) -> dict[str, Any]:
    """Validate a token layout map; raises ProtocolError (malformed)."""
    if not isinstance(d, dict) or not isinstance(d.get("slots"), list):
        raise _malformed("token_layout must be a map with a list of slots")
    grids = d.get("grids") or []
    if not isinstance(grids, list):
        raise _malformed("token_layout.grids must be a list")
    gmap = {}
    for g in grids:
        if (not isinstance(g, dict) or not isinstance(g.get("camera"), str) or not isinstance(g.get("grid"), list)
                or len(g["grid"]) != 2 or not all(isinstance(x, int) and x > 0 for x in g["grid"])):
            raise _malformed("token_layout.grids entries must be {camera, stream, grid: [rows, cols]}")
        gmap[(g["camera"], g.get("stream"))] = g["grid"]
    counts = {k: 0 for k in TOKEN_KINDS}
    for i, s in enumerate(d["slots"]):
        if not isinstance(s, dict) or s.get("kind") not in TOKEN_KINDS:
            raise _malformed(f"token_layout.slots[{i}].kind must be one of {', '.join(TOKEN_KINDS)}")
        cell, cam = s.get("cell"), s.get("camera")
        is_cell = s["kind"] == "camera_cell"
        if is_cell != (cell is not None and cam is not None):
            raise _malformed(f"token_layout.slots[{i}]: a camera_cell names its camera and cell, and only a "
                             f"camera_cell does")
        if cam is not None and not isinstance(cam, str):
            raise _malformed(f"token_layout.slots[{i}].camera must be a string or nil")
        if is_cell:
            if not (isinstance(cell, list) and len(cell) == 2 and all(isinstance(x, int) and x >= 0 for x in cell)):
                raise _malformed(f"token_layout.slots[{i}].cell must be [row, col]")
            g = gmap.get((cam, s.get("stream")))
            if g is not None and not (cell[0] < g[0] and cell[1] < g[1]):
                raise _malformed(f"token_layout.slots[{i}].cell {cell} lies outside {cam}'s grid {g}")
        if not isinstance(s.get("step", 0), int):
            raise _malformed(f"token_layout.slots[{i}].step must be an int")
        counts[s["kind"]] += 1
    n = len(d["slots"])
    if d.get("length", n) != n:
        raise _malformed(f"token_layout.length {d.get('length')} != its {n} slots")
    return {**d, "length": n, "counts": counts, "grids": grids}


# ----------------------------------------------------------------------------------------------
# requests (client -> server)


def hello(token: str | None, client: str = "client") -> dict[str, Any]:
    return {"type": "hello", "protocol": PROTOCOL_VERSION, "token": token, "client": str(client)}


def _with_history(msg: dict[str, Any], history: Any) -> dict[str, Any]:
    if history is not None:
        msg["history"] = [[dict(o) for o in h] for h in history] if msg["type"] == "infer" else [dict(o) for o in history]
    return msg


def infer(id: int, observations: Sequence[Mapping[str, Any]], seed: int | None = None,
          history: Sequence[Sequence[Mapping[str, Any]]] | None = None) -> dict[str, Any]:
    """``history``: per observation, the earlier observations of its rollout (oldest first)."""
    msg = {"type": "infer", "id": int(id), "observations": [dict(o) for o in observations], "seed": seed}
    return _with_history(msg, history)


def capture(id: int, observation: Mapping[str, Any], seed: int | None = None,
            history: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    msg = {"type": "capture", "id": int(id), "observation": dict(observation), "seed": seed}
    return _with_history(msg, history)


def saliency(id: int, observation: Mapping[str, Any], seed: int | None = None,
             units: str = "normalized", history: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    msg = {"type": "saliency", "id": int(id), "observation": dict(observation), "seed": seed, "units": units}
    return _with_history(msg, history)


def profile(id: int, observation: Mapping[str, Any], repeats: int = 5) -> dict[str, Any]:
    return {"type": "profile", "id": int(id), "observation": dict(observation), "repeats": int(repeats)}


def reset(id: int) -> dict[str, Any]:
    return {"type": "reset", "id": int(id)}


def bye() -> dict[str, Any]:
    return {"type": "bye"}


def _seed(msg: Mapping[str, Any], id: int | None) -> int | None:
    s = msg.get("seed")
    if s is not None and (not isinstance(s, int) or isinstance(s, bool) or not 0 <= s < 2 ** 63):
        raise _malformed(f"{msg['type']}.seed must be nil or an int in 0..2^63-1, got {_short(s)}", id)
    return s


def _history(h: Any, spec: Mapping[str, Any] | None, limits: Limits | None, where: str) -> list[dict[str, Any]]:
    """One observation's ``history``: a list of at most :data:`MAX_HISTORY` observations."""
    if not isinstance(h, list):
        raise _malformed(f"{where} must be a list of observations (oldest first)")
    if len(h) > MAX_HISTORY:
        raise ProtocolError("too_large", f"{where} holds {len(h)} observations, at most {MAX_HISTORY} are served")
    return [check_observation(o, spec, limits, f"{where}[{j}]") for j, o in enumerate(h)]


def check_hello(msg: Mapping[str, Any]) -> dict[str, Any]:
    """A client's hello: the version is checked first (version_mismatch), then the fields."""
    if msg.get("type") != "hello":
        raise ProtocolError("unauthorized", f"the first message must be hello, got {_short(msg.get('type'))}")
    v = msg.get("protocol")
    if v != PROTOCOL_VERSION or isinstance(v, bool):
        raise ProtocolError("version_mismatch", f"this server speaks protocol {PROTOCOL_VERSION}, the client "
                                                f"sent {_short(v)}")
    tok = msg.get("token")
    if tok is not None and not isinstance(tok, str):
        raise ProtocolError("unauthorized", "hello.token must be a string or nil")
    return dict(msg)


def check_request(msg: Mapping[str, Any], spec: Mapping[str, Any] | None = None,
                  limits: Limits | None = None, capabilities: Sequence[str] | None = None) -> dict[str, Any]:
    """Validate a request after ``hello`` (type, id, fields, observations against ``spec`` and
    ``limits``, the capability it needs). Raises ProtocolError carrying the request's id."""
    t = msg.get("type")
    id = _int_or_none(msg.get("id"))
    if t == "hello":
        raise _malformed("hello was already said on this connection", id)
    if t not in REQUEST_TYPES:
        raise ProtocolError("unknown_type", f"unknown message type {_short(t)} (known: "
                                            f"{', '.join(REQUEST_TYPES)})", id)
    if t == "bye":
        return dict(msg)
    if id is None or id < 0:
        raise _malformed(f"{t}.id must be a non-negative int, got {_short(msg.get('id'))}")
    need = NEEDS.get(t)
    if need is not None and capabilities is not None and need not in capabilities:
        raise ProtocolError("capability_missing", f"this policy lacks {need!r}, which {t} needs "
                                                  f"(it offers: {', '.join(capabilities) or 'infer only'})", id)
    out = dict(msg)
    try:
        if t == "infer":
            obs = msg.get("observations")
            if not isinstance(obs, list) or not obs:
                raise _malformed("infer.observations must be a non-empty list", id)
            if limits is not None and len(obs) > limits.max_batch:
                raise ProtocolError("too_large", f"a batch of {len(obs)} observations exceeds the limit of "
                                                 f"{limits.max_batch}", id)
            out["observations"] = [check_observation(o, spec, limits, f"observations[{i}]") for i, o in enumerate(obs)]
            out["seed"] = _seed(msg, id)
            hist = msg.get("history")
            if hist is not None and (not isinstance(hist, list) or len(hist) != len(obs)):
                raise _malformed(f"infer.history must be nil or a list of {len(obs)} lists (one per observation)", id)
            out["history"] = None if hist is None else [_history(h, spec, limits, f"history[{i}]")
                                                        for i, h in enumerate(hist)]
        elif t in ("capture", "saliency", "profile"):
            out["observation"] = check_observation(msg.get("observation"), spec, limits)
            out["seed"] = _seed(msg, id)
            hist = msg.get("history") if t != "profile" else None
            out["history"] = None if hist is None else _history(hist, spec, limits, "history")
            if t == "saliency":
                u = msg.get("units", "normalized")
                if u not in ("normalized", "raw"):
                    raise _malformed(f"saliency.units must be 'normalized' or 'raw', got {_short(u)}", id)
                out["units"] = u
            if t == "profile":
                r = msg.get("repeats", 5)
                if not isinstance(r, int) or isinstance(r, bool) or not 1 <= r <= MAX_PROFILE_REPEATS:
                    raise _malformed(f"profile.repeats must be an int in 1..{MAX_PROFILE_REPEATS}", id)
                out["repeats"] = r
    except ProtocolError as e:
        e.id = id
        raise
    return out


# ----------------------------------------------------------------------------------------------
# replies (server -> client)


def server_hello(policy: str, session: int, capabilities: Sequence[str], spec: Mapping[str, Any],
                 token_layout: Mapping[str, Any] | None, limits: Limits, server_version: str = "0.1.0") -> dict[str, Any]:
    return {"type": "hello", "protocol": PROTOCOL_VERSION, "server": f"{SERVER_NAME}/{server_version}",
            "policy": str(policy), "session": int(session), "capabilities": sorted(set(capabilities)),
            "spec": dict(spec), "token_layout": None if token_layout is None else dict(token_layout),
            "limits": limits.to_dict()}


def check_actions(actions: Any, batch: int, spec: Mapping[str, Any], what: str = "actions") -> np.ndarray:
    """The policy's actions as float32 (B, chunk, A): raises ProtocolError ``policy_error`` for a
    wrong shape and ``nan_output`` for non-finite values (checked in float64, before the cast)."""
    a = np.asarray(actions)
    if a.dtype.kind not in "fiu":
        raise ProtocolError("policy_error", f"the policy returned {what} of dtype {a.dtype}")
    A = spec["action_dim"]
    if a.ndim == 2 and batch == 1 and a.shape[-1] == A:  # one chunk without the batch axis
        a = a[None]
    if a.ndim != 3 or a.shape[0] != batch or a.shape[2] != A:
        raise ProtocolError("policy_error", f"the policy returned {what} of shape {list(a.shape)}, expected "
                                            f"[{batch}, chunk, {A}]")
    bad = ~np.isfinite(a.astype(np.float64))
    if bad.any():
        rows = sorted({int(i) for i in np.argwhere(bad)[:, 0]})
        raise ProtocolError("nan_output", f"the policy returned non-finite {what} for observation(s) "
                                          f"{rows[:8]}{'...' if len(rows) > 8 else ''}")
    return a.astype(np.float32)


def infer_result(id: int, actions: np.ndarray, actions_normalized: np.ndarray | None, server_ms: float) -> dict[str, Any]:
    return {"type": "infer_result", "id": int(id), "actions": actions, "actions_normalized": actions_normalized,
            "chunk": [int(actions.shape[1]), int(actions.shape[2])], "server_ms": float(server_ms)}


def capture_result(id: int, layout: Mapping[str, Any], layers: Sequence[Mapping[str, Any]], actions: np.ndarray,
                   actions_normalized: np.ndarray | None, server_ms: float) -> dict[str, Any]:
    return {"type": "capture_result", "id": int(id), "token_layout": dict(layout),
            "layers": [{"name": str(la["name"]), "kind": la["kind"],
                        "weights": np.asarray(la["weights"], np.float32)} for la in layers],
            "actions": actions, "actions_normalized": actions_normalized, "server_ms": float(server_ms)}


def check_layers(layers: Any, layout: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Validate captured attention layers against the layout: float (heads, Q, K) with K the
    layout's length (Q == K for ``self``), finite and non-negative. Raises ProtocolError
    ``policy_error`` (the server checks what its adapter returned) ."""
    if not isinstance(layers, (list, tuple)) or not layers:
        raise ProtocolError("policy_error", "the policy captured no attention layers")
    K = layout["length"]
    out = []
    for i, la in enumerate(layers):
        if not isinstance(la, Mapping) or not isinstance(la.get("name"), str) or la.get("kind") not in ATTENTION_KINDS:
            raise ProtocolError("policy_error", f"attention layer {i} must be a map with a string name and kind "
                                                f"'cross' or 'self'")
        w = np.asarray(la.get("weights"))
        if w.dtype.kind != "f" or w.ndim != 3 or w.shape[2] != K or (la["kind"] == "self" and w.shape[1] != K):
            raise ProtocolError("policy_error", f"attention layer {la['name']!r} has weights {_desc(w)}, expected "
                                                f"float (heads, {'K' if la['kind'] == 'self' else 'Q'}, K={K})")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ProtocolError("nan_output", f"attention layer {la['name']!r} has non-finite or negative weights")
        out.append({"name": la["name"], "kind": la["kind"], "weights": w.astype(np.float32)})
    return out


def saliency_result(id: int, images: Mapping[str, np.ndarray], depth: Mapping[str, np.ndarray],
                    state: np.ndarray | None, objective: float, actions: np.ndarray,
                    actions_normalized: np.ndarray | None, seed: int | None, server_ms: float) -> dict[str, Any]:
    return {"type": "saliency_result", "id": int(id),
            "images": {k: np.asarray(v, np.float32) for k, v in images.items()},
            "depth": {k: np.asarray(v, np.float32) for k, v in depth.items()},
            "state": None if state is None else np.asarray(state, np.float32), "objective": float(objective),
            "actions": actions, "actions_normalized": actions_normalized, "seed": seed, "server_ms": float(server_ms)}


def profile_result(id: int, stages: Sequence[Mapping[str, Any]], repeats: int, server_ms: float) -> dict[str, Any]:
    st = [{"name": str(s["name"]), "ms": float(s["ms"])} for s in stages]
    return {"type": "profile_result", "id": int(id), "stages": st, "total_ms": float(sum(s["ms"] for s in st)),
            "repeats": int(repeats), "server_ms": float(server_ms)}


def reset_result(id: int) -> dict[str, Any]:
    return {"type": "reset_result", "id": int(id)}


def check_reply(msg: Mapping[str, Any], request_type: str, id: int | None = None) -> dict[str, Any]:
    """A client's check of one reply: an ``error`` frame raises :class:`ProtocolError` with its code
    and message; otherwise the type must answer ``request_type`` (and repeat ``id``) and the arrays
    it carries have the documented dtypes/shapes (``malformed`` if not)."""
    t = msg.get("type")
    if t == "error":
        code = msg.get("code") if isinstance(msg.get("code"), str) else "malformed"
        raise ProtocolError(code, str(msg.get("message") or code), _int_or_none(msg.get("id")), bool(msg.get("fatal")))
    want = REPLY_TYPES.get(request_type)
    if t != want:
        raise _malformed(f"expected {want} in answer to {request_type}, got {_short(t)}", id)
    if id is not None and msg.get("id") != id:
        raise _malformed(f"the reply answers id {_short(msg.get('id'))}, expected {id}", id)
    if t == "hello":
        if msg.get("protocol") != PROTOCOL_VERSION:
            raise ProtocolError("version_mismatch", f"the server speaks protocol {_short(msg.get('protocol'))}, "
                                                    f"this client {PROTOCOL_VERSION}")
        caps = msg.get("capabilities")
        if not isinstance(caps, list) or not all(isinstance(c, str) for c in caps):
            raise _malformed("hello.capabilities must be a list of strings")
        out = dict(msg)
        out["spec"] = check_spec(msg.get("spec"))
        out["token_layout"] = None if msg.get("token_layout") is None else check_token_layout(msg["token_layout"])
        out["limits"] = Limits.from_dict(msg.get("limits"))
        return out
    if t in ("infer_result", "capture_result", "saliency_result"):
        a = msg.get("actions")
        if not isinstance(a, np.ndarray) or a.dtype != np.float32 or a.ndim != 3:
            raise _malformed(f"{t}.actions must be a float32 (B, chunk, A) array, got {_desc(a)}", id)
        an = msg.get("actions_normalized")
        if an is not None and (not isinstance(an, np.ndarray) or an.shape != a.shape):
            raise _malformed(f"{t}.actions_normalized must be nil or shaped like actions", id)
    if t == "capture_result":
        layout = check_token_layout(msg.get("token_layout"))
        try:
            layers = check_layers(msg.get("layers"), layout)
        except ProtocolError as e:
            raise _malformed(e.message, id) from None
        return {**msg, "token_layout": layout, "layers": layers}
    if t == "saliency_result":
        for k in ("images", "depth"):
            v = msg.get(k)
            if not isinstance(v, dict) or not all(isinstance(x, np.ndarray) for x in v.values()):
                raise _malformed(f"saliency_result.{k} must be a map of camera name -> array", id)
    if t == "profile_result":
        st = msg.get("stages")
        if not isinstance(st, list) or not all(isinstance(s, dict) and isinstance(s.get("name"), str)
                                               and isinstance(s.get("ms"), (int, float)) for s in st):
            raise _malformed("profile_result.stages must be a list of {name, ms}", id)
    return dict(msg)
