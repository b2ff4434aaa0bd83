"""DINOv3 RGB foundation encoder: transformers ``DINOv3ViTModel`` from a local directory.

The model directory is what ``save_pretrained`` writes (``config.json`` + ``model.safetensors``, or a
sharded ``model.safetensors.index.json``); it is opened with ``local_files_only=True`` and
``use_safetensors=True``, so nothing is downloaded and nothing is unpickled. The paper's encoder is
DINOv3 ViT-S/16 (``facebook/dinov3-vits16-pretrain-lvd1689m``: hidden 384, 12 layers, 6 heads,
4 register tokens).

Token layout of ``DINOv3ViTModel.last_hidden_state`` (after its final LayerNorm): CLS, then
``config.num_register_tokens`` registers, then the patch tokens row-major; the encoder drops the
``1 + num_register_tokens`` prefix. Its RoPE normalises each axis to [-1, 1] separately, so any
grid (e.g. 20x40) works without interpolation; in train mode RoPE randomly shifts/jitters/rescales
the coordinates, so the model is kept in eval mode.

Preprocessing matches ``DINOv3ViTImageProcessor``'s order (rescale to [0, 1], bilinear antialiased
resize, ImageNet mean/std), resizing to ``grid * 16`` pixels (640x320 for a 20x40 grid) without
torchvision.
"""

from __future__ import annotations

import os

import torch

from stereopatch.core.config import EncoderConfig
from .base import GRAPH_PRECISIONS, FrozenEncoder, rgb_constants, rgb_normalized
from .ov import graph_tokens

DINOV3_MODEL_ID = "facebook/dinov3-vits16-pretrain-lvd1689m"
_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json")


def missing_model_message(path: str | None, missing: list[str]) -> str:
    """What to fetch and where to put it, for a DINOv3 model directory that is absent or incomplete."""
    need = "config.json and model.safetensors"
    if path:
        head = (f"DINOv3 model directory {path!r} does not exist." if not os.path.isdir(path) else
                f"DINOv3 model directory {path!r} is missing {', '.join(missing)}.")
        where = f"into {path!r}"
    else:
        head = "No path given for the DINOv3 model (EncoderConfig.path is empty)."
        where = "into a folder and set the RGB encoder's `path` to that folder"
    return (f"{head} It needs {need} (as written by transformers' save_pretrained). Download DINOv3 "
            f"ViT-S/16 yourself (Hugging Face model id {DINOV3_MODEL_ID}; the weights are gated: accept "
            f"Meta's DINOv3 licence on its model page first), e.g. `hf download "
            f"{DINOV3_MODEL_ID} config.json model.safetensors --local-dir <folder>`, and put both files "
            f"{where}. Nothing is downloaded automatically.")


def check_model_dir(path: str | None) -> str:
    """Return ``path`` if it holds a loadable DINOv3 model directory, else raise ``FileNotFoundError``."""
    if not path or not os.path.isdir(path):
        raise FileNotFoundError(missing_model_message(path, ["config.json", "model.safetensors"]))
    missing = []
    if not os.path.isfile(os.path.join(path, "config.json")):
        missing.append("config.json")
    if not any(os.path.isfile(os.path.join(path, f)) for f in _WEIGHT_FILES):
        missing.append("model.safetensors")
    if missing:
        raise FileNotFoundError(missing_model_message(path, missing))
    return path


def load_dinov3(path: str | None):
    """``DINOv3ViTModel`` (float32, eval) from the local directory ``path``; never downloads."""
    path = check_model_dir(path)
    try:
        from transformers import DINOv3ViTConfig, DINOv3ViTModel
    except ImportError as e:
        raise ImportError("the dinov3 encoder needs transformers>=4.56 "
                          "(pip install 'stereopatch-workbench[dinov3]')") from e
    config = DINOv3ViTConfig.from_pretrained(path, local_files_only=True)
    if getattr(config, "model_type", None) != "dinov3_vit":
        raise ValueError(f"{path!r}/config.json describes a {config.model_type!r} model, expected "
                         f"'dinov3_vit' (DINOv3 ViT, e.g. {DINOV3_MODEL_ID})")
    model = DINOv3ViTModel.from_pretrained(path, config=config, local_files_only=True, use_safetensors=True,
                                           dtype=torch.float32)
    return model.eval()


def _patch_size(config) -> int:
    p = config.patch_size
    if isinstance(p, (list, tuple)):
        if len(p) != 2 or p[0] != p[1]:
            raise ValueError(f"DINOv3 patch size {p} is not square; the patch grid needs square patches")
        p = p[0]
    return int(p)


class DINOv3Encoder(FrozenEncoder):
    """Frozen DINOv3 ViT from the local directory ``cfg.path``.

    Input: RGB ``(B, H, W, 3)`` uint8, resized to ``grid * patch`` pixels (patch 16: 640x320 for a 20x40
    grid). Output: ``(B, H_p * W_p, hidden)`` patch tokens after the final LayerNorm, CLS and
    register tokens dropped.
    """

    modality = "rgb"
    in_channels = 3
    autocast_ok = True
    int8_ok = True  # precision 'int8': its nn.Linear layers dynamically quantised (FrozenEncoder.net)

    def __init__(self, cfg: EncoderConfig, grid: tuple[int, int]):
        super().__init__(grid)
        self.cfg = cfg
        self.model = load_dinov3(cfg.path)
        mc = self.model.config
        self.patch = _patch_size(mc)
        self.out_dim = int(mc.hidden_size)
        self.n_prefix = 1 + int(getattr(mc, "num_register_tokens", 0) or 0)
        if int(mc.num_channels) != 3:
            raise ValueError(f"DINOv3 model at {cfg.path!r} takes {mc.num_channels} channels, expected RGB (3)")
        self.freeze()

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        return rgb_normalized(x, self.input_size())

    def _preprocess_constants(self) -> dict:
        return rgb_constants()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        if self.model.training:  # RoPE jitters coordinates in train mode: never run it that way
            self.model.eval()
        if self.precision in GRAPH_PRECISIONS:  # the exported graph (encoders.ort)
            h = graph_tokens(self, x)
        else:
            h = self.net()(pixel_values=x).last_hidden_state  # (B, n_prefix + N_p, hidden)
        if h.shape[1] != self.n_prefix + self.n_tokens:
            raise RuntimeError(f"DINOv3 returned {h.shape[1]} tokens, expected {self.n_prefix} prefix + "
                               f"{self.n_tokens} patch tokens")
        return h[:, self.n_prefix:]  # (B, N_p, hidden)
