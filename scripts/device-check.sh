#!/usr/bin/env bash
# First run on a GPU: checks mowam's CUDA and TensorRT paths in a few minutes.
#
#   scripts/device-check.sh [--ort-lib PATH] [--help]
#
# On a machine with an NVIDIA GPU and an ONNX Runtime built with the CUDA and TensorRT
# providers it runs, each as a section with its own time limit, continuing past failures:
#   doctor (and whether its arithmetic probe passes on cuda and tensorrt);
#   --provider cuda run on the tiny bundle (3 s real time) and the mini bundle (--fast, 2 episodes);
#   engines build (tiny and mini) into a fresh engine cache, and a list of its files;
#   --provider tensorrt run on both, and profile -k 1,4,8 --iters 10 on tiny;
#   one infer chunk on cuda and on tensorrt compared with the CPU's (same noise and
#   observation): max |difference| of the actions and whether the chosen candidate agrees;
# plus CPU baselines (run, profile, infer) so a GPU failure can be told from a broken build.
# It ends with a pass/fail table and exits 1 if any check failed (2 for bad arguments).
# Without a GPU the CUDA/TensorRT checks fail at once with "provider unavailable".
#
# Environment:
#   MOWAM_RUN          the mowam-run binary (default target/release/mowam-run, built with
#                      `cargo build --release` if missing)
#   ORT_DYLIB_PATH     the ONNX Runtime library, as for mowam-run (README.md: --ort-lib,
#                      ORT_DYLIB_PATH, lib/ beside the executable, ../lib/mowam/lib, .ort/lib);
#                      --ort-lib wins over it
#   MOWAM_CHECK_DIR    where engines, outputs and logs go (default: a new folder under /tmp;
#                      kept at the end)
#   MOWAM_CHECK_BUDGET_S  total time limit in seconds (default 570)
#   MOWAM_CHECK_ATOL   largest max |action difference| (raw units) that passes (default 1e-2:
#                      CUDA may use TF32 for matrix products, ~1e-3 relative per product)

set -u

usage() { sed -n '2,/^$/{s/^# \{0,1\}//;p}' "$0"; }

ort_lib=""
while [ $# -gt 0 ]; do
    case "$1" in
        --ort-lib) [ $# -ge 2 ] || { echo "--ort-lib needs a path" >&2; exit 2; }
                   ort_lib="$2"; shift 2 ;;
        --ort-lib=*) ort_lib="${1#--ort-lib=}"; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root" || exit 2

budget_s="${MOWAM_CHECK_BUDGET_S:-570}"
atol="${MOWAM_CHECK_ATOL:-1e-2}"
start_s=$SECONDS
tiny="models/mowam-tiny"
mini="models/mowam-mini"
obs="models/samples/mowam-tiny-obs.npz"
noise="models/samples/mowam-tiny-noise-k4.npz"
instruction="pick up the red cube"

work="${MOWAM_CHECK_DIR:-}"
if [ -z "$work" ]; then
    work="$(mktemp -d /tmp/mowam-device-check.XXXXXX)" || exit 2
else
    mkdir -p "$work" || exit 2
fi
cache="$work/engines"
mkdir -p "$cache" "$work/logs" "$work/out"

# --- results -----------------------------------------------------------------------------
names=()
results=()
times=()
notes=()
record() { names+=("$1"); results+=("$2"); times+=("$3"); notes+=("$4"); }
# result_of NAME: PASS/FAIL/SKIP/TIMEOUT of an earlier check, or "none".
result_of() {
    local i
    for i in "${!names[@]}"; do
        if [ "${names[$i]}" = "$1" ]; then echo "${results[$i]}"; return; fi
    done
    echo none
}

