#!/usr/bin/env bash
# Creates .venv-lerobot: LeRobot 0.4.4 (the newest release for Python 3.11) with its own torch and
# torchvision, plus the project's policy-server package (packages/policy-server: numpy + msgpack +
# websockets, nothing of stereopatch or workbench), for `workbench policy serve-lerobot` and the
# LeRobot tests (docs/policies.md). Idempotent: a second run that finds everything in place returns in
# well under a second. Fresh it downloads a CUDA build of torch from PyPI (about 7 GB in the venv,
# about 6 minutes here); it runs on the CPU.
#
# LeRobot 0.4.4 needs torch < 2.11 and torchvision < 0.26, so it cannot share .venv (torch 2.13).
# Its default video backend, torchcodec, needs a system FFmpeg that this machine lacks: torchcodec is
# removed after the install, so LeRobot picks PyAV (its own fallback when torchcodec is absent) and
# `lerobot-train` reads video as documented.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${LEROBOT_VENV:-.venv-lerobot}  # another folder only to try the script elsewhere
PY=${PYTHON:-python3}
fail() { echo "[lerobot_env] FAILED: $*" >&2; exit 1; }

stamp="$VENV/.installed"
hash=$(cat scripts/lerobot_env.sh packages/policy-server/pyproject.toml | sha256sum | cut -c1-16)
if [ -x "$VENV/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$hash" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || { echo "[lerobot_env] creating $VENV"; "$PY" -m venv "$VENV" || fail "$PY -m venv $VENV"; }
echo "[lerobot_env] installing LeRobot 0.4.4 + torch 2.10 into $VENV (fresh: about 7 GB, several minutes)"
quiet() { "$@" 2> >(grep -v -e "is ignored: it is neither a file nor a directory" >&2); }
pipi() { quiet "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$@"; }
pipi --upgrade pip >/dev/null 2>&1 || true
pipi "torch==2.10.0" "torchvision==0.25.0" "lerobot==0.4.4" "msgpack>=1.0" "websockets>=13" \
  || fail "pip install lerobot==0.4.4 torch==2.10.0 torchvision==0.25.0"
"$VENV/bin/python" -m pip uninstall -q -y torchcodec >/dev/null 2>&1 || true
pipi --no-deps -e packages/policy-server || fail "pip install -e packages/policy-server"
"$VENV/bin/python" - <<'PY' || fail "LeRobot does not import in $VENV (see above)"
import lerobot, torch
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: F401
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: F401
from lerobot.datasets.video_utils import get_safe_default_codec
import stereopatch_policy_server  # noqa: F401
assert get_safe_default_codec() == "pyav", get_safe_default_codec()
print(f"[lerobot_env] lerobot {lerobot.__version__} on torch {torch.__version__}: ACT and DP import; video through PyAV")
PY
echo "$hash" > "$stamp"
echo "[lerobot_env] done: $VENV"
