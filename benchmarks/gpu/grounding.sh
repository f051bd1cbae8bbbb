#!/usr/bin/env bash
# The grounding experiment of issue 9: GRPO from the shipped SFT model with the three reward sets of the
# paper's Table 1, side by side on one GPU with the same budget (configs/grounding.yaml), then
# `python -m rlwg.evaluate` of SFT and the three policies (plus copy-x0 and the oracle) in the seen /
# counterfactual / unseen regimes. Run from the repo root on the device machine with $OUT set; the
# lightning/jsonargparse wheels travel in .whl/.
#   bash benchmarks/gpu/grounding.sh            # one call (about 9 minutes wall): GRPO for GRPO_TIME, evaluation
# In two calls, for more iterations than one call holds (4.1 s per iteration with the three sets side by
# side on an H100):
#   PART=1 bash benchmarks/gpu/grounding.sh     # GRPO only, ITERS1 iterations (default 75, ~6 min); brings
#                                               # back <set>_fp16.safetensors x 3 and part1.tgz (their .json,
#                                               # <set>_metrics.csv, logs/)
#   PART=2 bash benchmarks/gpu/grounding.sh     # continues each set from $PART1_DIR (default .grounding_part1/,
#                                               # call 1's files: the safetensors as they are, part1.tgz
#                                               # unpacked) to ITERS in all (default 150), KL still to
#                                               # sft_default, then the evaluation as in one call (~8.5 min)
# The continued run draws the contexts, noise and trained steps the uninterrupted run would have drawn
# (GRPOModule start_iteration); AdamW's moments restart from zero and the policy restarts from its fp16
# rounding (rlwg/training/grpo.py says what else differs). A CPU smoke run:
#   ACCEL=cpu PREC=32-true DEV=cpu GRPO_TIME=00:00:00:30 NUM_SEQ=1 ROLLOUTS=2 \
#     EXTRA="--model.init_args.group_size 2 --model.init_args.num_steps 2 --data.init_args.num_workers 0" ...
set -u
export PYTHONUNBUFFERED=1 RLWG_DISABLE_EXT=1 PYTHONPATH=/tmp/site:$PWD
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
PART=${PART:-}
case "$PART" in
  "") GRPO_TIME=${GRPO_TIME:-00:00:04:30} ;;
  1) GRPO_TIME=${GRPO_TIME:-00:00:07:30} ;;  # a guard: 75 iterations take ~5 min 10 s
  2) GRPO_TIME=${GRPO_TIME:-00:00:06:00} ;;  # a guard: the evaluation (~2 min) must still fit
  *) echo "PART must be empty, 1 or 2, got '$PART'" >&2; exit 2 ;;
esac
ITERS1=${ITERS1:-75}          # PART=1: iterations of call 1
ITERS=${ITERS:-150}           # PART=2: iterations in all, call 1's included
PART1_DIR=${PART1_DIR:-.grounding_part1}
ACCEL=${ACCEL:-gpu}           # ACCEL=cpu PREC=32-true DEV=cpu ...: a CPU smoke run (see above)
PREC=${PREC:-bf16-mixed}
DEV=${DEV:-cuda}
NUM_SEQ=${NUM_SEQ:-$([ "$PART" = 2 ] && echo 24 || echo 48)}  # PART=2: 24 x 4 rollouts take ~2 min, 48 would not fit
ROLLOUTS=${ROLLOUTS:-4}
EXTRA=${EXTRA:-}
SETS=("tr:[trans, rot]" "trd:[trans, rot, dtri]" "trdv:[trans, rot, dtri, video]")
R=$OUT/grounding
mkdir -p $R $OUT/logs
nvidia-smi --query-gpu=name,memory.total --format=csv > $OUT/logs/gpu.txt 2>&1
T0=$(date +%s)

if [ "$PART" = 2 ]; then
  for spec in "${SETS[@]}"; do
    name=${spec%%:*}
    for f in ${name}_fp16.safetensors ${name}_fp16.json ${name}_metrics.csv; do
      [ -f "$PART1_DIR/$f" ] || { echo "PART=2 needs $PART1_DIR/$f (call 1's files)" >&2; exit 2; }
    done
  done
fi

# the iterations a part-1 policy was trained for (its export's metadata; max_time may have cut call 1)
done_iterations() {
  python3 -c "import json, sys; m = json.load(open(sys.argv[1])); print(m.get('iterations', m['global_step']))" "$1"
}

P=()
for spec in "${SETS[@]}"; do
  name=${spec%%:*}; rewards=${spec#*:}
  ARGS=()
  case "$PART" in
    1) ARGS=(--trainer.max_steps $ITERS1) ;;
    2)
      start=$(done_iterations $PART1_DIR/${name}_fp16.json) || exit 1
      [ "$start" -lt "$ITERS" ] || { echo "$name: call 1 already ran $start >= ITERS=$ITERS iterations" >&2; exit 2; }
      echo "[grounding] $name continues from iteration $start to $ITERS" | tee -a $OUT/logs/times.txt
      ARGS=(--trainer.max_steps $(( ITERS - start )) --model.init_args.world_model $PART1_DIR/${name}_fp16.safetensors
        --model.init_args.reference_model sft_default --model.init_args.start_iteration $start) ;;
  esac
  python3 -m rlwg.fit --config configs/grounding.yaml --trainer.accelerator $ACCEL --trainer.precision $PREC \
    --trainer.max_time $GRPO_TIME --model.init_args.rewards "$rewards" \
    --model.init_args.export_path $R/$name --trainer.logger.init_args.save_dir $R \
    --trainer.logger.init_args.name $name --trainer.default_root_dir $R/$name.run \
    --data.init_args.cache_dir /tmp/cache ${ARGS[@]+"${ARGS[@]}"} $EXTRA > $OUT/logs/grpo_$name.log 2>&1 &
  P+=($!)
