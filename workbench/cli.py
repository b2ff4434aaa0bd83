"""``workbench`` command line: serve the browser workbench, run diagnostics and rollouts headless."""

from __future__ import annotations

import sys

from stereopatch.core.cliutil import Command, Table, dispatch

COMMANDS: Table = {
    "serve": Command("workbench.server:serve",
                     "start the browser workbench: 3-D viewer, HTTP API and landing page (127.0.0.1)"),
    "demo": Command("workbench.demo:demo", "encode + fuse one simulator frame and print where attention looks"),
    "version": Command("workbench.cli:version", "print the installed versions of the workbench and its libraries"),
    "attention": Command("workbench.commands.diagnostics:attention",
                         "cross-attention maps and head statistics of one RGB patch of a recorded frame"),
    "swap": Command("workbench.commands.diagnostics:swap",
                    "RGB/depth input swaps between frames (d_depth, d_rgb, ratio); --auto pairs stack_extract"),
    "saliency": Command("workbench.commands.diagnostics:saliency",
                        "action-response saliency of the perception and wrist tokens of a frame"),
    "support": Command("workbench.commands.diagnostics:support",
                       "patch-grid support of a target region (rho, coverage, N_eff) across policies"),
    "depth-edit": Command("workbench.commands.diagnostics:depth_edit",
                          "depth-edit probe: slope of the predicted grasp height against a depth edit, and a control"),
    "deletion": Command("workbench.commands.diagnostics:deletion",
                        "deletion curves: action delta as the most-attended / random / salient cells are deleted"),
    "probe-study": Command("workbench.commands.probe_study:probe_study",
                           "the depth-edit / deletion probes over a dataset: resumable units per episode, "
                           "aggregate JSON + plot (Ray optional)"),
    "profile": Command("workbench.commands.diagnostics:profile",
                       "warm batch-1 latency per stage against a control-rate budget"),
    "rollout": Command("workbench.rollout.cli:rollout",
                       "live closed-loop rollouts (embedded simulator or robot bridge), safety, recording, --json"),
    "closed-loop-probe": Command("workbench.closed_loop:closed_loop_probe", "control vs intervention arm on the same start states (depth swap, occlusion, depth edit online): paired success difference"),
    "shadow": Command("workbench.rollout.shadow:shadow_cli", "run a policy on a live stream (bridge observe role or sim) without acting: clips, limits, jumps, overruns"),
    "bridge": Command("workbench.rollout.cli:bridge",
                      "serve a robot driver (sim:TASK or module:Factory) over the WebSocket robot bridge"),
    "policy": {"check": Command("workbench.rollout.check:policy_check",
                                "compare a policy's input/output features with episodes or an env; exit 2 on a mismatch"),
               "serve-lerobot": Command("workbench.commands.serve_lerobot:serve_lerobot",
                                        "serve a LeRobot ACT / Diffusion Policy pretrained_model/ from .venv-lerobot",
                                        raw=True)},
}


def version() -> int:
    """Print the workbench version and the versions of the libraries it runs on."""
    import importlib.metadata as md

    for pkg in ("stereopatch-workbench", "torch", "numpy"):
        try:
            print(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            print(f"{pkg} (not installed)")
    return 0


def main(argv: list[str] | None = None) -> int:
    return dispatch("workbench", COMMANDS, "StereoPatch Workbench: inspect, experiment with and run RGB-D policies.", argv)


if __name__ == "__main__":
    sys.exit(main())
