#!/usr/bin/env bash
# The GPU checks of the paper configuration, for a machine with a CUDA GPU:
#
#   scripts/gpu_check.sh [--smoke] [--compile|--no-compile] [--out FILE] [--quick] [--only NAME,...]
#
# Runs, on cuda (one JSON line each, all collected into FILE, default gpu_check.jsonl):
#   encode_fuse      bench/encode_fuse.py --preset paper: DINOv3 ViT-S/16 + DeFM ViT-S/14 (bf16 autocast) + fusion
#   policy_latency   bench/policy_latency.py --preset paper: ACT and DP (4/10/100 DDIM steps), stages p50/p95
#   paper_preset     bench/paper_preset.py: head tokens, feature cache, training steps/s, stages vs 30 Hz
#   train_eager      a short `stereopatch train --preset paper --device cuda` (encoders in bf16 autocast)
#   train_compile    the same with --compile (unless --no-compile)
#   vs_lerobot       bench/vs_lerobot.py --quick --device cuda: the paper preset and the ACT head against LeRobot's
#                    ACT (its keys; a skip line without .venv-lerobot; not run by --smoke)
# and a last line {"check": "summary", ...} with the device and the checks that failed.
#
# Encoders are random-weight real architectures built locally (nothing is downloaded); set
# DINOV3=DIR and DEFM=FILE to use real weights. PYTHON picks the interpreter (default: .venv/bin/python,
# else python3).
#
# On a machine without a CUDA GPU it prints "gpu_check: no GPU: skipped ..." and exits 0.
# --smoke runs the same sequence on the CPU with tiny settings (compact / tiny encoders, a few
# frames and steps, no torch.compile unless --compile is given), to check the script itself.
# --quick passes --quick to the benches and trains 20 steps; --only runs the named checks alone.
# Exit status: 0 when every check passed (or was skipped), 1 when one failed, 2 on bad options.
set -u -o pipefail

cd "$(dirname "$0")/.."
SMOKE=0
COMPILE=auto
QUICK=0
ONLY=
CHECKS=",encode_fuse,policy_latency,paper_preset,train_eager,train_compile,vs_lerobot,"
OUT=gpu_check.jsonl
while [ $# -gt 0 ]; do
    case "$1" in
        --smoke) SMOKE=1 ;;
        --compile) COMPILE=1 ;;
        --no-compile) COMPILE=0 ;;
        --quick) QUICK=1 ;;
        --out) shift; OUT="${1:?--out needs a file}" ;;
        --out=*) OUT="${1#--out=}" ;;
        --only) shift; ONLY=",${1:?--only needs check names},"; ONLY=${ONLY// /} ;;
        -h|--help) sed -n '2,24p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "gpu_check: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
for c in ${ONLY//,/ }; do
    case "$CHECKS" in *",$c,"*) ;; *) echo "gpu_check: unknown check $c for --only (known: ${CHECKS:1:-1})" >&2; exit 2 ;; esac
done
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

# one line: the GPU's name, or "-" and torch's build when torch sees no CUDA GPU
PROBE=$("$PYTHON" -c 'import torch
print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else f"-torch {torch.__version__}, CUDA build {torch.version.cuda}")' 2>/dev/null)
if [ $? -ne 0 ]; then
    echo "gpu_check: $PYTHON cannot import torch" >&2
    exit 1
fi
GPU=$PROBE
[ "${PROBE:0:1}" = "-" ] && GPU=
if [ "$SMOKE" = 1 ]; then
    DEVICE=cpu
    [ "$COMPILE" = auto ] && COMPILE=0   # torch.compile on a CPU costs minutes and is slower (bench/compile.py)
    echo "gpu_check: smoke run on the CPU (tiny settings: checks the script, not the GPU)"
elif [ -z "$GPU" ]; then
    echo "gpu_check: no GPU: skipped (torch.cuda.is_available() is False; ${PROBE:1})"
    exit 0
else
    DEVICE=cuda
    [ "$COMPILE" = auto ] && COMPILE=1
    echo "gpu_check: $GPU"
fi

WORK=$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
: > "$OUT"
FAILED=()

# run NAME CMD...: one check; its last stdout line must be a JSON object, which goes into $OUT
run() {
    local name=$1; shift
    if [ -n "$ONLY" ] && [[ "$ONLY" != *",$name,"* ]]; then
        echo "gpu_check: $name: not run (--only)"
        return
    fi
    echo "gpu_check: $name: $*" >&2
    local t0=$SECONDS
    "$@" > "$WORK/$name.out" 2> "$WORK/$name.err"
    local rc=$?
    local line
    line=$(grep '^{' "$WORK/$name.out" | tail -n 1)
    if [ $rc -eq 0 ] && [ -n "$line" ]; then
        "$PYTHON" -c 'import json, sys; d = json.loads(sys.argv[2]); print(json.dumps({"check": sys.argv[1], "check_seconds": int(sys.argv[3]), **d}))' \
            "$name" "$line" "$((SECONDS - t0))" >> "$OUT" || { FAILED+=("$name"); return; }
        echo "gpu_check: $name: ok ($((SECONDS - t0)) s)"
    else
        FAILED+=("$name")
        "$PYTHON" -c 'import json, sys; print(json.dumps({"check": sys.argv[1], "error": f"exit status {sys.argv[2]}", "stderr_tail": sys.argv[3][-2000:]}))' \
            "$name" "$rc" "$(tail -c 2000 "$WORK/$name.err")" >> "$OUT"
        echo "gpu_check: $name: FAILED (exit $rc); last lines of its stderr:" >&2
        tail -n 15 "$WORK/$name.err" >&2
    fi
}

