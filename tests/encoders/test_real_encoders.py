"""The real foundation-encoder loaders (DINOv3 via transformers, DeFM re-implemented) on tiny random
models built here; no weights are downloaded.

The DeFM equivalence tests compare against the official DeFM code when it is available: set
``STEREOPATCH_DEFM_SRC`` to the official package (a ``defm-*.whl`` from ``pip download defm --no-deps``,
or a folder holding its ``defm/`` package), or have ``defm`` installed. Only its model-definition
modules (torch only) and the numpy function ``convert_to_3channel_metric`` are loaded; its package
``__init__`` (which needs torchvision) is never executed.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib
import importlib.util
import math
import os
import sys
import types
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from stereopatch.core import config as spc
from stereopatch.core.config import EncoderConfig
from stereopatch.encoders import build_encoder
from stereopatch.encoders.defm import (
    DEFM_SPECS,
    DeFMEncoder,
    DeFMSpec,
    DeFMViT,
    defm_depth_channels,
    defm_preprocess,
    official_layout,
    to_internal,
)
from stereopatch.core.types import ShapeError

from stereopatch.encoders.dinov3 import DINOV3_MODEL_ID, DINOv3Encoder

try:
    import transformers
except ImportError:  # the DeFM tests need only torch
    transformers = None
needs_transformers = pytest.mark.skipif(transformers is None, reason="transformers is not installed (.[dinov3])")

# a tiny DeFM: same structure as the real ones (SwiGLU, LayerScale, CLS only, chunked key layout)
TINY = DeFMSpec("defm_vit_tiny14", embed_dim=32, depth=4, num_heads=2, pos_grid=4, block_chunks=2)


# ----------------------------------------------------------------------------------------------
# fixtures


def _tiny_dinov3(n_reg: int = 4, seed: int = 0):
    torch.manual_seed(seed)
    cfg = transformers.DINOv3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                       num_attention_heads=2, num_register_tokens=n_reg, patch_size=16)
    return transformers.DINOv3ViTModel(cfg).eval()


@pytest.fixture(scope="module")
def dinov3_dir(tmp_path_factory) -> tuple[Path, nn.Module]:
    d = tmp_path_factory.mktemp("dinov3_tiny")
    model = _tiny_dinov3()
    model.save_pretrained(d)
    return d, model


def _random_defm_state(spec: DeFMSpec, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random weights in the official layout; scaled so LayerScale/attention are far from identity."""
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) * 0.3 for k, s in official_layout(spec).items()}


