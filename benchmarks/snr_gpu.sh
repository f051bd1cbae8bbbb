#!/usr/bin/env bash
# grpo_snr.py's lever sweep on one GPU: each variant records batches for SLOT_S seconds, then every run is
# analysed there (the batch files stay on the device; the table and JSON come back under $OUT).
set -u
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
SLOT_S=${SLOT_S:-100}
D=/tmp/snr_gpu
python -c "import torch, lightning; print(torch.__version__, lightning.__version__, torch.cuda.get_device_name())" || exit 1
run() { name=$1; shift; timeout "$SLOT_S" python benchmarks/grpo_snr.py record --device cuda --out "$D/$name" --batches 400 "$@" 2>&1 | tail -2; }
run base
run sde3 --sde-steps 3
run g8 --group-size 8
run eta05 --eta 0.5
python benchmarks/grpo_snr.py analyse "$D"/base "$D"/sde3 "$D"/g8 "$D"/eta05 --truth --json "$OUT/grpo_snr_cuda.json" 2>&1 | tee "$OUT/grpo_snr_cuda.md"
