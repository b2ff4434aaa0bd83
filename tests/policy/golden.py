"""Golden-output regression files for a seeded tiny policy of each head (tests/golden/*.safetensors).

Each file holds the policy's weights (``weights.<name>``; a freshly built DP's EMA weights equal them,
so they are not stored twice), a fixed input batch
(``input.*``, DP sampler ``input.noise``) and the outputs (``output.*``); its metadata holds the
config and stats as JSON. ``test_golden.py`` rebuilds the policy from the metadata, loads the stored
weights and compares the outputs (a forward-pass regression, independent of torch's RNG), and checks
that the seeded build still reproduces the stored weights (an initialisation regression), both
within tolerances that hold on any CPU and kernel set (``test_golden.py`` says why they are safe).
The metadata names the torch version and kernel set (``cpu_capability``) that wrote the file.

Regenerate after an intentional change of the model's numerics (and say why in the commit):

    .venv/bin/python tests/policy/golden.py --regenerate
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_toys import obs_list, tiny_cfg, tiny_stats  # noqa: E402

from stereopatch.core.config import PolicyConfig, from_dict, to_dict  # noqa: E402
from stereopatch.core.normalize import NormStats  # noqa: E402
from stereopatch.model.policy import Policy, build_policy  # noqa: E402

GOLDEN_DIR = Path(__file__).resolve().parents[1] / "golden"
HEADS = ("act", "dp")
SEED = 1234


def golden_path(head: str) -> Path:
    return GOLDEN_DIR / f"policy_{head}.safetensors"


def seeded_policy(head: str) -> Policy:
    return build_policy(tiny_cfg(head), tiny_stats(), seed=SEED).eval()


def golden_inputs(policy: Policy) -> dict[str, torch.Tensor]:
    t, _ = policy.to_tensors(obs_list(3, seed=SEED))
    noise = policy.sample_noise(3, seed=SEED)
    if noise is not None:
        t["noise"] = noise
    return t


def compute_outputs(policy: Policy, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Actions (robot units and normalised) and the perception tokens of the fixed input batch."""
    feats = policy.features(inputs["rgb"], inputs["depth"])
    A_n, trace = policy.forward_from_features(feats, inputs["wrist"], inputs["state"], capture=True,
                                              noise=inputs.get("noise"))
    return {"actions": policy.unnormalize_actions(A_n), "actions_normalized": A_n, "T_sp": trace.T_sp,
            "alpha0": trace.alpha[0]}


def regenerate() -> list[Path]:
    from safetensors.torch import save_file

    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    written = []
    for head in HEADS:
        p = seeded_policy(head)
        inputs = golden_inputs(p)
        out = compute_outputs(p, inputs)
        tensors = {f"weights.{k}": v.contiguous().clone() for k, v in p.state_dict().items()}
        tensors.update({f"input.{k}": v.contiguous() for k, v in inputs.items()})
        tensors.update({f"output.{k}": v.contiguous() for k, v in out.items()})
        meta = {"config": json.dumps(to_dict(p.cfg)), "stats": json.dumps(p.stats.to_dict()),
                "seed": str(SEED), "torch": torch.__version__,
                "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": str(torch.get_num_threads()),
                "regenerate": ".venv/bin/python tests/policy/golden.py --regenerate"}
        save_file(tensors, str(golden_path(head)), metadata=meta)
        written.append(golden_path(head))
    return written


def load_golden(head: str) -> tuple[Policy, dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """``(policy with the stored weights, stored weights, inputs, expected outputs)``."""
    from safetensors import safe_open

    with safe_open(str(golden_path(head)), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = from_dict(PolicyConfig, json.loads(meta["config"]))
    policy = Policy(cfg, NormStats.from_dict(json.loads(meta["stats"]))).eval()
    part = lambda pre: {k[len(pre):]: v for k, v in tensors.items() if k.startswith(pre)}  # noqa: E731
    weights = part("weights.")
    policy.load_state_dict(weights, strict=True)
    policy.load_ema_state_dict(None)  # EMA = the stored weights (true for a freshly built policy)
    return policy, weights, part("input."), part("output.")


if __name__ == "__main__":
    if "--regenerate" not in sys.argv:
        print(__doc__)
        sys.exit(2)
    for path in regenerate():
        print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
