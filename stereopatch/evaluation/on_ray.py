"""Evaluation episodes as Ray tasks: the ``Executor`` behind ``stereopatch eval --ray-address``.

Each episode is one task (``num_cpus`` each) on whatever node has a free CPU. A Ray worker
process keeps the env and controller of the campaign it last ran, so a campaign pays their set-up
once per worker, not once per episode. Results do not depend on where an episode ran: episode i
is reset with seed ``seed + i``, the controller is re-seeded with it, and every episode runs with
one torch thread, exactly as the serial and process-pool executors do.

Task arguments are the campaign (a frozen dataclass of plain data) and the runner class (by
reference); results are episode result dicts.
"""

from __future__ import annotations

import contextlib

from dataclasses import asdict
from typing import Any, Iterator, Sequence

_CACHE: dict[str, Any] = {}  # per Ray worker process: the last campaign's EpisodeRunner


def _run_one(campaign, runner_cls, i: int, overwrite_record: bool) -> dict[str, Any]:
    import torch

    from stereopatch.core.jsonsafe import dumps

    torch.set_num_threads(1)
    key = dumps(asdict(campaign), what="campaign", sort_keys=True)
    if _CACHE.get("key") != key:
        old = _CACHE.pop("runner", None)
        if old is not None:
            old.close()
        _CACHE.update(key=key, runner=runner_cls(campaign, overwrite_record))
    return asdict(_CACHE["runner"].run(int(i)))


class RayExecutor:
    """Runs campaign episodes as Ray tasks; Ray must be initialised (``raynet.init_ray``).
    ``runner_cls`` is the per-process episode runner (``evaluate.EpisodeRunner``: built from the
    campaign, ``run(i)`` gives episode i's result); it is passed in so that this module does not
    depend on the evaluation module that uses it."""

    def __init__(self, runner_cls, num_cpus: float = 1.0, max_in_flight: int | None = None) -> None:
        if num_cpus <= 0:
            raise ValueError(f"num_cpus must be positive, got {num_cpus}")
        self.runner_cls = runner_cls
        self.num_cpus = float(num_cpus)
        self.max_in_flight = max_in_flight

    def run(self, campaign, indices: Sequence[int], *, overwrite_record: bool = False) -> Iterator[Any]:
        import ray

        from stereopatch.evaluation.results import EpisodeResult

        if not indices:
            return
        fn = ray.remote(num_cpus=self.num_cpus, max_retries=1)(_run_one)
        limit = self.max_in_flight or max(1, int(ray.cluster_resources().get("CPU", 1) / max(self.num_cpus, 1e-3)) * 2)
        todo = list(indices)
        pending: list = []
        try:
            while todo or pending:
                while todo and len(pending) < limit:
                    pending.append(fn.remote(campaign, self.runner_cls, todo.pop(0), overwrite_record))
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield EpisodeResult(**ray.get(ref))
        finally:
            for ref in pending:  # the caller stopped early (an error, a closed generator)
                ray.cancel(ref, force=True)


@contextlib.contextmanager
def ray_executor(address: str, runner_cls, num_cpus: float = 1.0) -> Iterator[RayExecutor]:
    """Connect to the Ray cluster at ``address`` (``local``: start an embedded one on 127.0.0.1)
    for the duration of a campaign."""
    from stereopatch.core.raynet import RayConnectError, init_ray, shutdown_ray

    try:
        info = init_ray(None if address == "local" else address)
    except RayConnectError as e:
        raise SystemExit(f"eval: {e}") from None
    try:
        yield RayExecutor(runner_cls, num_cpus)
    finally:
        shutdown_ray(info)
