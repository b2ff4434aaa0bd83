"""``workbench policy serve-lerobot --checkpoint DIR``: serve a LeRobot ACT / Diffusion Policy
``pretrained_model/`` folder from LeRobot's own environment (docs/policies.md, "LeRobot").

LeRobot 0.4.4 needs its own torch and torchvision, so it lives in ``.venv-lerobot``
(``scripts/lerobot_env.sh``). This command checks the folder here (LeRobot files present, no pickle
file), then replaces itself with ``.venv-lerobot/bin/python -m stereopatch_policy_server.lerobot``:
the same process id, the same stdout (the server's one JSON ready line: ``url``, ``token_file``,
``policy``, ``capabilities``, ``pid``) and the same signals (SIGTERM stops it).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parents[2]
VENV = ROOT / ".venv-lerobot"
PYTHON_ENV = "STEREOPATCH_LEROBOT_PYTHON"
MODULE = "stereopatch_policy_server.lerobot"


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="Serve a LeRobot ACT or Diffusion Policy checkpoint (a pretrained_model/ folder, or a "
                               "lerobot-train output directory) over the policy server protocol, from .venv-lerobot.",
        epilog="Then: workbench serve --policy ws://127.0.0.1:PORT (or any --policy of the diagnostics, rollout and "
               "eval commands). Other options of the policy server (--max-batch, --allow-host, -v, ...) are passed on.")
    p.add_argument("--checkpoint", required=True, help="the pretrained_model/ folder (config.json, model.safetensors, "
                                                       "policy_preprocessor.json, policy_postprocessor.json)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; others need a token)")
    p.add_argument("--port", type=int, default=0, help="port (default: any free one; the ready line names it)")
    p.add_argument("--token-file", help="read the token from this file (or write a new one there)")
    p.add_argument("--no-token", action="store_true", help="serve without a token (loopback only)")
    p.add_argument("--device", default="cpu", help="torch device in .venv-lerobot (default cpu)")
    p.add_argument("--threads", type=int, help="torch threads of the server")
    p.add_argument("--name", help="the policy's name in the server's hello")
    p.add_argument("--python", help=f"the Python of LeRobot's environment (default ${PYTHON_ENV} or "
                                    f"{VENV.relative_to(ROOT)}/bin/python)")
    return p


def lerobot_python(explicit: str | None = None) -> Path:
    """The Python that runs LeRobot; SystemExit with what to do when there is none."""
    given = explicit or os.environ.get(PYTHON_ENV, "").strip()
    if given:
        py = Path(given).expanduser()
        if not (py.is_file() and os.access(py, os.X_OK)):
            raise SystemExit(f"serve-lerobot: {py} is not an executable Python")
        return py
    py = VENV / "bin" / "python"
    if not py.exists():
        raise SystemExit(f"serve-lerobot: no LeRobot environment at {VENV} (LeRobot 0.4.4 needs its own torch): "
                         f"build it with `bash scripts/lerobot_env.sh` (about 7 GB, several minutes), or name one "
                         f"with --python / ${PYTHON_ENV}")
    if not (VENV / ".installed").exists():
        raise SystemExit(f"serve-lerobot: {VENV} is incomplete (scripts/lerobot_env.sh has not finished or failed): "
                         f"run `bash scripts/lerobot_env.sh` again")
    return py


def command(args: argparse.Namespace, rest: Sequence[str]) -> list[str]:
    """The server's command line in LeRobot's environment (checkpoint resolved to an absolute path)."""
    cmd = [str(lerobot_python(args.python)), "-m", MODULE, "--checkpoint", str(Path(args.checkpoint).expanduser().resolve()),
           "--device", args.device, "--host", args.host, "--port", str(args.port)]
    for flag, v in (("--token-file", args.token_file), ("--threads", args.threads), ("--name", args.name)):
        if v is not None:
            cmd += [flag, str(v)]
    if args.no_token:
        cmd.append("--no-token")
    return cmd + list(rest)


def serve_lerobot(argv: Sequence[str], prog: str = "workbench policy serve-lerobot") -> int:
    args, rest = _parser(prog).parse_known_args(list(argv))
    try:  # the folder checked here first (no LeRobot needed); the server checks it again
        from stereopatch_policy_server.lerobot import CheckpointRefused, find_pretrained_model
    except ImportError:
        pass
    else:
        try:
            find_pretrained_model(args.checkpoint)
        except CheckpointRefused as e:
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
    try:
        cmd = command(args, rest)
    except SystemExit as e:  # no LeRobot environment: one line, exit 2
        print(e.code, file=sys.stderr)
        return 2
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(cmd[0], cmd)
    return 0  # not reached
