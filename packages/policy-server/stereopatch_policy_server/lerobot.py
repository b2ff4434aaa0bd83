"""LeRobot ACT and Diffusion Policy behind the policy server: LeRobot's own classes, processors and
normalisation, run in LeRobot's environment (``.venv-lerobot``; docs/policies.md, "LeRobot").

``python -m stereopatch_policy_server.lerobot --checkpoint DIR [--port N] [--host H] [...]``
serves the ``pretrained_model/`` folder at DIR (or DIR/pretrained_model, or a ``lerobot-train``
output's ``checkpoints/last/pretrained_model``) and prints the server's JSON line (``url``, ...).

What it loads: ``config.json`` (the policy type picks LeRobot's class), ``model.safetensors``
(``PreTrainedPolicy.from_pretrained``), ``policy_preprocessor.json`` / ``policy_postprocessor.json``
with their state files (``PolicyProcessorPipeline.from_pretrained``: the normaliser and its
statistics). A folder holding a pickle-based file (``.pt .pth .ckpt .pkl .pickle .bin``) is refused,
as the project refuses them for its own checkpoints. ``pretrained_backbone_weights`` is cleared
before the model is built (the weights come from ``model.safetensors``), so loading never downloads.

Observations: every LeRobot image feature ``observation.images.NAME`` is the protocol camera
``NAME`` (uint8 (H, W, 3) -> LeRobot's ``preprocess_observation``: float [0, 1], channels first),
except a depth image: a feature named ``depth`` (or one whose dataset info carries
``stereopatch.depth_image``, as ``stereopatch export --depth-profile lerobot-0.4`` writes it). It is
the scene camera's depth (``has_depth``): the metric depth map that arrives is turned into the same
8-bit log-quantised grey image the export wrote (R = G = B = code; quantiser settings from the
training dataset's ``meta/info.json`` when reachable, else the export's defaults) and given to the
policy under its feature name. ``observation.state`` is the state; the state and action names are
the training dataset's (``meta/info.json``) when reachable, for the contract check.

ACT (``ACTPolicy``): ``infer`` is ``predict_action_chunk`` (the whole chunk, batched: one pass for B
observations); the policy's action queue and temporal ensembler are never touched by the server
(a client executes the chunk: the spec's extras give ``n_action_steps`` and ``temporal_ensemble``).
``capture`` is one more explicit ``predict_action_chunk`` call during which every
``nn.MultiheadAttention`` of the transformer encoder and decoder is called with
``need_weights=True, average_attn_weights=False`` (forward pre-hooks attached for that call only):
per layer and per head, the decoder's cross-attention from each action query over the memory
``[latent, state, (environment state), each camera's backbone grid row-major]`` (kind ``cross``) and
the encoder's self-attention over the same memory (kind ``self``). A cell ``(r, c)`` of a camera's
grid covers that camera's pixels ``[r * sh, (r + 1) * sh) x [c * sw, (c + 1) * sw)`` with
``(sh, sw) = image size / grid`` (the backbone's stride, 32 for a ResNet, 16 with a dilated final
stage: spec extras ``backbone_stride``).

Diffusion Policy (``DiffusionPolicy``, its part in ``lerobot_dp.py``): ``infer`` runs LeRobot's
``generate_actions`` on the ``n_obs_steps`` frames LeRobot's observation queue holds at that step:
the request's ``history`` (the rollout's earlier observations; capability ``history`` when
``n_obs_steps > 1``) and the observation, padded in front with the oldest (the observation itself
when no history is given: what ``select_action`` does on an episode's first step). A request's
``seed`` seeds torch's generator for the sampler's initial noise and every DDPM step, per
observation (so a batch gives each observation the chunk it gets alone, ``seeded``): with its
history, that equals ``torch.manual_seed(seed); policy.select_action(obs)`` at a step where
LeRobot's action queue is empty. ``saliency`` differentiates through the whole sampler from that
seed (the gradients are the current observation's). ``capture`` returns, beside that seed's
chunk, each camera's spatial-softmax maps as one ``cross`` layer (1 head; the K keypoints as queries
over the memory of every camera's feature grid, zero outside the camera's own cells; each row sums to
1 and its expected cell position is LeRobot's keypoint). The grid is that of the centre crop (and
resize) LeRobot applies at evaluation: spec extras ``spatial_softmax`` give per camera its ``grid``,
``resize``, ``crop`` and ``offset`` (:func:`keypoint_pixels` maps a keypoint to the camera's pixels;
``keypoints`` returns them in process). A policy that keeps no attention (the UNet) has no
attention maps beyond these. ``capture`` and ``saliency`` take a ``history`` too (else the frame is
repeated); ``keypoints`` and ``profile`` read the current frame only.

Both: ``saliency`` (gradients per camera image in [0, 1] units, per depth map per metre through the
quantiser's continuous form, and the state), ``profile`` (per stage: inputs, preprocessor, backbone /
encoder / decoder or image encoder / sampler, postprocessor), ``reset``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import protocol as P
from .adapter import AdapterError, PolicyAdapter
from .lerobot_dp import DiffusionParts, keypoint_pixels  # noqa: F401 - keypoint_pixels: this module's API too

PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")
REQUIRED_FILES = ("config.json", "model.safetensors")
IMAGE_PREFIX = "observation.images."
DEPTH_INFO_KEY = "stereopatch.depth_image"
# the export's lerobot-0.4 depth profile defaults (stereopatch export --depth-profile lerobot-0.4)
DEFAULT_DEPTH_IMAGE = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True, "bits": 8}
SUPPORTED = ("act", "diffusion")
_MHA_ARGS = ("key_padding_mask", "need_weights", "attn_mask", "average_attn_weights", "is_causal")


class CheckpointRefused(ValueError):
    """A LeRobot checkpoint folder that cannot be served (one line naming the problem)."""


# ----------------------------------------------------------------------------------------------
# the checkpoint folder


def find_pretrained_model(path: str | os.PathLike) -> Path:
    """The ``pretrained_model`` folder named by ``path`` (it, ``path/pretrained_model``, or a
    ``lerobot-train`` output's ``checkpoints/last/pretrained_model``), checked: it holds
    ``config.json`` and ``model.safetensors`` and no pickle-based file. Raises CheckpointRefused."""
    p = Path(path).expanduser()
    if p.is_file():
        if p.suffix.lower() in PICKLE_SUFFIXES:
            raise CheckpointRefused(f"{p} is a pickle-based file ({p.suffix}), refused as a policy checkpoint: "
                                    f"loading a pickle runs arbitrary code; give the pretrained_model/ folder "
                                    f"(config.json + model.safetensors)")
        p = p.parent
    if not p.is_dir():
        raise CheckpointRefused(f"no such checkpoint folder: {p}")
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file():
            p = cand
            break
    pickles = sorted(str(f.relative_to(p)) for f in p.rglob("*") if f.is_file() and f.suffix.lower() in PICKLE_SUFFIXES)
    if pickles:
        raise CheckpointRefused(f"{p} holds pickle-based files ({', '.join(pickles[:5])}), refused: loading a pickle "
                                f"runs arbitrary code; a LeRobot pretrained_model/ folder needs only config.json, "
                                f"model.safetensors and the processor .json/.safetensors files")
    missing = [f for f in REQUIRED_FILES if not (p / f).is_file()]
    if missing:
        raise CheckpointRefused(f"{p} is not a LeRobot pretrained_model folder: {', '.join(missing)} missing")
    try:
        kind = json.loads((p / "config.json").read_text()).get("type")
    except (OSError, ValueError) as e:
        raise CheckpointRefused(f"{p / 'config.json'} is not readable JSON: {e}") from None
    if kind not in SUPPORTED:
        raise CheckpointRefused(f"{p}: policy type {kind!r} is not served (supported: {', '.join(SUPPORTED)})")
    return p


def dataset_info(folder: Path) -> dict[str, Any] | None:
    """The training dataset's ``meta/info.json`` (``train_config.json`` -> ``dataset.root``), or None
    when the checkpoint does not say or the dataset is not on this machine."""
    try:
        ds = json.loads((folder / "train_config.json").read_text()).get("dataset") or {}
        root, repo = ds.get("root"), ds.get("repo_id")
        if not root and isinstance(repo, str) and repo:  # LeRobot's cache of a hub dataset
            home = os.environ.get("HF_LEROBOT_HOME") or str(Path("~/.cache/huggingface/lerobot").expanduser())
            root = str(Path(home) / repo)
        info = json.loads((Path(root) / "meta" / "info.json").read_text()) if root else None
    except (OSError, ValueError, TypeError, AttributeError):
        return None
    return info if isinstance(info, dict) else None


def _depth_image_settings(info: Mapping[str, Any] | None, feature: str) -> dict[str, Any] | None:
    """The depth-image quantiser the training dataset declared for ``feature``, or None."""
    feat = ((info or {}).get("features") or {}).get(feature) or {}
    q = (feat.get("info") or {}).get(DEPTH_INFO_KEY)
    return dict(q) if isinstance(q, dict) else None


def _feature_names(info: Mapping[str, Any] | None, feature: str, dim: int) -> list[str] | None:
    """The dataset's names of a vector feature (a list of ``dim`` strings, or a map holding one), or None."""
    names = (((info or {}).get("features") or {}).get(feature) or {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return names
    return None


def depth_to_image(depth: np.ndarray, q: Mapping[str, Any]) -> np.ndarray:
    """Metric depth (H, W) -> the lerobot-0.4 depth profile's (H, W, 3) uint8 frame: R = G = B = the
    log (or linear) quantiser's code at ``bits`` bits; invalid depth (0, negative, NaN) -> code 0."""
    d = np.asarray(depth, np.float32)
    qmax = (1 << int(q.get("bits", 8))) - 1
    dmin, dmax, s = np.float32(q["depth_min"]), np.float32(q["depth_max"]), np.float32(q["shift"])
    with np.errstate(divide="ignore", invalid="ignore"):
        if q.get("use_log", True):
            lo, hi = math.log(float(dmin + s)), math.log(float(dmax + s))
            norm = (np.log(d + s) - lo) / (hi - lo)
        else:
            norm = (d - dmin) / np.float32(dmax - dmin)
    norm = np.nan_to_num(norm, nan=0.0, posinf=1.0, neginf=0.0)
    codes = np.rint(norm * qmax).clip(0, qmax).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(codes[..., None], 3, axis=-1))


def _depth_image_slope(depth: np.ndarray, q: Mapping[str, Any]) -> np.ndarray:
    """d(code / qmax)/d(depth) of the quantiser's continuous form (0 where the code is clipped)."""
    d = np.asarray(depth, np.float64)
    dmin, dmax, s = float(q["depth_min"]), float(q["depth_max"]), float(q["shift"])
    with np.errstate(divide="ignore", invalid="ignore"):
        if q.get("use_log", True):
            slope = 1.0 / ((d + s) * (math.log(dmax + s) - math.log(dmin + s)))
        else:
            slope = np.full_like(d, 1.0 / (dmax - dmin))
    inside = np.isfinite(d) & (d > dmin) & (d < dmax)
    return np.where(inside, slope, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the adapter


class LeRobotAdapter(DiffusionParts, PolicyAdapter):
    """A LeRobot ACT or Diffusion Policy with its pre/post processors (see the module docstring)."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, *, name: str | None = None,
                 depth_image: Mapping[str, Any] | None = None, depth_feature: str | None = None,
                 scene_camera: str | None = None,
                 feature_names: Mapping[str, Sequence[str] | None] | None = None):
        import torch

        self.torch = torch
        self.policy, self.pre, self.post = policy.eval(), preprocessor, postprocessor
        cfg = policy.config
        self.cfg, self.kind = cfg, cfg.type
        if self.kind not in SUPPORTED:
            raise AdapterError(f"policy type {self.kind!r} is not served (supported: {', '.join(SUPPORTED)})")
        self.name = name or f"lerobot-{self.kind}"
        self.device = torch.device(cfg.device or "cpu")
        self.image_keys = list(cfg.image_features)  # the policy's camera order (memory order for ACT)
        names = [k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k for k in self.image_keys]
        if depth_feature is None:
            depth_feature = next((k for k, n in zip(self.image_keys, names) if n == "depth"), None)
        self.depth_key = depth_feature
        self.cam_of_key = {k: n for k, n in zip(self.image_keys, names) if k != depth_feature}
        cams = list(self.cam_of_key.values())
        if self.depth_key is not None and not cams:
            raise AdapterError("the policy takes a depth image but no camera image to register it to")
        self.scene = scene_camera or ("rgb" if "rgb" in cams else (cams[0] if cams else None))
        self.depth_q = dict(DEFAULT_DEPTH_IMAGE, **(depth_image or {}))
        self.names = {k: list(v) for k, v in (feature_names or {}).items() if v}  # the dataset's state / action names
        shapes = {k: tuple(int(s) for s in cfg.input_features[k].shape) for k in self.image_keys}
        self.shapes = shapes
        if self.depth_key is not None and shapes[self.depth_key] != shapes[self._key_of(self.scene)]:
            raise AdapterError(f"depth image {shapes[self.depth_key]} and camera {self.scene!r} "
                               f"{shapes[self._key_of(self.scene)]} differ in shape")
        self.state_dim = int(cfg.robot_state_feature.shape[0]) if cfg.robot_state_feature else 0
        self.action_dim = int(cfg.action_feature.shape[0])
        self.env_state = cfg.env_state_feature is not None
        if self.env_state:
            raise AdapterError("policies that read observation.environment_state are not served (the protocol "
                               "carries images, depth and state)")
        self.grids: dict[str, tuple[int, int]] = {}
        self.stride: int | None = None
        self._init_act() if self.kind == "act" else self._init_dp()
        caps = {"normalized_actions", "saliency", "profile", "reset", "attention"}
        caps.add("batched" if self.kind == "act" else "seeded")
        if self.kind == "diffusion" and int(cfg.n_obs_steps) > 1:
            caps.add("history")
        if self.depth_key is not None:
            caps.add("depth_input")
        self.capabilities = frozenset(caps)
        self._spec = self._make_spec()

    # -- construction ------------------------------------------------------------------------------
    def _key_of(self, cam: str) -> str:
        return next(k for k, n in self.cam_of_key.items() if n == cam)

    def _init_act(self) -> None:
        torch = self.torch
        model = self.policy.model
        with torch.inference_mode():
            for k in self.image_keys:  # the backbone's grid of every camera, from the backbone itself
                C, H, W = self.shapes[k]
                fm = model.backbone(torch.zeros(1, C, H, W, device=self.device))["feature_map"]
                self.grids[k] = (int(fm.shape[-2]), int(fm.shape[-1]))
        self.stride = 16 if self.cfg.replace_final_stride_with_dilation else 32
        self.attn_modules: list[tuple[str, Any, str]] = [
            (f"encoder.layers.{i}.self_attn", la.self_attn, "self") for i, la in enumerate(model.encoder.layers)]
        self.attn_modules += [(f"decoder.layers.{i}.multihead_attn", la.multihead_attn, "cross")
                              for i, la in enumerate(model.decoder.layers)]
        slots = [P.token_slot("latent")]
        if self.cfg.robot_state_feature:
            slots.append(P.token_slot("state"))
        grids = {}
        for k in self.image_keys:
            cam, stream = (self.scene, "depth") if k == self.depth_key else (self.cam_of_key[k], None)
            slots += P.camera_cells(cam, self.grids[k], stream)
            grids[(cam, stream)] = self.grids[k]
        self._layout = P.token_layout(slots, grids)

    def _stats(self) -> dict[str, Any] | None:
        steps = getattr(self.pre, "steps", [])
        norm = next((s for s in steps if type(s).__name__ == "NormalizerProcessorStep"), None)
        st = getattr(norm, "stats", None) or {}
        out: dict[str, Any] = {}
        for key, short in (("observation.state", "state"), ("action", "action")):
            s = st.get(key) or {}
            vals = {f: [float(x) for x in np.asarray(s[f].cpu() if hasattr(s[f], "cpu") else s[f]).reshape(-1)]
                    for f in ("mean", "std", "min", "max") if f in s}
            if vals:
                out[short] = vals
        if not out:
            return None
        modes = {str(k): str(getattr(v, "value", v)).lower() for k, v in self.cfg.normalization_mapping.items()}
        # the contract check's names of the action's mode: meanstd / minmax (identity: none needed)
        mode = {"mean_std": "meanstd", "min_max": "minmax"}.get(modes.get("ACTION", "mean_std"), modes.get("ACTION"))
        return {"mode": mode, "lerobot_modes": [f"{k}={v}" for k, v in modes.items()], **out}

    def _make_spec(self) -> dict[str, Any]:
        cfg = self.cfg
        cams = []
        for k, cam in self.cam_of_key.items():
            C, H, W = self.shapes[k]
            if C != 3:
                raise AdapterError(f"camera {cam!r} has {C} channels; the protocol carries RGB images (3)")
            cams.append(P.camera_spec(cam, (H, W, 3), has_depth=self.depth_key is not None and cam == self.scene))
        if self.kind == "act":
            chunk, n_exec = int(cfg.chunk_size), int(cfg.n_action_steps)
            te = cfg.temporal_ensemble_coeff
        else:
            chunk, n_exec, te = int(cfg.n_action_steps), int(cfg.n_action_steps), None
        obs_keys = {c: c for c in self.cam_of_key.values() if c in ("rgb", "rgb_right", "wrist")}
        extras: dict[str, Any] = {"framework": "lerobot", "policy_type": self.kind, "head": self.kind,
                                  "n_action_steps": n_exec, "temporal_ensemble": None if te is None else float(te),
                                  "n_obs_steps": int(cfg.n_obs_steps), "observation_keys": obs_keys,
                                  "lerobot_features": {**{k: list(self.shapes[k]) for k in self.image_keys},
                                                       "observation.state": [self.state_dim],
                                                       "action": [self.action_dim]}}
        extras["lacks"] = self._lacks()
        if self.depth_key is not None:
            extras["depth_image"] = {"feature": self.depth_key, "camera": self.scene, **self.depth_q}
        extras["grids"] = {k: list(g) for k, g in self.grids.items()}
        if self.kind == "act":
            extras["backbone_stride"] = self.stride
        else:
            extras["spatial_softmax"] = {k: dict(m) for k, m in self.kp_maps.items()}
        scene_grid = self.grids.get(self._key_of(self.scene)) if self.scene and self.grids else None
        return P.make_spec(cams, self.state_dim, self.action_dim, chunk,
                           state_units="robot units", action_units="robot units",
                           state_names=self.names.get("state"), action_names=self.names.get("action"),
                           grid=None if scene_grid is None else list(scene_grid), normalization=self._stats(),
                           extras=extras)

    def _lacks(self) -> dict[str, str]:
        """Each protocol capability this policy does not offer, with the reason (spec extras ``lacks``)."""
        why = {"seeded": "ACT is deterministic at inference (LeRobot feeds its decoder a zero latent)",
               "batched": "one sampler run per observation, each from the request's seed (so a batch "
                          "gives each observation the chunk it gets alone)",
               "depth_input": "the policy reads no depth image (no observation.images.depth feature)",
               "history": "the policy conditions on the current observation only (n_obs_steps = 1)"}
        out = {c: why.get(c, "not offered by the LeRobot adapter") for c in P.CAPABILITIES if c not in self.capabilities}
        if self.kind == "act":
            out["attention (not captured)"] = ("the decoder's self-attention among the action queries and the VAE "
                                               "encoder (training only) are not captured")
        else:
            out["attention (not captured)"] = ("the UNet has no attention; the captured maps are the spatial "
                                               "softmax of each camera's encoder")
        return out

    def spec(self) -> dict[str, Any]:
        return self._spec

    def token_layout(self) -> dict[str, Any] | None:
        return self._layout

    # -- observations -> LeRobot's batch ---------------------------------------------------------
    def _raw_batch(self, observations: Sequence[Mapping[str, Any]]) -> tuple[dict[str, Any], np.ndarray | None]:
        """LeRobot's ``preprocess_observation`` of the observations (before the preprocessor); also
        the scene depth maps (B, H, W) when the policy takes depth."""
        from lerobot.envs.utils import preprocess_observation

        pixels, depths = {}, None
        for k, cam in self.cam_of_key.items():
            pixels[k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k] = np.stack(
                [o["images"][cam] for o in observations])
        if self.depth_key is not None:
            maps = [(o.get("depth") or {}).get(self.scene) for o in observations]
            if any(m is None for m in maps):
                raise AdapterError(f"camera {self.scene!r} needs a depth map in every observation (the policy "
                                   f"reads {self.depth_key})")
            depths = np.stack(maps).astype(np.float32)
            pixels[self.depth_key[len(IMAGE_PREFIX):]] = np.stack([depth_to_image(d, self.depth_q) for d in depths])
        raw = {"pixels": pixels}
        if self.state_dim:
            raw["agent_pos"] = np.stack([np.asarray(o["state"], np.float32) for o in observations])
        return preprocess_observation(raw), depths

    def _prepare(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self.pre(batch)

    def _post(self, a_n: Any) -> np.ndarray:
        return self.post(a_n).detach().float().cpu().numpy()

    @contextlib.contextmanager
    def _seeded(self, seed: int | None):
        torch = self.torch
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(0 if seed is None else int(seed))
            yield

    def _act_chunk(self, batch: dict[str, Any], grad: bool = False) -> Any:
        fn = type(self.policy).predict_action_chunk
        fn = getattr(fn, "__wrapped__", fn) if grad else fn  # LeRobot's own call, without its no_grad
        return fn(self.policy, batch)

    # -- the protocol's calls ---------------------------------------------------------------------
    def infer_batch(self, observations, seed=None, history=None):
        torch = self.torch
        if self.kind == "act":
            with torch.inference_mode():
                raw, _ = self._raw_batch(observations)
                a_n = self._act_chunk(self._prepare(raw))
                return self._post(a_n), a_n.float().cpu().numpy()
        outs, outs_n = [], []
        for i, o in enumerate(observations):  # per observation, each from the request's seed (batch-invariant)
            a_n, _ = self._dp_chunk(o, None if history is None else history[i], seed)
            outs.append(self._post(a_n))
            outs_n.append(a_n.float().cpu().numpy())
        return np.concatenate(outs), np.concatenate(outs_n)

    def capture(self, observation, seed=None, history=None):
        return self._capture_act(observation) if self.kind == "act" else self._capture_dp(observation, seed, history)

    def _capture_act(self, observation):
        """One explicit ``predict_action_chunk`` call with every attention module asked for its
        per-head weights (hooks attached for this call only; the action queue is never touched)."""
        torch = self.torch
        captured: dict[str, Any] = {}
        handles = []

        def pre(mod, args, kwargs):  # per-head weights out of nn.MultiheadAttention, for this call only
            kwargs = dict(kwargs)
            for k, v in zip(_MHA_ARGS, args[3:]):
                kwargs[k] = v
            kwargs.update(need_weights=True, average_attn_weights=False)
            return args[:3], kwargs

        def post(name):
            def hook(mod, args, kwargs, output):
                captured[name] = output[1].detach()
            return hook

        try:
            for name, mod, _kind in self.attn_modules:
                handles.append(mod.register_forward_pre_hook(pre, with_kwargs=True))
                handles.append(mod.register_forward_hook(post(name), with_kwargs=True))
            with torch.inference_mode():
                raw, _ = self._raw_batch([observation])
                a_n = self._act_chunk(self._prepare(raw))
        finally:
            for h in handles:
                h.remove()
        missing = [n for n, _m, _k in self.attn_modules if n not in captured]
        if missing:
            raise AdapterError(f"attention modules {missing} were not called by the forward pass")
        layers = [{"name": n, "kind": kind, "weights": captured[n][0].float().cpu().numpy()}
                  for n, _m, kind in self.attn_modules]
        return {"token_layout": self._layout, "layers": layers, "actions": self._post(a_n),
                "actions_normalized": a_n.float().cpu().numpy()}

    def saliency(self, observation, seed=None, units="normalized", history=None):
        """Gradients with respect to the current observation (DP: the last of its frames; without a
        history its padding copies are the same leaf, as the repeated frame is in LeRobot's queue)."""
        torch = self.torch
        frames, index = self._dp_frames(observation, history) if self.kind == "diffusion" else ([observation], [0])
        raw, depths = self._raw_batch(frames)
        leaves = {k: v.detach().clone().requires_grad_(True) for k, v in raw.items()}
        ctx = self._seeded(seed) if self.kind == "diffusion" else contextlib.nullcontext()
        with torch.enable_grad(), ctx:
            batch = self._prepare(dict(leaves))
            if self.kind == "act":
                a_n = self._act_chunk(batch, grad=True)
            else:
                a_n = self.policy.diffusion.generate_actions(self._dp_stack(batch, index))
            target = a_n if units == "normalized" else self.post(a_n)
            obj = 0.5 * (target ** 2).sum()
            keys = list(leaves)
            grads = torch.autograd.grad(obj, [leaves[k] for k in keys], allow_unused=True)
        g = {k: (torch.zeros_like(leaves[k]) if gr is None else gr).detach() for k, gr in zip(keys, grads)}
        images = {cam: g[k][-1].permute(1, 2, 0).float().cpu().numpy() for k, cam in self.cam_of_key.items()}
        depth = {}
        if self.depth_key is not None:
            gd = g[self.depth_key][-1].sum(0).float().cpu().numpy()  # R = G = B = code / qmax
            depth[self.scene] = gd * _depth_image_slope(depths[-1], self.depth_q)
        state = g["observation.state"][-1].float().cpu().numpy() if "observation.state" in g else None
        a_n = a_n.detach()
        return {"images": images, "depth": depth, "state": state, "objective": float(obj.detach()),
                "actions": self._post(a_n), "actions_normalized": a_n.float().cpu().numpy()}

    def profile(self, observation, repeats=5):
        torch = self.torch
        parts = ([("backbone", self.policy.model.backbone), ("encoder", self.policy.model.encoder),
                  ("decoder", self.policy.model.decoder)] if self.kind == "act"
                 else [("image_encoder", self.policy.diffusion.rgb_encoder), ("unet", self.policy.diffusion.unet)])
        acc: dict[str, float] = {}
        start: dict[str, float] = {}
        hooks = []
        for name, mod in parts:
            hooks.append(mod.register_forward_pre_hook(lambda m, a, n=name: start.__setitem__(n, time.perf_counter())))
            hooks.append(mod.register_forward_hook(
                lambda m, a, o, n=name: acc.__setitem__(n, acc.get(n, 0.0) + time.perf_counter() - start[n])))
        rows: dict[str, list[float]] = {}
        try:
            self.infer_batch([observation], seed=0)  # warm-up
            for _ in range(int(repeats)):
                acc.clear()
                with torch.inference_mode(), (self._seeded(0) if self.kind == "diffusion" else contextlib.nullcontext()):
                    t0 = time.perf_counter()
                    raw, _ = self._raw_batch([observation])
                    t1 = time.perf_counter()
                    batch = self._prepare(raw)
                    t2 = time.perf_counter()
                    a_n = (self._act_chunk(batch) if self.kind == "act"
                           else self.policy.diffusion.generate_actions(
                               self._dp_stack(batch, [0] * int(self.cfg.n_obs_steps))))
                    t3 = time.perf_counter()
                    self._post(a_n)
                    t4 = time.perf_counter()
                model_ms = (t3 - t2) * 1e3
                stage = {"inputs": (t1 - t0) * 1e3, "preprocessor": (t2 - t1) * 1e3}
                for name, _ in parts:
                    stage[name] = acc.get(name, 0.0) * 1e3
                stage["model (rest)"] = max(0.0, model_ms - sum(acc.values()) * 1e3)
                stage["postprocessor"] = (t4 - t3) * 1e3
                for k, v in stage.items():
                    rows.setdefault(k, []).append(v)
        finally:
            for h in hooks:
                h.remove()
        return [{"name": k, "ms": float(np.median(v))} for k, v in rows.items()]

    def reset(self) -> None:
        self.policy.reset()  # the server keeps nothing per episode (a request brings its history); LeRobot's queues too


# ----------------------------------------------------------------------------------------------
# loading and the command line


def load(checkpoint: str, device: str = "cpu", name: str | None = None,
         depth_image: Mapping[str, Any] | None = None) -> LeRobotAdapter:
    """The adapter for the LeRobot ``pretrained_model`` folder at ``checkpoint`` (the server's factory)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local folder: never reach the hub
    folder = find_pretrained_model(checkpoint)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    for f in ("policy_preprocessor.json", "policy_postprocessor.json"):
        if not (folder / f).is_file():
            raise CheckpointRefused(f"{folder} has no {f}: LeRobot >= 0.4 saves the processors (and the "
                                    f"normalisation statistics) beside the model")
    # LeRobot prints while loading ("Loading weights from local directory"): stdout carries only the
    # server's ready line, so whatever LeRobot prints goes to stderr
    with contextlib.redirect_stdout(sys.stderr):
        cfg = PreTrainedConfig.from_pretrained(str(folder), local_files_only=True)
        cfg.device = device
        if hasattr(cfg, "pretrained_backbone_weights"):
            cfg.pretrained_backbone_weights = None  # the weights come from model.safetensors: never download
        policy = get_policy_class(cfg.type).from_pretrained(str(folder), config=cfg, local_files_only=True)
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(folder),
                                             preprocessor_overrides={"device_processor": {"device": device}})
    info = dataset_info(folder)
    depth_feature = next((k for k in cfg.image_features if k == IMAGE_PREFIX + "depth"), None)
    if depth_feature is None:
        depth_feature = next((k for k in cfg.image_features if _depth_image_settings(info, k)), None)
    q = dict(_depth_image_settings(info, depth_feature) or {}) if depth_feature else {}
    q.update(depth_image or {})
    q = {k: v for k, v in q.items() if k in DEFAULT_DEPTH_IMAGE}
    names = {}
    if cfg.robot_state_feature:
        names["state"] = _feature_names(info, "observation.state", int(cfg.robot_state_feature.shape[0]))
    names["action"] = _feature_names(info, "action", int(cfg.action_feature.shape[0]))
    run = next((p.name for p in folder.parents if p.name not in ("checkpoints", "last") and not p.name.isdigit()), "")
    return LeRobotAdapter(policy, pre, post, name=name or f"lerobot-{cfg.type}:{run}", depth_image=q,
                          depth_feature=depth_feature, feature_names=names)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m stereopatch_policy_server.lerobot",
                                description="Serve a LeRobot ACT / Diffusion Policy pretrained_model folder.")
    p.add_argument("--checkpoint", required=True, help="the pretrained_model/ folder (or a lerobot-train output)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--name", help="the policy's name in the server's hello")
    return p


def main(argv: list[str] | None = None) -> int:
    """``--checkpoint DIR [--device D] [--name N]`` plus the server's options (``--port``, ``--host``,
    ``--token-file``, ``--no-token``, ``--threads``, ...): checks the folder, then runs the package's
    command line with this module's ``load`` as the factory."""
    args, rest = _parser().parse_known_args(argv)
    try:
        find_pretrained_model(args.checkpoint)
    except CheckpointRefused as e:
        print(f"stereopatch-policy-server: error: {e}", file=sys.stderr)
        return 2
    from .cli import main as serve_main

    kwargs = {"checkpoint": str(Path(args.checkpoint).expanduser().resolve()), "device": args.device}
    if args.name:
        kwargs["name"] = args.name
    return serve_main(["stereopatch_policy_server.lerobot:load", "--kwargs", json.dumps(kwargs), *rest])


if __name__ == "__main__":
    sys.exit(main())
