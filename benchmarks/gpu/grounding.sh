#!/usr/bin/env bash
# The grounding experiment of issue 9 in one GPU call (about 9 minutes wall): GRPO from the shipped SFT
# model with the three reward sets of the paper's Table 1, side by side on one GPU with the same budget
# (configs/grounding.yaml), then `python -m rlwg.evaluate` of SFT and the three policies (plus copy-x0
# and the oracle) in the seen / counterfactual / unseen regimes. Run from the repo root on the device
# machine with $OUT set; the lightning/jsonargparse wheels travel in .whl/.
#   bash benchmarks/gpu/grounding.sh
set -u
export PYTHONUNBUFFERED=1 RLWG_DISABLE_EXT=1 PYTHONPATH=/tmp/site:$PWD
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
GRPO_TIME=${GRPO_TIME:-00:00:04:30}
ACCEL=${ACCEL:-gpu}           # ACCEL=cpu PREC=32-true DEV=cpu GRPO_TIME=00:00:00:30 ...: a CPU smoke run
PREC=${PREC:-bf16-mixed}
DEV=${DEV:-cuda}
NUM_SEQ=${NUM_SEQ:-48}
ROLLOUTS=${ROLLOUTS:-4}
EXTRA=${EXTRA:-}
R=$OUT/grounding
mkdir -p $R $OUT/logs
nvidia-smi --query-gpu=name,memory.total --format=csv > $OUT/logs/gpu.txt 2>&1
T0=$(date +%s)
P=()
for spec in "tr:[trans, rot]" "trd:[trans, rot, dtri]" "trdv:[trans, rot, dtri, video]"; do
  name=${spec%%:*}; rewards=${spec#*:}
  python3 -m rlwg.fit --config configs/grounding.yaml --trainer.accelerator $ACCEL --trainer.precision $PREC \
    --trainer.max_time $GRPO_TIME --model.init_args.rewards "$rewards" \
    --model.init_args.export_path $R/$name --trainer.logger.init_args.save_dir $R \
    --trainer.logger.init_args.name $name --trainer.default_root_dir $R/$name.run \
    --data.init_args.cache_dir /tmp/cache $EXTRA > $OUT/logs/grpo_$name.log 2>&1 &
  P+=($!)
done
wait "${P[@]}"
echo "[grounding] GRPO done after $(( $(date +%s) - T0 )) s" | tee $OUT/logs/times.txt
python3 -m rlwg.evaluate --checkpoints sft=sft_default tr=$R/tr.safetensors trd=$R/trd.safetensors \
  trdv=$R/trdv.safetensors copy-x0 oracle --regimes seen counterfactual unseen \
  --num-sequences $NUM_SEQ --rollouts $ROLLOUTS --steps 20 --batch-size 16 --device $DEV \
  --train-logs tr=$R/tr/version_0/metrics.csv trd=$R/trd/version_0/metrics.csv trdv=$R/trdv/version_0/metrics.csv \
  --num-exhibits 1 --no-progress --out $OUT/eval > $OUT/logs/evaluate.log 2>&1
echo "[grounding] evaluation done after $(( $(date +%s) - T0 )) s" | tee -a $OUT/logs/times.txt
tail -5 $OUT/logs/evaluate.log
cat $OUT/eval/table1.md 2>/dev/null; cat $OUT/eval/table2.md 2>/dev/null
# what comes back (at most 8 files of 16 MB): the policies as fp16 (9.9 MB each; the evaluation above
# used the fp32 exports), their training logs, the evaluation's tables and figures, the logs
for name in tr trd trdv; do
  python3 - $R/$name <<'PY'
import json, sys
from rlwg.models import load_pretrained, save_pretrained
stem = sys.argv[1]
meta = {k: v for k, v in json.load(open(stem + ".json")).items() if k not in ("architecture", "model_kwargs", "dtype")}
save_pretrained(load_pretrained(stem + ".safetensors"), stem + "_fp16", metadata=meta)
PY
  mkdir -p $OUT/$name && mv $R/${name}_fp16.* $R/$name/version_0/metrics.csv $OUT/$name/
done
cd $OUT && for d in tr trd trdv logs; do tar czf $d.tgz $d && rm -rf $d; done
tar czf eval_figures.tgz eval/figures && rm -rf eval/figures eval/exhibits && tar czf eval.tgz eval && rm -rf eval
rm -rf $R; ls -la $OUT