@pytest.fixture(scope="module")
def defm_file(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    state = _random_defm_state(TINY)
    p = tmp_path_factory.mktemp("defm_tiny") / TINY.file_name
    torch.save(state, p)
    return p, state


def _defm(path, grid=(10, 20), spec=TINY) -> DeFMEncoder:
    return DeFMEncoder(EncoderConfig(kind="defm", path=str(path)), grid, spec=spec)


# ----------------------------------------------------------------------------------------------
# DINOv3


@needs_transformers
@pytest.mark.parametrize("grid", [(10, 20), (20, 40)])
def test_dinov3_tokens_are_the_patch_part_of_the_model_output(dinov3_dir, grid):
    d, model = dinov3_dir
    enc = build_encoder(EncoderConfig(kind="dinov3", path=str(d)), grid)
    assert isinstance(enc, DINOv3Encoder)
    assert enc.patch == 16 and enc.out_dim == 32 and enc.n_prefix == 1 + 4
    assert enc.input_size() == (grid[0] * 16, grid[1] * 16)
    rgb = torch.randint(0, 256, (2, 120, 250, 3), dtype=torch.uint8)  # any size: resized to the lattice
    out = enc(rgb)
    assert out.shape == (2, grid[0] * grid[1], 32)
    x = enc.preprocess(rgb)
    assert x.shape == (2, 3, grid[0] * 16, grid[1] * 16)
    with torch.no_grad():
        full = model(pixel_values=x).last_hidden_state  # (B, 1 + 4 + N_p, C)
    assert full.shape[1] == 5 + grid[0] * grid[1]
    torch.testing.assert_close(out, full[:, 5:], atol=1e-6, rtol=1e-6)
    # the preprocessing is DINOv3's: [0, 1] then ImageNet mean/std
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    raw = torch.randint(0, 256, (1, grid[0] * 16, grid[1] * 16, 3), dtype=torch.uint8)
    torch.testing.assert_close(enc.preprocess(raw), (raw.permute(0, 3, 1, 2).float() / 255 - mean) / std)


@needs_transformers
def test_dinov3_prefix_count_follows_the_config(tmp_path):
    model = _tiny_dinov3(n_reg=0, seed=1)
    model.save_pretrained(tmp_path)
    enc = build_encoder(EncoderConfig(kind="dinov3", path=str(tmp_path)), (4, 6))
    assert enc.n_prefix == 1
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        full = model(pixel_values=x).last_hidden_state
    torch.testing.assert_close(enc.encode(x), full[:, 1:], atol=1e-6, rtol=1e-6)


@needs_transformers
def test_dinov3_is_frozen_and_stays_in_eval(dinov3_dir):
    d, _ = dinov3_dir
    enc = build_encoder(EncoderConfig(kind="dinov3", path=str(d)), (10, 20))
    assert not any(p.requires_grad for p in enc.parameters())
    assert not enc.training and not enc.model.training
    rgb = torch.randint(0, 256, (1, 160, 320, 3), dtype=torch.uint8)
    before = enc(rgb)
    parent = nn.ModuleDict({"enc": enc, "head": nn.Linear(2, 2)})
    parent.train()
    enc.train()
    assert not enc.training and not any(m.training for m in enc.modules())
    assert parent["head"].training
    # the tiny config keeps transformers' default pos_embed_rescale=2.0: train-mode RoPE would differ
    torch.testing.assert_close(enc(rgb), before, atol=0, rtol=0)


@needs_transformers
def test_dinov3_missing_directory_or_files_say_what_to_fetch(tmp_path, dinov3_dir):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError) as ei:
        build_encoder(EncoderConfig(kind="dinov3", path=str(missing)), (10, 20))
    msg = str(ei.value)
    for word in ("config.json", "model.safetensors", DINOV3_MODEL_ID, str(missing)):
        assert word in msg
    with pytest.raises(FileNotFoundError, match=DINOV3_MODEL_ID):
        build_encoder(EncoderConfig(kind="dinov3", path=None), (10, 20))
    # a directory with only the config: names the missing weights file
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "config.json").write_text((dinov3_dir[0] / "config.json").read_text())
    with pytest.raises(FileNotFoundError) as ei:
        build_encoder(EncoderConfig(kind="dinov3", path=str(partial)), (10, 20))
    assert "missing model.safetensors" in str(ei.value) and str(partial) in str(ei.value)


