#!/usr/bin/env bash
# grpo_snr.py's lever sweep on one GPU: each variant records batches for SLOT_S seconds, then every run is
# analysed there (the batch files stay on the device; the table and JSON come back under $OUT).
#   SLOT_S=85 bash benchmarks/snr_gpu.sh                                  # per-rollout gradients, 4 variants
#   SLOT_S=120 PER_BATCH=1 VARIANTS="base sde3" bash benchmarks/snr_gpu.sh  # per-batch levers, more batches
set -u
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
SLOT_S=${SLOT_S:-100}
VARIANTS=${VARIANTS:-base sde3 g8 eta05}
EXTRA=""
[ "${PER_BATCH:-0}" = 1 ] && EXTRA="--per-batch"
D=/tmp/snr_gpu
python -c "import torch, lightning; print(torch.__version__, lightning.__version__, torch.cuda.get_device_name())" || exit 1
declare -A ARGS=([base]="" [sde3]="--sde-steps 3" [g8]="--group-size 8" [eta05]="--eta 0.5" [sde3g8]="--sde-steps 3 --group-size 8")
dirs=()
for name in $VARIANTS; do
  # shellcheck disable=SC2086
  timeout "$SLOT_S" python benchmarks/grpo_snr.py record --device cuda --out "$D/$name" --batches 2000 $EXTRA ${ARGS[$name]} 2>&1 | tail -2
  dirs+=("$D/$name")
done
python benchmarks/grpo_snr.py analyse "${dirs[@]}" --json "$OUT/grpo_snr_cuda.json" 2>&1 | tee "$OUT/grpo_snr_cuda.md"
