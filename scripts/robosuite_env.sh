#!/usr/bin/env bash
# Creates .venv-robosuite: robosuite 1.5.2 on MuJoCo 3.3.7 beside the project (docs/simulator.md,
# "robosuite"), for `workbench bridge --driver sim:robosuite/TASK` and tests/envs/test_robosuite.py.
# Idempotent: a second run that finds everything in place returns in well under a second.
#
# robosuite 1.5.2 fails on the project's MuJoCo 4.x (an AssertionError while building the Panda
# robot) and works on mujoco==3.3.7, so it cannot share .venv. Only the robot-bridge side of the
# project goes in (its import path is numpy + msgpack + websockets + tyro: no torch, no viewer; zarr so that
# `stereopatch collect --task robosuite/TASK` can also be run here directly and write native episodes).
# robosuite is installed --no-deps with an explicit list: of its declared requirements, mink /
# qpsolvers (whole-body IK, optional) and pynput (keyboard teleoperation) are not needed, opencv-python
# is replaced by opencv-python-headless (robosuite imports cv2 at import time, for its viewer)
# pytest is left out; h5py is added, undeclared (robosuite.utils.camera_utils imports it).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${ROBOSUITE_VENV:-.venv-robosuite}  # another folder only to try the script elsewhere
PY=${PYTHON:-python3}
fail() { echo "[robosuite_env] FAILED: $*" >&2; exit 1; }

# Debian packages for headless rendering (EGL; OSMesa as fallback), as scripts/setup.sh installs
debs=(libegl1 libopengl0 libgl1-mesa-dri libosmesa6)
if [ "$(id -u)" = 0 ] && command -v dpkg-query >/dev/null 2>&1; then
  missing=()
  for p in "${debs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "[robosuite_env] installing Debian packages: ${missing[*]}"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${missing[@]}" >/dev/null; } || fail "apt-get install ${missing[*]}"
  fi
fi

stamp="$VENV/.installed"
hash=$(cat scripts/robosuite_env.sh | sha256sum | cut -c1-16)
if [ -x "$VENV/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$hash" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || { echo "[robosuite_env] creating $VENV"; "$PY" -m venv "$VENV" || fail "$PY -m venv $VENV"; }
echo "[robosuite_env] installing robosuite 1.5.2 + mujoco 3.3.7 into $VENV"
quiet() { "$@" 2> >(grep -v -e "is ignored: it is neither a file nor a directory" >&2); }
pipi() { quiet "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$@"; }
pipi --upgrade pip >/dev/null 2>&1 || true
pipi "mujoco==3.3.7" "numpy>=2" "scipy>=1.10" "numba>=0.60" "termcolor" "pillow" "tqdm" "zarr>=3" "h5py>=3.10" "opencv-python-headless>=4.9" \
     "msgpack>=1.0" "websockets>=13" "tyro>=0.9" || fail "pip install of robosuite's dependencies"
pipi --no-deps "robosuite==1.5.2" || fail "pip install robosuite==1.5.2"
# the project itself, without its dependencies (torch, mujoco 4, the viewer): only the bridge runs here
pipi --no-deps -e . || fail "pip install --no-deps -e . (the project)"
# the check: robosuite builds Lift and renders agentview RGB + depth offscreen
MUJOCO_GL=${MUJOCO_GL:-egl} "$VENV/bin/python" - <<'PY' || fail "robosuite does not build/render Lift in $VENV (see above)"
import robosuite, mujoco
env = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=True,
                     use_camera_obs=True, camera_names="agentview", camera_heights=32, camera_widths=32,
                     camera_depths=True)
obs = env.reset()
assert obs["agentview_image"].shape == (32, 32, 3) and obs["agentview_depth"].shape == (32, 32, 1)
env.close()
print(f"[robosuite_env] robosuite {robosuite.__version__} on mujoco {mujoco.__version__}: Lift renders")
PY
echo "$hash" > "$stamp"
echo "[robosuite_env] done: $VENV"
