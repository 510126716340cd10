#!/usr/bin/env bash
# Train the shipped models (resumable: run it again after an interruption).
# Usage: scripts/train.sh e1|e2|e3 wavenet|wavenet-paper|cnn [extra train flags]
#   e1: open-loop PRBS windows (the paper's Table II); e2: closed-loop windows (the run-time tuner);
#   e3: closed-loop windows of the real-car family (speed-aware networks that also estimate the plant).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
Y=.venv/bin/yaw-retuner
usage() { echo "usage: $0 e1|e2|e3 wavenet|wavenet-paper|cnn [train flags]" >&2; exit 2; }
[ $# -ge 2 ] || usage
exp="$1"; which="$2"; shift 2
case "$exp" in
  e1) seed=1 ;;
  e2) seed=11 ;;
  e3) seed=21 ;;
  *) usage ;;
esac
mkdir -p data models
data="data/${exp}_train.npz"
[ -f "$data" ] || $Y dataset --experiment "$exp" --scenarios 40000 --seed "$seed" --out "$data"
# bf16 only where the CPU computes it natively (emulated, it was 2-4x slower than fp32 on an AVX-512F CPU).
prec=fp32
grep -qwE 'avx512_bf16|amx_bf16' /proc/cpuinfo 2>/dev/null && prec=bf16
case "$which" in
  wavenet-paper) out="models/${exp}_wavenet_paper.pt"; args=(--arch wavenet --channels 4 --readout last) ;;
  wavenet)       out="models/${exp}_wavenet.pt"; args=(--arch wavenet --channels 12 --two-channel --readout mean --fresh-windows) ;;
  cnn)           out="models/${exp}_cnn.pt"; args=(--arch cnn)
                 # E2: the mean readout, fresh windows, 80 epochs (bf16 where the CPU has it)
                 [ "$exp" = e2 ] && args+=(--readout mean --fresh-windows --epochs 80 --precision "$prec") ;;
  *) usage ;;
esac
# E3: the window's measured speed as a constant input channel (measured against FiLM: README), log ki as the second gain, the plant as auxiliary outputs,
# fresh windows every epoch.
[ "$exp" = e3 ] && args+=(--speed-input channel --target ki --aux --fresh-windows --precision "$prec")
[ "$exp" = e3 ] && [ "$which" = cnn ] && args+=(--readout mean --epochs 80)
resume=(--force)                       # no checkpoint: start over (replaces a shipped model)
[ -f "$out.ckpt" ] && resume=(--resume)
exec $Y train "${args[@]}" --data "$data" --out "$out" --seed 0 "${resume[@]}" "$@"
