"""``FeatureMemo``: frozen-encoder outputs kept in memory, keyed by the content of each input image.

The workbench shows the same frames again and again (frame changes, swaps, saliency timelines,
comparisons between policies); with real encoders one frame costs up to seconds on a CPU. A memo
attached to an encoder (``attach_memo``) makes ``FrozenEncoder.forward`` look up every image of a
batch by a digest of its raw bytes (plus the encoder's identity and precision) and run the network
only on the ones it has not seen, so each distinct image is encoded at most once while it stays in
the memo (a byte-bounded LRU). Results are the encoder's own outputs, bit for bit.

Keys name the encoder by :func:`stereopatch.data.cache.encoder_key` (weights + preprocessing), so
policies that share an encoder (the bundled compact policies do) share its memo entries, and
entries can be filled from the on-disk feature cache (``put``) without running the network.
``suspended()`` turns the memo off for a block (latency profiling must time the real encoders).
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
from collections import OrderedDict
from typing import Any, Iterator

import torch


def input_digest(raw: torch.Tensor) -> str:
    """Digest of one raw input (an image ``(H, W, 3)`` or a depth map ``(H, W)``): dtype, shape, bytes."""
    t = raw.detach()
    if t.device.type != "cpu":
        t = t.cpu()
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{t.dtype}{tuple(t.shape)}".encode())
    h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


class FeatureMemo:
    """A byte-bounded LRU of per-image encoder outputs (see the module docstring). Thread-safe."""

    def __init__(self, max_bytes: int = 256 << 20):
        self.max_bytes = int(max_bytes)
        self._data: OrderedDict[tuple[str, str, str], torch.Tensor] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._off = 0
        self.stats = {"hits": 0, "misses": 0, "stored_from_cache": 0}

    def _key(self, enc: Any, raw1: torch.Tensor) -> tuple[str, str, str]:
        from ..data.cache import encoder_key

        return encoder_key(enc), enc.precision_used(), input_digest(raw1)  # precision where the weights are

    def __len__(self) -> int:
        return len(self._data)

    @property
    def bytes(self) -> int:
        return self._bytes

    def get(self, enc: Any, raw1: torch.Tensor) -> torch.Tensor | None:
        """The stored tokens ``(N_p, C)`` of one raw input, or None."""
        k = self._key(enc, raw1)
        with self._lock:
            v = self._data.get(k)
            if v is not None:
                self._data.move_to_end(k)
            return v

    def put(self, enc: Any, raw1: torch.Tensor, tokens: torch.Tensor, *, from_cache: bool = False) -> None:
        """Store the tokens ``(N_p, C)`` of one raw input (e.g. read from the on-disk feature cache)."""
        k = self._key(enc, raw1)
        v = tokens.detach().to(torch.float32).contiguous()
        n = v.numel() * v.element_size()
        if v.untyped_storage().nbytes() != n:  # a view (one row of a batch): keep its own bytes only
            v = v.clone()
        with self._lock:
            old = self._data.pop(k, None)
            if old is not None:
                self._bytes -= old.numel() * old.element_size()
            self._data[k] = v
            self._bytes += n
            if from_cache:
                self.stats["stored_from_cache"] += 1
            while self._bytes > self.max_bytes and len(self._data) > 1:
                _, ev = self._data.popitem(last=False)
                self._bytes -= ev.numel() * ev.element_size()

    def encode(self, enc: Any, raw: torch.Tensor) -> torch.Tensor:
        """``enc(raw)`` for a batch ``(B, ...)``, running the network only on inputs not stored."""
        if self._off:
            return enc.encode_raw(raw)
        keys = [self._key(enc, raw[i]) for i in range(raw.shape[0])]
        out: list[torch.Tensor | None] = []
        with self._lock:
            for k in keys:
                v = self._data.get(k)
                if v is not None:
                    self._data.move_to_end(k)
                out.append(v)
        missing = [i for i, v in enumerate(out) if v is None]
        with self._lock:
            self.stats["hits"] += len(keys) - len(missing)
            self.stats["misses"] += len(missing)
        if missing:
            first: dict[tuple[str, str, str], int] = {}  # repeated inputs inside one batch: encode once
            todo = [first.setdefault(keys[i], i) for i in missing]
            uniq = sorted(set(todo))
            fresh = enc.encode_raw(raw[torch.as_tensor(uniq, device=raw.device)])
            got = {i: fresh[j] for j, i in enumerate(uniq)}
            for i, src in zip(missing, todo):
                out[i] = got[src]
            for i in uniq:
                self.put(enc, raw[i], got[i])
        dev = raw.device
        return torch.stack([v.to(dev) for v in out])  # type: ignore[union-attr]

    @contextlib.contextmanager
    def suspended(self) -> Iterator[None]:
        """Encode without the memo inside the block (nothing read, nothing stored)."""
        with self._lock:
            self._off += 1
        try:
            yield
        finally:
            with self._lock:
                self._off -= 1

    def clear(self) -> None:
        with self._lock:
            self._data.clear()
            self._bytes = 0


def attach_memo(perception: Any, memo: FeatureMemo | None) -> None:
    """Attach ``memo`` to every frozen encoder of ``perception`` (None detaches)."""
    for enc in (perception.rgb_encoder, perception.depth_encoder):
        if enc is not None:
            enc.memo = memo