@needs_transformers
def test_loading_never_touches_the_network(dinov3_dir, defm_file, monkeypatch):
    import socket

    def refuse(*a, **k):
        raise AssertionError("an encoder loader tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    build_encoder(EncoderConfig(kind="dinov3", path=str(dinov3_dir[0])), (4, 4))
    _defm(defm_file[0], grid=(4, 4))


@needs_transformers
def test_dinov3_wrong_input_size_names_the_expected_shape(dinov3_dir):
    enc = build_encoder(EncoderConfig(kind="dinov3", path=str(dinov3_dir[0])), (10, 20))
    with pytest.raises(ShapeError, match=r"\(B, 3, 160, 320\)"):
        enc.encode(torch.randn(1, 3, 160, 336))


# ----------------------------------------------------------------------------------------------
# DeFM: architecture and strict loading


@pytest.mark.parametrize("variant,dim,depth,heads,ffn", [("vits14", 384, 12, 6, 1024), ("vitl14", 1024, 24, 16, 2736)])
def test_defm_real_variants_have_the_official_shapes(variant, dim, depth, heads, ffn):
    spec = DEFM_SPECS[variant]
    assert (spec.embed_dim, spec.depth, spec.num_heads, spec.ffn_hidden) == (dim, depth, heads, ffn)
    assert spec.patch == 14 and spec.layerscale == 1e-5 and spec.interpolate_offset == 0.1
    lay = official_layout(spec)
    assert lay["pos_embed"] == (1, 16 * 16 + 1, dim) and lay["cls_token"] == (1, 1, dim)
    assert not any("register" in k for k in lay)
    chunk = depth // 4
    assert f"blocks.3.{depth - 1}.mlp.w12.weight" in lay and lay[f"blocks.1.{chunk}.mlp.w3.weight"] == (dim, ffn)
    with torch.device("meta"):  # no memory: shapes only
        ours = DeFMViT(spec)
    want = to_internal({k: torch.empty(s, device="meta") for k, s in lay.items()}, spec)
    assert {k: tuple(v.shape) for k, v in ours.state_dict().items()} == {k: tuple(v.shape) for k, v in want.items()}


def test_defm_loads_strictly_and_matches_its_own_vit(defm_file):
    path, state = defm_file
    enc = _defm(path, grid=(10, 20))
    assert enc.patch == 14 and enc.out_dim == 32 and enc.n_prefix == 1
    assert enc.input_size() == (140, 280)
    assert not any(p.requires_grad for p in enc.parameters()) and not enc.training
    enc.train()
    assert not enc.training
    depth = torch.rand(2, 100, 200) * 3 + 0.3
    out = enc(depth)
    assert out.shape == (2, 200, 32)
    ref = DeFMViT(TINY).eval()
    ref.load_state_dict(to_internal(state, TINY))
    with torch.no_grad():
        full = ref(enc.preprocess(depth))
    torch.testing.assert_close(out, full[:, 1:], atol=0, rtol=0)


def test_defm_unwraps_model_key_and_tolerates_missing_mask_token(tmp_path, defm_file):
    _, state = defm_file
    no_mask = {k: v for k, v in state.items() if k != "mask_token"}
    p = tmp_path / "wrapped.pth"
    torch.save({"model": no_mask}, p)
    x = torch.rand(1, 56, 56) + 0.5
    torch.testing.assert_close(_defm(p, grid=(4, 4))(x), _defm(defm_file[0], grid=(4, 4))(x), atol=0, rtol=0)


def _expect_mismatch(tmp_path, state, *fragments):
    p = tmp_path / "bad.pth"
    torch.save(state, p)
    with pytest.raises(ValueError) as ei:
        _defm(p)
    for f in fragments:
        assert f in str(ei.value), str(ei.value)
    return str(ei.value)


def test_defm_strict_missing_key(tmp_path, defm_file):
    state = dict(defm_file[1])
    del state["blocks.1.3.ls2.gamma"]
    _expect_mismatch(tmp_path, state, "missing keys (1)", "blocks.1.3.ls2.gamma")


def test_defm_strict_unexpected_key(tmp_path, defm_file):
    state = dict(defm_file[1])
    state["blocks.0.0.attn.q_norm.weight"] = torch.ones(16)
    state["head.weight"] = torch.ones(2, 32)
    _expect_mismatch(tmp_path, state, "unexpected keys (2)", "blocks.0.0.attn.q_norm.weight", "head.weight")


def test_defm_strict_shape_mismatch(tmp_path, defm_file):
    state = dict(defm_file[1])
    state["pos_embed"] = torch.zeros(1, 37 * 37 + 1, 32)  # a 518-pixel DINOv2 table
    _expect_mismatch(tmp_path, state, "shape mismatches (1)", "pos_embed: file (1, 1370, 32), expected (1, 17, 32)")


def test_defm_strict_lists_everything_at_once_and_rejects_the_flat_layout(tmp_path, defm_file):
    # DINOv2-hub style keys (no chunk index) are not the DeFM layout: every block key is listed
    flat = {}
    for k, v in defm_file[1].items():
        parts = k.split(".")
        flat[".".join(parts[:1] + parts[2:]) if parts[0] == "blocks" else k] = v
    msg = _expect_mismatch(tmp_path, flat, "missing keys (56)", "unexpected keys (56)", "blocks.2.norm1.weight",
                           "without the chunk index")
    assert "vits14 = defm_vit_s14.pth" in msg
    # a real ViT-S/14 file given for a ViT-L/14 config
    small, large = official_layout(DEFM_SPECS["vits14"]), official_layout(DEFM_SPECS["vitl14"])
    p = tmp_path / "s.pth"
    torch.save({k: torch.empty(s) for k, s in small.items()}, p)
    with pytest.raises(ValueError, match="shape mismatches") as ei:
        DeFMEncoder(EncoderConfig(kind="defm", variant="vitl14", path=str(p)), (20, 40))
    assert "defm_vit_l14" in str(ei.value)
    assert f"missing keys ({len(set(large) - set(small))})" in str(ei.value)
    assert "... and" in str(ei.value)  # long lists are cut, with the count


def test_defm_never_unpickles_objects(tmp_path, defm_file):
    p = tmp_path / "pickled.pth"
    torch.save({"model": defm_file[1], "extra": _NotATensor()}, p)
    with pytest.raises(ValueError, match="weights_only=True"):
        _defm(p)


class _NotATensor:
    pass


def test_defm_missing_file_says_what_to_fetch_and_where(tmp_path):
    where = tmp_path / "weights" / "defm_vit_s14.pth"
    with pytest.raises(FileNotFoundError) as ei:
        build_encoder(EncoderConfig(kind="defm", variant="vits14", path=str(where)), (20, 40))
    msg = str(ei.value)
    assert "defm_vit_s14.pth" in msg and str(where) in msg and "huggingface.co/leggedrobotics/defm" in msg
    with pytest.raises(FileNotFoundError, match="defm_vit_l14.pth"):
        build_encoder(EncoderConfig(kind="defm", variant="vitl14", path=None), (20, 40))
    with pytest.raises(FileNotFoundError, match="defm_vit_l14.pth"):  # a folder without the file in it
        build_encoder(EncoderConfig(kind="defm", variant="vitl14", path=str(tmp_path)), (20, 40))
    with pytest.raises(ValueError, match="known: vitl14, vits14"):
        build_encoder(EncoderConfig(kind="defm", variant="vitb14", path=str(where)), (20, 40))


def test_defm_path_may_be_the_folder_holding_the_released_file(defm_file):
    enc = _defm(defm_file[0].parent, grid=(2, 3))
    assert enc(torch.rand(1, 28, 42) + 1).shape == (1, 6, 32)


@pytest.mark.parametrize("grid", [(4, 4), (10, 20), (5, 3), (20, 40)])
def test_defm_position_table_resampling(defm_file, grid):
    """The learned 4x4 (real: 16x16) table is used as is on its own grid and resampled bicubically
    with the 0.1 offset elsewhere (DINOv2's scale_factor convention)."""
    enc = _defm(defm_file[0], grid=grid)
    vit = enc.model
    table = vit.position_table(*grid)
    assert table.shape == (1, 1 + grid[0] * grid[1], 32)
    if grid == (4, 4):
        assert table is vit.pos_embed
    else:
        G = TINY.pos_grid
        src = vit.pos_embed[:, 1:].reshape(1, G, G, 32).permute(0, 3, 1, 2)
        want = F.interpolate(src, scale_factor=((grid[0] + 0.1) / G, (grid[1] + 0.1) / G), mode="bicubic",
                             align_corners=False)
        torch.testing.assert_close(table[:, 1:], want.permute(0, 2, 3, 1).reshape(1, -1, 32))
        torch.testing.assert_close(table[:, :1], vit.pos_embed[:, :1])


def test_defm_invalid_depth_gives_finite_tokens(defm_file):
    enc = _defm(defm_file[0], grid=(4, 6))
    z = torch.rand(5, 40, 60) * 4 + 0.2
    z[0] = 0.0  # all invalid
    z[1] = float("nan")
    z[2, :20] = float("inf")
    z[2, 20:, :10] = float("-inf")
    z[3, ::2] = float("nan")
    z[3, 1::2, ::3] = 0.0
    z[4] = 1.5  # flat: C3 is zero, not 0/0
    x = enc.preprocess(z)
    assert x.dtype == torch.float32 and torch.isfinite(x).all()
    out = enc(z)
    assert out.shape == (5, 24, 32) and torch.isfinite(out).all()


def test_defm_wrong_input_size_names_the_expected_shape(defm_file):
    enc = _defm(defm_file[0], grid=(20, 40))
    with pytest.raises(ShapeError, match=r"expected preprocessed input \(B, 3, 280, 560\)"):
        enc.encode(torch.randn(1, 3, 320, 640))
    with pytest.raises(ShapeError, match=r"\(B, 3, 280, 560\)"):
        enc.encode(torch.randn(1, 1, 280, 560))
    with pytest.raises(ShapeError, match=r"\(B, H, W\)"):
        enc(torch.rand(1, 1, 280, 560))


# ----------------------------------------------------------------------------------------------
# DeFM preprocessing against the official formula


def _official_formula_numpy(depth_hw: np.ndarray) -> np.ndarray:
    """``convert_to_3channel_metric`` of leggedrobotics/defm, written out again in numpy for one image."""
    z = np.nan_to_num(depth_hw.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    z = np.clip(z, 0, 100.0)
    log_z = np.log1p(z)
    c1 = log_z / np.log1p(100.0)
    c2 = np.clip(log_z / np.log1p(9.0), 0, 1)
    lo, hi = np.log1p(z.min()), np.log1p(z.max())
    c3 = (log_z - lo) / (hi - lo) if hi > lo else np.zeros_like(log_z)
    return np.stack([c1, c2, c3], axis=-1)  # (H, W, 3)


def _official_pipeline(depth_hw: np.ndarray, size, channels_fn=_official_formula_numpy) -> np.ndarray:
    """preprocess_depth_image: channels, then torchvision ToTensor + Resize((h, w)) + Normalize. For
    float tensors torchvision's Resize is F.interpolate(bilinear, align_corners=False, antialias=True)
    and a no-op at the same size; Normalize is (x - mean) / std."""
    t = torch.from_numpy(np.ascontiguousarray(channels_fn(depth_hw).transpose(2, 0, 1)))[None]
    if tuple(t.shape[-2:]) != tuple(size):
        t = F.interpolate(t, size=size, mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor([0.248880, 0.495620, 0.492858], dtype=t.dtype).view(1, 3, 1, 1)
    std = torch.tensor([0.139357, 0.271314, 0.297177], dtype=t.dtype).view(1, 3, 1, 1)
    return ((t - mean) / std)[0].numpy()


def _depth_batch(rng: np.random.Generator) -> np.ndarray:
    z = rng.uniform(0.2, 12.0, size=(3, 63, 90)).astype(np.float32)
    z[0, :5] = 0.0
    z[0, 10:12, 30:40] = np.nan
    z[0, 20, :] = np.inf
    z[1, 3:9, 3:9] = 150.0  # beyond the 100 m clip
    z[1, 40:, 60:] = -1.0
    z[2] = np.float32(0.75)  # flat image
    return z


@pytest.mark.parametrize("size", [(63, 90), (28, 42), (140, 280)])
def test_defm_preprocess_matches_the_official_formula(rng, size):
    z = _depth_batch(rng)
    ours = defm_preprocess(torch.from_numpy(z), size)
    assert ours.dtype == torch.float32 and ours.shape == (3, 3, *size)
    for b in range(z.shape[0]):
        want = _official_pipeline(z[b], size)
        np.testing.assert_allclose(ours[b].numpy(), want, atol=2e-6, rtol=1e-6)
    # channels before resizing: float64 like the official output under numpy 2
    ch = defm_depth_channels(torch.from_numpy(z))
    assert ch.dtype == torch.float64
    np.testing.assert_allclose(ch[0].permute(1, 2, 0).numpy(), _official_formula_numpy(z[0]), atol=1e-7, rtol=1e-7)
    assert float(ch[2, 2].abs().max()) == 0.0  # flat image: C3 = 0
    np.testing.assert_allclose(ch[1, 0].max().item(), 1.0)  # 100 m clip: C1 tops out at 1


# ----------------------------------------------------------------------------------------------
# equivalence with the official DeFM code (skipped when it is not available)


def _find_official_defm(tmp_root: Path) -> Path | None:
    """Folder holding the official ``defm/`` package source, without importing it."""
    src = os.environ.get("STEREOPATCH_DEFM_SRC")
    if not src:  # where scripts/setup.sh (make test) puts the official wheel
        wheels = sorted((Path(sys.prefix) / "defm_src").glob("defm-*.whl"))
        src = str(wheels[-1]) if wheels else None
    if src:
        p = Path(src)
        if p.is_file() and p.suffix == ".whl":
            out = tmp_root / "defm_wheel"
            with zipfile.ZipFile(p) as zf:
                zf.extractall(out)
            p = out
        if (p / "defm" / "models" / "vision_transformer.py").is_file():
            return p
        return None
    spec = importlib.util.find_spec("defm")
    if spec is not None and spec.submodule_search_locations:
        p = Path(list(spec.submodule_search_locations)[0]).parent
        if (p / "defm" / "models" / "vision_transformer.py").is_file():
            return p
    return None


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """``(vision_transformer module, convert_to_3channel_metric)`` of the official DeFM code."""
    root = _find_official_defm(tmp_path_factory.mktemp("defm_official"))
    if root is None:
        pytest.skip("official DeFM code not available: `pip download defm --no-deps -d DIR` and set "
                    "STEREOPATCH_DEFM_SRC=DIR/defm-<version>-py3-none-any.whl (or install defm elsewhere) "
                    "to compare against it")
    saved = {k: v for k, v in sys.modules.items() if k == "defm" or k.startswith("defm.")}
    for k in saved:
        del sys.modules[k]
    # a bare package object: defm/__init__.py imports torchvision, its model modules need only torch
    pkg = types.ModuleType("defm")
    pkg.__path__ = [str(root / "defm")]
    sys.modules["defm"] = pkg
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "xFormers is not available"
            vits = importlib.import_module("defm.models.vision_transformer")
        # the numpy normalisation, taken from the official utils.py without running its torchvision import
        tree = ast.parse((root / "defm" / "utils" / "utils.py").read_text())
        fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "convert_to_3channel_metric")
        ns: dict = {"np": np}
        exec(compile(ast.Module(body=[fn], type_ignores=[]), "defm/utils/utils.py", "exec"), ns)
        yield vits, ns["convert_to_3channel_metric"]
    finally:
        for k in [k for k in sys.modules if k == "defm" or k.startswith("defm.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def _official_vit(vits, spec: DeFMSpec, **kw):
    """The official model as its model_factory builds it from the variant YAML."""
    G = spec.pos_grid
    return vits.DinoVisionTransformer(
        img_size=G * spec.patch, patch_size=spec.patch, in_chans=3, embed_dim=spec.embed_dim, depth=spec.depth,
        num_heads=spec.num_heads, mlp_ratio=4, init_values=spec.layerscale, ffn_layer="swiglufused",
        block_chunks=spec.block_chunks, qkv_bias=True, proj_bias=True, ffn_bias=True, num_register_tokens=0,
        interpolate_offset=spec.interpolate_offset, interpolate_antialias=False,
        block_fn=functools.partial(vits.Block, attn_class=vits.MemEffAttention), **kw)


@pytest.mark.parametrize("variant,arch", [("vits14", "vit_small"), ("vitl14", "vit_large")])
def test_official_layout_equals_the_official_model(official, variant, arch):
    vits, _ = official
    spec = DEFM_SPECS[variant]
    with torch.device("meta"):  # drop_path_uniform avoids a .item() on meta; it changes no parameter
        model = getattr(vits, arch)(img_size=224, patch_size=14, in_chans=3, init_values=1e-5,
                                    ffn_layer="swiglufused", block_chunks=4, qkv_bias=True, proj_bias=True,
                                    ffn_bias=True, num_register_tokens=0, interpolate_offset=0.1,
                                    interpolate_antialias=False, drop_path_uniform=True)
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == official_layout(spec)


@pytest.mark.parametrize("grid", [(4, 4), (10, 20), (5, 3), (20, 40)])
def test_defm_equals_the_official_vit_on_random_weights(official, tmp_path, grid):
    vits, _ = official
    torch.manual_seed(0)
    ref = _official_vit(vits, TINY).eval()
    with torch.no_grad():
        for p in ref.parameters():
            p.normal_(0.0, 0.3)
    path = tmp_path / TINY.file_name
    torch.save(ref.state_dict(), path)  # official keys -> our strict loader
    enc = _defm(path, grid=grid)
    depth = torch.rand(2, 90, 130) * 5 + 0.2
    x = enc.preprocess(depth)
    with torch.no_grad():
        want = ref.forward_features(x)["x_norm_patchtokens"]
        readme = ref.get_intermediate_layers(x, n=1)[0]  # the README's inference call
    got = enc(depth)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(got, readme, atol=2e-5, rtol=1e-5)


def test_defm_channels_equal_the_official_numpy_function(official, rng):
    _, convert = official
    z = _depth_batch(rng)
    ch = defm_depth_channels(torch.from_numpy(z))
    for b in range(z.shape[0]):
        want = convert(z[b])
        assert want.dtype == np.float64  # numpy 2 promotion, as in DeFM's own pipeline (encoders/defm.py)
        np.testing.assert_allclose(ch[b].permute(1, 2, 0).numpy(), want, atol=1e-7, rtol=1e-7)
        np.testing.assert_allclose(defm_preprocess(torch.from_numpy(z[b:b + 1]), (28, 42))[0].numpy(),
                                   _official_pipeline(z[b], (28, 42), convert), atol=2e-6, rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# the paper preset


@needs_transformers
def test_paper_preset_builds_both_encoders_on_one_lattice(dinov3_dir, defm_file, monkeypatch):
    """The paper preset (DINOv3 at 640x320, DeFM at 560x280, both 20x40) with local paths; a tiny DeFM
    stands in for ViT-S/14 (same patch, same layout rules) to keep this test fast."""
    monkeypatch.setitem(DEFM_SPECS, "vits14", dataclasses.replace(TINY, name="defm_vit_s14"))
    p = defm_file[0].parent / "defm_vit_s14.pth"
    torch.save(defm_file[1], p)
    perc = spc.get_preset("paper").perception
    perc = dataclasses.replace(perc, rgb=dataclasses.replace(perc.rgb, path=str(dinov3_dir[0])),
                               depth=dataclasses.replace(perc.depth, path=str(p)))
    assert perc.grid == (20, 40) and perc.image_size == (320, 640)
    rgb_enc = build_encoder(perc.rgb, perc.grid)
    depth_enc = build_encoder(perc.depth, perc.grid)
    assert rgb_enc.input_size() == (320, 640) and depth_enc.input_size() == (280, 560)
    H, W = perc.image_size
    r = rgb_enc(torch.randint(0, 256, (1, H, W, 3), dtype=torch.uint8))
    d = depth_enc(torch.rand(1, H, W) * 2 + 0.3)
    assert r.shape[:2] == d.shape[:2] == (1, 800)
    assert torch.isfinite(r).all() and torch.isfinite(d).all()


@needs_transformers
@pytest.mark.slow
def test_paper_preset_at_real_size(tmp_path):
    """Real-size random ViT-S/16 (4 registers) and DeFM ViT-S/14 at the paper's 20x40 lattice."""
    torch.manual_seed(0)
    dv3 = transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(num_register_tokens=4)).eval()
    dv3.save_pretrained(tmp_path / "dinov3")
    spec = DEFM_SPECS["vits14"]
    torch.save({k: torch.randn(s) * 0.02 for k, s in official_layout(spec).items()}, tmp_path / spec.file_name)
    perc = spc.paper_perception(dinov3_path=str(tmp_path / "dinov3"), defm_path=str(tmp_path / spec.file_name))
    rgb_enc = build_encoder(perc.rgb, perc.grid)
    depth_enc = build_encoder(perc.depth, perc.grid)
    assert (rgb_enc.out_dim, rgb_enc.n_prefix, depth_enc.out_dim) == (384, 5, 384)
    r = rgb_enc(torch.randint(0, 256, (1, 320, 640, 3), dtype=torch.uint8))
    d = depth_enc(torch.rand(1, 320, 640) * 2 + 0.3)
    assert r.shape == d.shape == (1, 800, 384)
    assert math.isfinite(float(r.sum())) and math.isfinite(float(d.sum()))
