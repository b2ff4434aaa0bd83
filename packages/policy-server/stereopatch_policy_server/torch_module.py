"""An example adapter: a plain ``torch.nn.Module`` served over the protocol (the template for other
frameworks; docs/policies.md, "Writing an adapter"). torch is imported when an adapter is built.

The module is called as ``module(images, depth, state) -> normalised actions (B, chunk, A)`` with
``images`` {camera: float (B, 3, H, W) in [0, 1]}, ``depth`` {camera: float (B, 1, H, W) metres}
(only cameras with depth) and ``state`` float (B, S). Robot units are ``a * action_std +
action_mean`` when those are given. Attention is captured from the ``nn.MultiheadAttention``
submodules named in ``attention`` (per head, through forward hooks that are attached only during a
``capture`` call); their keys must be the memory the ``token_layout`` describes.

``example()`` builds a small seeded policy of that form (two cameras, depth, a cross-attention
decoder over [latent, state, camera cells]): ``stereopatch-policy-server
stereopatch_policy_server.torch_module:example``.
"""

from __future__ import annotations

import time
from typing import Any, Mapping, Sequence

import numpy as np

from . import protocol as P
from .adapter import AdapterError, PolicyAdapter

_MHA_ARGS = ("key_padding_mask", "need_weights", "attn_mask", "average_attn_weights", "is_causal")


class TorchModuleAdapter(PolicyAdapter):
    def __init__(self, module: Any, spec: Mapping[str, Any], *, name: str = "torch-module",
                 action_mean: Sequence[float] | None = None, action_std: Sequence[float] | None = None,
                 token_layout: Mapping[str, Any] | None = None,
                 attention: Mapping[str, tuple[Any, str]] | None = None, device: str = "cpu"):
        import torch

        self.torch, self.name, self.device = torch, name, torch.device(device)
        self.module = module.to(self.device).eval()
        self._spec = P.check_spec(dict(spec))
        A = self._spec["action_dim"]
        self.mean = None if action_mean is None else torch.as_tensor(action_mean, dtype=torch.float32).reshape(A)
        self.std = None if action_std is None else torch.as_tensor(action_std, dtype=torch.float32).reshape(A)
        self._layout = None if token_layout is None else P.check_token_layout(dict(token_layout))
        self.attention = dict(attention or {})
        caps = {"batched", "saliency", "profile", "reset"}
        if self.mean is not None or self.std is not None:
            caps.add("normalized_actions")
        if self.attention and self._layout is not None:
            caps.add("attention")
        if any(c.get("has_depth") for c in self._spec["cameras"]):
            caps.add("depth_input")
        self.capabilities = frozenset(caps)

    def spec(self) -> dict[str, Any]:
        return self._spec

    def token_layout(self) -> dict[str, Any] | None:
        return self._layout

    # -- the pieces every call shares -------------------------------------------------------------
    def _tensors(self, observations: Sequence[Mapping[str, Any]], grad: bool = False):
        torch = self.torch
        images = {c["name"]: torch.from_numpy(np.stack([o["images"][c["name"]] for o in observations]))
                  .to(self.device).permute(0, 3, 1, 2).float().div_(255.0) for c in self._spec["cameras"]}
        depth = {}
        for c in self._spec["cameras"]:
            if c.get("has_depth"):
                maps = [o["depth"].get(c["name"]) for o in observations]
                if any(m is None for m in maps):
                    raise AdapterError(f"camera {c['name']!r} needs a depth map in every observation")
                depth[c["name"]] = torch.from_numpy(np.stack(maps)).to(self.device)[:, None]
        state = torch.from_numpy(np.stack([o["state"] for o in observations])).to(self.device)
        if grad:
            for t in [*images.values(), *depth.values(), state]:
                t.requires_grad_(True)
        return images, depth, state

    def _robot(self, a_n: Any) -> Any:
        a = a_n
        if self.std is not None:
            a = a * self.std.to(a.device)
        if self.mean is not None:
            a = a + self.mean.to(a.device)
        return a

    def _out(self, a_n: Any) -> tuple[np.ndarray, np.ndarray | None]:
        a = self._robot(a_n).detach().cpu().numpy()
        has_norm = self.mean is not None or self.std is not None
        return a, (a_n.detach().cpu().numpy() if has_norm else None)

    # -- the protocol's calls ---------------------------------------------------------------------
    def infer_batch(self, observations, seed=None):
        with self.torch.inference_mode():
            return self._out(self.module(*self._tensors(observations)))

    def capture(self, observation, seed=None):
        if not self.attention or self._layout is None:
            raise NotImplementedError
        captured: dict[str, Any] = {}
        handles = []

        def pre(mod, args, kwargs):  # force per-head weights out of nn.MultiheadAttention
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
            for name, (mod, _kind) in self.attention.items():
                handles.append(mod.register_forward_pre_hook(pre, with_kwargs=True))
                handles.append(mod.register_forward_hook(post(name), with_kwargs=True))
            with self.torch.inference_mode():
                a_n = self.module(*self._tensors([observation]))
        finally:
            for h in handles:
                h.remove()
        missing = [n for n in self.attention if n not in captured]
        if missing:
            raise AdapterError(f"attention modules {missing} were not called by the forward pass")
        layers = [{"name": n, "kind": kind, "weights": captured[n][0].float().cpu().numpy()}
                  for n, (_m, kind) in self.attention.items()]
        a, an = self._out(a_n)
        return {"token_layout": self._layout, "layers": layers, "actions": a, "actions_normalized": an}

    def saliency(self, observation, seed=None, units="normalized"):
        images, depth, state = self._tensors([observation], grad=True)
        with self.torch.enable_grad():
            a_n = self.module(images, depth, state)
            target = a_n if units == "normalized" else self._robot(a_n)
            obj = 0.5 * (target ** 2).sum()
            leaves = [*images.values(), *depth.values(), state]
            grads = self.torch.autograd.grad(obj, leaves, allow_unused=True)
        g = [self.torch.zeros_like(t) if gr is None else gr for t, gr in zip(leaves, grads)]
        n_im = len(images)
        out_im = {k: g[i][0].permute(1, 2, 0).cpu().numpy() for i, k in enumerate(images)}
        out_d = {k: g[n_im + i][0, 0].cpu().numpy() for i, k in enumerate(depth)}
        a, an = self._out(a_n)
        return {"images": out_im, "depth": out_d, "state": g[-1][0].cpu().numpy(), "objective": float(obj.detach()),
                "actions": a, "actions_normalized": an}

    def profile(self, observation, repeats=5):
        times: dict[str, list[float]] = {"preprocess": [], "forward": [], "postprocess": []}
        for _ in range(repeats):
            t0 = time.perf_counter()
            x = self._tensors([observation])
            t1 = time.perf_counter()
            with self.torch.inference_mode():
                a_n = self.module(*x)
            t2 = time.perf_counter()
            self._out(a_n)
            t3 = time.perf_counter()
            for k, (s, e) in zip(times, ((t0, t1), (t1, t2), (t2, t3))):
                times[k].append((e - s) * 1e3)
        return [{"name": k, "ms": float(np.median(v))} for k, v in times.items()]