summary() {
    local i failed=0 skipped=0
    echo
    echo "================================================================================"
    echo "== summary ($((SECONDS - start_s)) s; files in $work)"
    echo "================================================================================"
    printf '%-34s %-8s %6s  %s\n' check result seconds note
    for i in "${!names[@]}"; do
        printf '%-34s %-8s %6s  %s\n' "${names[$i]}" "${results[$i]}" "${times[$i]}" "${notes[$i]}"
        case "${results[$i]}" in
            FAIL|TIMEOUT) failed=$((failed + 1)) ;;
            SKIP) skipped=$((skipped + 1)) ;;
        esac
    done
    echo
    echo "${#names[@]} checks: $((${#names[@]} - failed - skipped)) passed, $failed failed, $skipped skipped"
    [ "$failed" -eq 0 ]
}
trap 'echo; echo "interrupted"; summary; exit 130' INT TERM

section() {
    echo
    echo "================================================================================"
    echo "== $1"
    echo "================================================================================"
}

# Why a mowam-run call failed, from its exit code and output (README "Exit codes").
why() {
    local rc="$1" log="$2" line
    line="$(grep -m1 -E 'is unavailable|cannot load ONNX Runtime|^error:' "$log")"
    line="${line#error: }"
    if [ "$rc" -eq 4 ] && [[ "$line" == "execution provider "*" is unavailable: "* ]]; then
        line="${line#* is unavailable: }"
        echo "provider unavailable: ${line:0:110}"
        return
    fi
    line="${line:0:110}"
    case "$rc" in
        4) echo "ONNX Runtime unavailable: $line" ;;
        2) echo "bad input (exit 2): $line" ;;
        3) echo "invalid bundle (exit 3): $line" ;;
        5) echo "inference failed (exit 5): $line" ;;
        6) echo "robot fault (exit 6): $line" ;;
        *) echo "exit $rc: $line" ;;
    esac
}

