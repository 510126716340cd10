#!/usr/bin/env bash
# Train the shipped E1 models (resumable: run it again after an interruption).
# Usage: scripts/train-e1.sh wavenet|wavenet-paper|cnn [extra train flags]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
Y=.venv/bin/yaw-retuner
mkdir -p data models
[ -f data/e1_train.npz ] || $Y dataset --experiment e1 --scenarios 40000 --seed 1 --out data/e1_train.npz
which="$1"; shift
case "$which" in
  wavenet-paper) out=models/e1_wavenet_paper.pt; args=(--arch wavenet --channels 4 --readout last) ;;
  wavenet)       out=models/e1_wavenet.pt; args=(--arch wavenet --channels 12 --two-channel --readout mean --fresh-windows) ;;
  cnn)           out=models/e1_cnn.pt; args=(--arch cnn) ;;
  *) echo "usage: $0 wavenet|wavenet-paper|cnn [train flags]" >&2; exit 2 ;;
esac
resume=(--force)                       # no checkpoint: start over (replaces a shipped model)
[ -f "$out.ckpt" ] && resume=(--resume)
exec $Y train "${args[@]}" --data data/e1_train.npz --out "$out" --seed 0 "${resume[@]}" "$@"