# ----------------------------------------------------------------------------------------------
# a small example policy of the module convention above


def _example_module(cameras: Sequence[Mapping[str, Any]], state_dim: int, action_dim: int, chunk: int,
                    width: int, heads: int, patch: int, layers: int):
    import torch
    from torch import nn

    class ExamplePolicy(nn.Module):
        """[latent, state, every camera's patch cells] -> ``layers`` cross-attention blocks from
        ``chunk`` action queries -> normalised actions."""

        def __init__(self):
            super().__init__()
            self.cams = [c["name"] for c in cameras]
            self.embed = nn.ModuleDict({c["name"]: nn.Conv2d(4 if c["has_depth"] else 3, width, patch, patch)
                                        for c in cameras})
            self.state = nn.Linear(max(state_dim, 1), width)
            self.latent = nn.Parameter(torch.randn(1, 1, width) * 0.1)
            self.queries = nn.Parameter(torch.randn(1, chunk, width) * 0.1)
            self.cross = nn.ModuleList(nn.MultiheadAttention(width, heads, batch_first=True) for _ in range(layers))
            self.norms = nn.ModuleList(nn.LayerNorm(width) for _ in range(layers))
            self.head = nn.Linear(width, action_dim)

        def forward(self, images, depth, state):
            B = state.shape[0]
            mem = [self.latent.expand(B, -1, -1), self.state(state if state_dim else state.new_zeros(B, 1))[:, None]]
            for name in self.cams:
                x = images[name] if name not in depth else torch.cat([images[name], depth[name]], 1)
                mem.append(self.embed[name](x).flatten(2).transpose(1, 2))
            mem = torch.cat(mem, 1)
            q = self.queries.expand(B, -1, -1)
            for attn, norm in zip(self.cross, self.norms):
                q = norm(q + attn(q, mem, mem, need_weights=False)[0])
            return self.head(q)

    return ExamplePolicy()


def example(image_hw: Sequence[int] = (48, 64), cameras: Sequence[str] = ("front", "wrist"), depth: bool = True,
            state_dim: int = 7, action_dim: int = 7, chunk: int = 8, width: int = 32, heads: int = 4, patch: int = 8,
            layers: int = 2, seed: int = 0, device: str = "cpu") -> TorchModuleAdapter:
    """A seeded example policy (the first camera takes depth when ``depth``) as a TorchModuleAdapter."""
    import torch

    H, W = int(image_hw[0]), int(image_hw[1])
    if H % patch or W % patch:
        raise ValueError(f"image_hw {H}x{W} must be a multiple of patch {patch}")
    cams = [P.camera_spec(n, (H, W, 3), has_depth=depth and i == 0) for i, n in enumerate(cameras)]
    grid = (H // patch, W // patch)
    spec = P.make_spec(cams, state_dim, action_dim, chunk, grid=grid, state_units="robot units",
                       action_units="robot units",
                       normalization={"action": {"mean": [0.0] * action_dim, "std": [0.5] * action_dim}})
    slots = [P.token_slot("latent"), P.token_slot("state")]
    for c in cameras:
        slots += P.camera_cells(c, grid)
    layout = P.token_layout(slots, {(c, None): grid for c in cameras})
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        module = _example_module(cams, state_dim, action_dim, chunk, width, heads, patch, layers)
    return TorchModuleAdapter(module, spec, name="torch-example", action_mean=[0.0] * action_dim,
                              action_std=[0.5] * action_dim, token_layout=layout,
                              attention={f"decoder.{i}.cross": (m, "cross") for i, m in enumerate(module.cross)},
                              device=device)