# check NAME LIMIT_S CMD...: runs CMD with a time limit (within the total budget), shows its
# output indented, and records PASS, FAIL, TIMEOUT or SKIP (budget spent).
check() {
    local name="$1" limit="$2" t0 rc left log note
    shift 2
    section "$name"
    left=$((budget_s - (SECONDS - start_s)))
    if [ "$left" -lt 15 ]; then
        echo "skipped: the time budget (${budget_s} s) is used up"
        record "$name" SKIP 0 "time budget used up"
        return 1
    fi
    [ "$limit" -gt "$left" ] && limit="$left"
    log="$work/logs/$(printf %s "$name" | tr -c 'A-Za-z0-9_.-' '_').log"
    echo "\$ $* (limit ${limit} s)"
    t0=$SECONDS
    timeout --kill-after=10 "$limit" "$@" 2>&1 | tee "$log" | sed -u 's/^/  | /'
    rc=${PIPESTATUS[0]}
    if [ "$rc" -eq 0 ]; then
        record "$name" PASS $((SECONDS - t0)) ""
        echo "-> PASS"
        return 0
    elif [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
        record "$name" TIMEOUT $((SECONDS - t0)) "stopped after ${limit} s"
        echo "-> TIMEOUT after ${limit} s"
    else
        note="$(why "$rc" "$log")"
        record "$name" FAIL $((SECONDS - t0)) "$note"
        echo "-> FAIL: $note"
    fi
    return 1
}

# --- binary, library, python ----------------------------------------------------------------
section "setup"
bin="${MOWAM_RUN:-target/release/mowam-run}"
if [ ! -x "$bin" ]; then
    if [ -n "${MOWAM_RUN:-}" ]; then
        echo "MOWAM_RUN=$MOWAM_RUN is not an executable file" >&2
        exit 2
    fi
    echo "$bin is missing: cargo build --release"
    if ! cargo build --release; then
        echo "cargo build --release failed" >&2
        exit 2
    fi
fi
echo "mowam-run   $bin ($("$bin" --version 2>&1 | head -1))"
# Passed before the command, as for every mowam-run call (the README's search order applies
# when neither --ort-lib nor ORT_DYLIB_PATH is given).
mw=("$bin")
if [ -n "$ort_lib" ]; then
    mw+=(--ort-lib "$ort_lib")
    echo "ONNX RT     --ort-lib $ort_lib"
elif [ -n "${ORT_DYLIB_PATH:-}" ]; then
    echo "ONNX RT     ORT_DYLIB_PATH=$ORT_DYLIB_PATH"
else
    echo "ONNX RT     mowam-run's search order (see doctor)"
fi
py=""
for p in .venv/bin/python python3; do
    if command -v "$p" >/dev/null 2>&1 && "$p" -c 'import numpy' 2>/dev/null; then
        py="$p"
        break
    fi
done
echo "python      ${py:-none with numpy (the infer comparisons will fail)}"
echo "work dir    $work"
echo "engines     $cache (--engine-cache)"
echo "budget      ${budget_s} s"
if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi --query-gpu=index,name,driver_version,compute_cap,memory.total --format=csv 2>&1 |
        sed 's/^/GPU         /'
else
    echo "GPU         no nvidia-smi"
fi
[ -r /etc/nv_tegra_release ] && sed -n '1s/^/L4T         /p' /etc/nv_tegra_release

# --- doctor -----------------------------------------------------------------------------------
check "doctor" 180 "${mw[@]}" doctor
doctor_log="$work/logs/doctor.log"
for p in cpu cuda tensorrt; do
    name="doctor: $p probe"
    row="$(grep -E "^$p " "$doctor_log" 2>/dev/null | head -1)"
    section "$name"
    echo "${row:-(no $p row in the doctor report)}"
    if [ "$(result_of doctor)" != PASS ]; then
        record "$name" SKIP 0 "doctor did not finish"
        echo "-> SKIP: doctor did not finish"
    elif [[ "$row" == *" yes (profiled: "* ]]; then
        record "$name" PASS 0 ""
        echo "-> PASS"
    else
        note="${row#"$p"}"
        note="$(echo "$note" | sed -E 's/^ +(yes|no) +(no: )?//' | cut -c1-120)"
        [[ "$note" == *"built without"* ]] && note="provider unavailable: $note"
        record "$name" FAIL 0 "${note:-no $p row}"
        echo "-> FAIL"
    fi
done

# --- CPU baselines ----------------------------------------------------------------------------
check "cpu run tiny" 90 "${mw[@]}" --provider cpu run --model "$tiny" --duration 3 --quiet
check "cpu profile tiny" 120 "${mw[@]}" --provider cpu profile --model "$tiny" -k 1,4,8 --iters 10
check "cpu run mini (fast)" 180 "${mw[@]}" --provider cpu run --model "$mini" --fast \
    --episodes 2 --duration 3 --quiet
check "cpu infer tiny" 60 "${mw[@]}" --provider cpu infer --model "$tiny" --obs "$obs" \
    --noise "$noise" --instruction "$instruction" --out "$work/out/cpu.npz"

# One chunk against the CPU's: details on stderr, the one-line verdict on stdout.
cat >"$work/compare.py" <<'EOF'
import sys
import numpy as np

cpu, gpu, atol = np.load(sys.argv[1]), np.load(sys.argv[2]), float(sys.argv[3])


def maxdiff(key):
    return float(np.abs(cpu[key].astype(np.float64) - gpu[key].astype(np.float64)).max())


for key in ("action", "candidates_action", "motion", "scores"):
    if key in cpu.files and key in gpu.files:
        print(f"  {key:<18} max |diff| {maxdiff(key):.3g}"
              f"  (cpu max |value| {np.abs(cpu[key]).max():.3g})", file=sys.stderr)
fmt = lambda a: "[" + ", ".join(f"{v:.4f}" for v in np.ravel(a)) + "]"
print(f"  scores cpu {fmt(cpu['scores'])}  gpu {fmt(gpu['scores'])}", file=sys.stderr)
scores = np.sort(cpu["scores"].ravel())[::-1]
margin = float(scores[0] - scores[1]) if scores.size > 1 else float("inf")
same = int(cpu["chosen"]) == int(gpu["chosen"])
diff = maxdiff("action")
both = "candidates_action" in cpu.files and "candidates_action" in gpu.files
cand = maxdiff("candidates_action") if both else diff
print(f"actions max |diff| {diff:.3g} (all candidates {cand:.3g}), chosen cpu {int(cpu['chosen'])} "
      f"{'=' if same else '!='} gpu {int(gpu['chosen'])} (cpu score margin {margin:.3g})")
# The chunks pass when every candidate's actions agree within atol and the same one is chosen.
sys.exit(0 if same and cand <= atol else 1)
EOF

# compare NAME PROVIDER: one chunk on PROVIDER against the CPU's.
compare() {
    local name="$1" p="$2" t0 rc note
    section "$name"
    if [ "$(result_of "cpu infer tiny")" != PASS ] || [ "$(result_of "$p infer tiny")" != PASS ]; then
        echo "skipped: needs both the cpu and the $p infer chunk"
        record "$name" SKIP 0 "no $p chunk to compare"
        return
    fi
    if [ -z "$py" ]; then
        record "$name" FAIL 0 "no python with numpy"
        echo "-> FAIL: no python with numpy"
        return
    fi
    t0=$SECONDS
    note="$("$py" "$work/compare.py" "$work/out/cpu.npz" "$work/out/$p.npz" "$atol")"
    rc=$?
    echo "$note"
    if [ "$rc" -eq 0 ]; then
        record "$name" PASS $((SECONDS - t0)) "$note"
        echo "-> PASS"
    else
        record "$name" FAIL $((SECONDS - t0)) "${note:-comparison failed} (atol $atol)"
        echo "-> FAIL (atol $atol)"
    fi
}

# --- CUDA ---------------------------------------------------------------------------------------
check "cuda run tiny" 90 "${mw[@]}" --provider cuda run --model "$tiny" --duration 3 --quiet
check "cuda run mini (fast)" 180 "${mw[@]}" --provider cuda run --model "$mini" --fast \
    --episodes 2 --duration 3 --quiet
check "cuda infer tiny" 60 "${mw[@]}" --provider cuda infer --model "$tiny" --obs "$obs" \
    --noise "$noise" --instruction "$instruction" --out "$work/out/cuda.npz"
compare "cuda vs cpu chunk" cuda

# --- TensorRT -----------------------------------------------------------------------------------
trt=("${mw[@]}" --provider tensorrt --engine-cache "$cache")
check "tensorrt engines build tiny" 240 "${trt[@]}" engines build --model "$tiny" --candidates-max 8
check "tensorrt engines build mini" 240 "${trt[@]}" engines build --model "$mini" --candidates-max 8

section "engine cache files"
echo "$cache:"
if [ -n "$(find "$cache" -type f -print -quit 2>/dev/null)" ]; then
    find "$cache" -type f -printf '  %P  (%s bytes)\n' | sort
else
    echo "  (empty)"
fi
n_engines="$(find "$cache" -type f -name '*.engine' 2>/dev/null | wc -l)"
if [ "$(result_of "tensorrt engines build tiny")" != PASS ] &&
    [ "$(result_of "tensorrt engines build mini")" != PASS ]; then
    record "engine cache files" SKIP 0 "no engines were built"
    echo "-> SKIP: no engines were built"
elif [ "$n_engines" -gt 0 ]; then
    record "engine cache files" PASS 0 "$n_engines .engine files"
    echo "-> PASS: $n_engines .engine files"
else
    record "engine cache files" FAIL 0 "engines build passed but no .engine file is in $cache"
    echo "-> FAIL: no .engine file"
fi

check "tensorrt run tiny" 90 "${trt[@]}" run --model "$tiny" --duration 3 --quiet
check "tensorrt run mini (fast)" 180 "${trt[@]}" run --model "$mini" --fast --episodes 2 \
    --duration 3 --quiet
check "tensorrt profile tiny" 120 "${trt[@]}" profile --model "$tiny" -k 1,4,8 --iters 10
check "tensorrt infer tiny" 60 "${trt[@]}" infer --model "$tiny" --obs "$obs" \
    --noise "$noise" --instruction "$instruction" --out "$work/out/tensorrt.npz"
compare "tensorrt vs cpu chunk" tensorrt

trap - INT TERM
summary