done
wait "${P[@]}"
echo "[grounding] GRPO done after $(( $(date +%s) - T0 )) s" | tee -a $OUT/logs/times.txt

# the policies as fp16 (9.9 MB each; the evaluation below reads the fp32 exports), the export's metadata kept
export_fp16() {
  python3 - "$1" <<'PY'
import json, sys
from rlwg.models import load_pretrained, save_pretrained
stem = sys.argv[1]
meta = {k: v for k, v in json.load(open(stem + ".json")).items() if k not in ("architecture", "model_kwargs", "dtype")}
save_pretrained(load_pretrained(stem + ".safetensors"), stem + "_fp16", metadata=meta)
PY
}

if [ "$PART" = 1 ]; then
  # what comes back (at most 8 files of 16 MB): the three fp16 policies as plain files and part1.tgz
  # (their .json, the training logs as <set>_metrics.csv, logs/); PART=2 reads them from $PART1_DIR
  mkdir -p $OUT/part1
  for spec in "${SETS[@]}"; do
    name=${spec%%:*}
    export_fp16 $R/$name || echo "[grounding] $name: no policy exported, see logs/grpo_$name.log"
    mv $R/${name}_fp16.safetensors $OUT/ && mv $R/${name}_fp16.json $OUT/part1/
    cp $R/$name/version_0/metrics.csv $OUT/part1/${name}_metrics.csv
    echo "[grounding] $name: $(done_iterations $OUT/part1/${name}_fp16.json) iterations" | tee -a $OUT/logs/times.txt
  done
  mv $OUT/logs $OUT/part1/logs
  cd $OUT/part1 && tar czf $OUT/part1.tgz * && cd $OUT && rm -rf part1 $R; ls -la $OUT
  exit 0
fi

LOGS=()
for spec in "${SETS[@]}"; do
  name=${spec%%:*}
  log=$R/$name/version_0/metrics.csv
  if [ "$PART" = 2 ]; then
    # one training log per set with continuous steps: call 1's rows, then call 2's shifted by its start
    python3 - $PART1_DIR/${name}_metrics.csv $log $(done_iterations $PART1_DIR/${name}_fp16.json) $R/${name}_metrics.csv <<'PY'
import csv, sys
first, second, offset, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
rows, columns = [], []
for path, shift in ((first, 0), (second, offset)):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns += [c for c in reader.fieldnames if c not in columns]
        for row in reader:
            if row.get("step"):
                row["step"] = str(int(float(row["step"])) + shift)
            rows.append(row)
with open(out, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=columns, restval="")
    writer.writeheader()
    writer.writerows(rows)
print(f"{out}: {len(rows)} rows, steps shifted by {offset} after {first}")
PY
    log=$R/${name}_metrics.csv
  fi
  LOGS+=($name=$log)
done
python3 -m rlwg.evaluate --checkpoints sft=sft_default tr=$R/tr.safetensors trd=$R/trd.safetensors \
  trdv=$R/trdv.safetensors copy-x0 oracle --regimes seen counterfactual unseen \
  --num-sequences $NUM_SEQ --rollouts $ROLLOUTS --steps 20 --batch-size 16 --device $DEV \
  --train-logs "${LOGS[@]}" --num-exhibits 1 --no-progress --out $OUT/eval > $OUT/logs/evaluate.log 2>&1
echo "[grounding] evaluation done after $(( $(date +%s) - T0 )) s" | tee -a $OUT/logs/times.txt
tail -5 $OUT/logs/evaluate.log
cat $OUT/eval/table1.md 2>/dev/null; cat $OUT/eval/table2.md 2>/dev/null
# what comes back (at most 8 files of 16 MB): the policies as fp16, their training logs (after PART=2 the
# merged one of both calls), the evaluation's tables and figures, the logs
for spec in "${SETS[@]}"; do
  name=${spec%%:*}
  export_fp16 $R/$name
  mkdir -p $OUT/$name && mv $R/${name}_fp16.* $OUT/$name/
  if [ "$PART" = 2 ]; then
    mv $R/${name}_metrics.csv $OUT/$name/metrics.csv && mv $R/$name/version_0/metrics.csv $OUT/$name/metrics_part2.csv
  else
    mv $R/$name/version_0/metrics.csv $OUT/$name/
  fi
done
cd $OUT && for d in tr trd trdv logs; do tar czf $d.tgz $d && rm -rf $d; done
tar czf eval_figures.tgz eval/figures && rm -rf eval/figures eval/exhibits && tar czf eval.tgz eval && rm -rf eval
rm -rf $R; ls -la $OUT
