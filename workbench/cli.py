"""``workbench`` command line: serve the browser workbench, run diagnostics and rollouts headless."""

from __future__ import annotations

import sys

from stereopatch.cliutil import Command, Table, dispatch

COMMANDS: Table = {
    "demo": Command("workbench.demo:demo", "encode + fuse one simulator frame and print where attention looks"),
    "version": Command("workbench.cli:version", "print the installed versions of the workbench and its libraries"),
    "attention": Command("workbench.diagnostics.cli:attention",
                         "cross-attention maps and head statistics of one RGB patch of a recorded frame"),
    "swap": Command("workbench.diagnostics.cli:swap",
                    "RGB/depth input swaps between frames (d_depth, d_rgb, ratio); --auto pairs stack_extract"),
    "saliency": Command("workbench.diagnostics.cli:saliency",
                        "action-response saliency of the perception and wrist tokens of a frame"),
    "support": Command("workbench.diagnostics.cli:support",
                       "patch-grid support of a target region (rho, coverage, N_eff) across policies"),
    "profile": Command("workbench.diagnostics.cli:profile",
                       "warm batch-1 latency per stage against a control-rate budget"),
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
