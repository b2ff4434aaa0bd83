"""LeRobot Diffusion Policy's part of the LeRobot adapter (``lerobot.py``): the observation history
as LeRobot's queues hold it, the spatial-softmax feature grids and keypoints, and capture.

The history (``n_obs_steps`` steps, LeRobot's default 2). LeRobot 0.4.4's
``DiffusionPolicy.select_action`` appends every step's observation to its queues (``maxlen =
n_obs_steps``; right after ``reset`` the first observation fills the whole queue) and runs the
sampler only when its action queue is empty, on the stacked queue. A served policy keeps no state:
a request brings the observation and, optionally, the earlier observations of its rollout (oldest
first). :meth:`DiffusionParts._dp_frames` rebuilds what LeRobot's queue holds at that step: the
last ``n_obs_steps - 1`` earlier observations, then the current one, padded in front with the
oldest of them (with the current observation when there are none: an episode's first step, or a
diagnostic call given no history). A rollout client that sends, at each re-plan, the observations
of the steps since the episode began (the project's chunk executor keeps the last
``n_obs_steps - 1``) gets LeRobot's ``select_action`` chunks step for step.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from . import protocol as P
from .adapter import AdapterError


def keypoint_pixels(kp: np.ndarray, m: Mapping[str, Any], image_hw: Sequence[int]) -> np.ndarray:
    """Spatial-softmax keypoints ``(K, 2)`` in [-1, 1] (x, y over the feature grid's cell centres) ->
    (x, y) pixels of the camera image: cell -> crop pixels -> resized image (the crop's offset) ->
    the image (the resize's scale)."""
    fh, fw = m["grid"]
    (ch, cw), (oy, ox), (rh, rw) = m["crop"], m["offset"], m["resize"]
    H, W = image_hw
    x = (np.asarray(kp[:, 0], np.float64) + 1) / 2 * (fw - 1)
    y = (np.asarray(kp[:, 1], np.float64) + 1) / 2 * (fh - 1)
    px = ((x + 0.5) * cw / fw - 0.5 + ox + 0.5) * W / rw - 0.5
    py = ((y + 0.5) * ch / fh - 0.5 + oy + 0.5) * H / rh - 0.5
    return np.stack([px, py], -1).astype(np.float32)


class DiffusionParts:
    """Mixed into :class:`~stereopatch_policy_server.lerobot.LeRobotAdapter` (which provides
    ``torch``, ``policy``, ``cfg``, ``image_keys``, ``shapes``, ``_raw_batch``, ``_prepare``,
    ``_post``, ``_seeded``, ...)."""

    def _init_dp(self) -> None:
        """The spatial softmax's feature grid of every camera and how it maps to the camera's pixels
        (LeRobot's eval preprocessing: optional resize, then the centre crop)."""
        torch = self.torch
        enc = self.policy.diffusion.rgb_encoder
        self.encoders = {k: (enc[i] if isinstance(enc, torch.nn.ModuleList) else enc) for i, k in enumerate(self.image_keys)}
        self.kp_maps: dict[str, dict[str, Any]] = {}
        slots, grids = [], {}
        for k in self.image_keys:
            e, (_, H, W) = self.encoders[k], self.shapes[k]
            rh, rw = tuple(self.cfg.resize_shape) if getattr(self.cfg, "resize_shape", None) else (H, W)
            ch, cw = tuple(self.cfg.crop_shape) if e.do_crop else (rh, rw)
            fh, fw = int(e.pool._in_h), int(e.pool._in_w)
            cam, stream = (self.scene, "depth") if k == self.depth_key else (self.cam_of_key[k], None)
            self.kp_maps[k] = {"camera": cam, "stream": stream, "grid": [fh, fw], "resize": [rh, rw],
                               "crop": [ch, cw], "offset": [int(round((rh - ch) / 2.0)), int(round((rw - cw) / 2.0))],
                               "keypoints": int(e.pool._out_c)}
            slots += P.camera_cells(cam, (fh, fw), stream)
            grids[(cam, stream)] = (fh, fw)
        self.grids = {k: tuple(m["grid"]) for k, m in self.kp_maps.items()}
        self._layout = P.token_layout(slots, grids)

    # -- the observation history -------------------------------------------------------------------
    def _dp_frames(self, observation: Mapping[str, Any], history: Sequence[Mapping[str, Any]] | None
                   ) -> tuple[list[Mapping[str, Any]], list[int]]:
        """``(frames, index)``: the distinct observations (the current one last) and, per step of
        LeRobot's queue (``n_obs_steps`` long, oldest first), which frame it holds."""
        n = int(self.cfg.n_obs_steps)
        past = list(history or [])[-(n - 1):] if n > 1 else []
        frames = [*past, observation]
        return frames, [0] * (n - len(frames)) + list(range(len(frames)))

    def _dp_stack(self, batch: Mapping[str, Any], index: Sequence[int]) -> dict[str, Any]:
        """LeRobot's ``select_action`` stacking of its queues: rows ``index`` of the preprocessed
        frames as ``observation.state (1, n, S)`` and ``observation.images (1, n, cameras, C, H, W)``."""
        torch = self.torch
        idx = torch.as_tensor(list(index), dtype=torch.long, device=batch["observation.state"].device)
        imgs = torch.stack([batch[k] for k in self.image_keys], dim=-4)
        return {"observation.state": batch["observation.state"][idx][None], "observation.images": imgs[idx][None]}

    def _dp_chunk(self, observation: Mapping[str, Any], history: Sequence[Mapping[str, Any]] | None,
                  seed: int | None) -> tuple[Any, dict[str, Any]]:
        """``(normalised chunk (1, n_action_steps, A), the preprocessed frames)`` from ``seed``."""
        frames, index = self._dp_frames(observation, history)
        with self.torch.inference_mode(), self._seeded(seed):
            raw, _ = self._raw_batch(frames)
            batch = self._prepare(raw)
            a_n = self.policy.diffusion.generate_actions(self._dp_stack(batch, index))
        return a_n, batch

    # -- spatial softmax -----------------------------------------------------------------------------
    def spatial_softmax(self, batch: Mapping[str, Any], row: int = 0) -> dict[str, Any]:
        """Each camera's spatial-softmax maps ``(K, h * w)`` (rows sum to 1) and LeRobot's own keypoints
        ``(K, 2)`` (normalised [-1, 1] x, y of the feature grid) for observation ``row`` of the
        preprocessed ``batch``: the camera's image through its encoder (resize, centre crop, backbone),
        the softmax read at the pool's input."""
        torch = self.torch
        out: dict[str, Any] = {}
        for k in self.image_keys:
            e = self.encoders[k]
            got: list[Any] = []
            h = e.pool.register_forward_hook(lambda m, a, o: got.append((a[0].detach(), o.detach())))
            try:
                with torch.inference_mode():
                    e(batch[k][[row]])
            finally:
                h.remove()
            feats, kp = got[0]
            if e.pool.nets is not None:
                with torch.inference_mode():
                    feats = e.pool.nets(feats)
            maps = torch.softmax(feats.reshape(feats.shape[1], -1).float(), dim=-1)
            out[k] = {"maps": maps.cpu().numpy(), "keypoints": kp[0].float().cpu().numpy()}
        return out

    def _capture_dp(self, observation, seed, history=None):
        """The sampler's chunk from ``seed`` (with the ``history`` given) and the current observation's
        spatial-softmax maps, one layer per camera (1 head, its K keypoints as queries over the memory
        of every camera's feature grid; zero outside the camera's own cells)."""
        a_n, batch = self._dp_chunk(observation, history, seed)
        ss = self.spatial_softmax(batch, row=-1)
        L, start, layers = self._layout["length"], 0, []
        for k in self.image_keys:
            m = ss[k]["maps"]
            w = np.zeros((1, m.shape[0], L), np.float32)
            w[0, :, start:start + m.shape[1]] = m
            start += m.shape[1]
            layers.append({"name": f"spatial_softmax:{self.kp_maps[k]['camera']}"
                                   + (":depth" if k == self.depth_key else ""), "kind": "cross", "weights": w})
        return {"token_layout": self._layout, "layers": layers, "actions": self._post(a_n),
                "actions_normalized": a_n.float().cpu().numpy()}

    def keypoints(self, observation, seed=None) -> dict[str, np.ndarray]:
        """Diffusion Policy: each camera image's spatial-softmax keypoints ``(K, 2)`` as (x, y) pixels of
        that image (LeRobot's keypoints on the feature grid mapped back through the centre crop and the
        resize; the depth image's under ``CAMERA:depth``). The current observation's only: no history."""
        if self.kind != "diffusion":
            raise AdapterError("keypoints are Diffusion Policy's (spatial softmax); ACT has attention (capture)")
        with self.torch.inference_mode():
            raw, _ = self._raw_batch([observation])
            ss = self.spatial_softmax(self._prepare(raw))
        return {self.kp_maps[k]["camera"] + (":depth" if k == self.depth_key else ""): keypoint_pixels(
            ss[k]["keypoints"], self.kp_maps[k], self.shapes[k][1:]) for k in self.image_keys}