if [ "$SMOKE" = 1 ]; then
    PRESET=compact
    BENCH_SIZE=(--quick)
    LATENCY=(--reps 1)
    PAPER=(--smoke --no-viewer --no-ddp)
    STEPS=2; BATCH=2; LOG_EVERY=1
    TRAIN_DATA=sample_data/episodes/pick_place   # one episode: a short cache fill
else
    PRESET=paper
    BENCH_SIZE=()
    [ "$QUICK" = 1 ] && BENCH_SIZE=(--quick)
    PAPER=("${BENCH_SIZE[@]}")
    LATENCY=("${BENCH_SIZE[@]}")
    TRAIN_DATA=sample_data/episodes/stack_extract
    STEPS=50; BATCH=32; LOG_EVERY=10   # the last log entry's steps/s is after compilation
    [ "$QUICK" = 1 ] && STEPS=20 && LOG_EVERY=5
fi
WEIGHTS=()
[ -n "${DINOV3:-}" ] && WEIGHTS+=(--dinov3 "$DINOV3")
[ -n "${DEFM:-}" ] && WEIGHTS+=(--defm "$DEFM")
BENCH_WEIGHTS=()
[ "$PRESET" = paper ] && BENCH_WEIGHTS=("${WEIGHTS[@]}")

run encode_fuse "$PYTHON" bench/encode_fuse.py --preset "$PRESET" --device "$DEVICE" "${BENCH_SIZE[@]}" "${BENCH_WEIGHTS[@]}"
run policy_latency "$PYTHON" bench/policy_latency.py --preset "$PRESET" --device "$DEVICE" "${LATENCY[@]}" "${BENCH_WEIGHTS[@]}"
run paper_preset "$PYTHON" bench/paper_preset.py --device "$DEVICE" "${PAPER[@]}" "${WEIGHTS[@]}"

# a short training at the paper preset on the bundled episodes (compact on a smoke run): `stereopatch
# train`, then one line with the steps/s of the last logged steps and the encoders' precision
TRAIN_PY='import json, sys, pathlib
from stereopatch.cli import main
out = sys.argv[1]
rc = main(["train", *sys.argv[2:], "--out", out])
if rc:
    sys.exit(rc)
from stereopatch.checkpoint.store import load_policy
log = [json.loads(x) for x in pathlib.Path(out, "train_log.jsonl").read_text().splitlines() if x.strip()]
p = load_policy(out, device=sys.argv[sys.argv.index("--device") + 1])
prec = {b: e.precision_used() for b, e in (("rgb", p.perception.rgb_encoder), ("depth", p.perception.depth_encoder)) if e is not None}
print(json.dumps({"steps": log[-1]["step"], "steps_per_s": log[-1]["steps_per_s"], "loss": log[-1]["loss"],
                  "device": str(p.device), "encoder_precision": prec, "compile": "--compile" in sys.argv, "log": log}))'
TRAIN=(--data "$TRAIN_DATA" --head act --steps "$STEPS" --batch-size "$BATCH" --val-fraction 0
       --log-every "$LOG_EVERY" --quiet --device "$DEVICE" --cache-dir "$WORK/features")
if [ "$SMOKE" = 1 ]; then
    TRAIN+=(--preset compact)
else
    if [ -z "${DINOV3:-}" ] || [ -z "${DEFM:-}" ]; then
        "$PYTHON" -c 'import sys; from stereopatch.encoders.testing import save_random_defm, save_random_dinov3
save_random_dinov3(sys.argv[1] + "/dinov3"); save_random_defm(sys.argv[1] + "/defm.pth")' "$WORK" >/dev/null 2>&1 \
            || FAILED+=("random_weights")
    fi
    TRAIN+=(--preset paper --dinov3 "${DINOV3:-$WORK/dinov3}" --defm "${DEFM:-$WORK/defm.pth}")
fi
run train_eager "$PYTHON" -c "$TRAIN_PY" "$WORK/train_eager" "${TRAIN[@]}"
if [ "$COMPILE" = 1 ]; then
    run train_compile "$PYTHON" -c "$TRAIN_PY" "$WORK/train_compile" "${TRAIN[@]}" --compile
fi
if [ "$SMOKE" = 1 ]; then
    echo "gpu_check: vs_lerobot: not run (--smoke: it times the paper preset)"
else
    run vs_lerobot "$PYTHON" bench/vs_lerobot.py --quick --device "$DEVICE"
fi

"$PYTHON" - "$OUT" "$DEVICE" "$SMOKE" "$COMPILE" "$GPU" "${FAILED[@]}" <<'EOF'
import json, sys
out, device, smoke, comp, gpu, failed = sys.argv[1], sys.argv[2], sys.argv[3] == "1", sys.argv[4] == "1", sys.argv[5], sys.argv[6:]
lines = [json.loads(x) for x in open(out) if x.strip()]
rates = {d["check"]: d["log"][-1]["steps_per_s"] for d in lines if d.get("check", "").startswith("train_") and d.get("log")}
info = {"check": "summary", "device": device, "gpu": gpu or None,
        "smoke": smoke, "compile": comp, "checks": [d["check"] for d in lines], "failed": failed,
        "train_steps_per_s": rates}
if "train_eager" in rates and "train_compile" in rates:
    info["compile_speedup_train"] = round(rates["train_compile"] / rates["train_eager"], 3)
with open(out, "a") as f:
    f.write(json.dumps(info) + "\n")
print(f"gpu_check: {len(lines)} checks, {len(failed)} failed{': ' + ', '.join(failed) if failed else ''}; results in {out}")
EOF
[ ${#FAILED[@]} -eq 0 ]
