#!/usr/bin/env bash
# The grounding experiment of issue 9 shrunk to this project's 2-core CPU VM (no GPU): GRPO from the
# shipped SFT model with the three reward sets of the paper's Table 1, one after the other with the same
# number of iterations, then `python -m rlwg.evaluate` of SFT, the three policies, copy-x0 and the
# oracle in the seen / counterfactual / unseen regimes. The GPU version is benchmarks/gpu/grounding.sh.
#   bash benchmarks/cpu_grounding.sh            # ~41 min on the 2-core VM (36 min measured with NUM_SEQ=6, +5 for 16)
# ITERS, NUM_SEQ, ROLLOUTS, R (the output folder) shrink or move it.
set -eu
PY=${PY:-python}
R=${R:-runs/grounding_cpu}
ITERS=${ITERS:-24}
NUM_SEQ=${NUM_SEQ:-16}
ROLLOUTS=${ROLLOUTS:-2}
mkdir -p $R
T0=$(date +%s)
for spec in "tr:[trans, rot]" "trd:[trans, rot, dtri]" "trdv:[trans, rot, dtri, video]"; do
  name=${spec%%:*}; rewards=${spec#*:}
  # CPU sizes (configs/grpo.yaml's): G = 4, 10 SDE steps of which the 3 noisiest are trained, lr 2.5e-5,
  # unreadable rollouts of a mixed group penalised; 2 contexts per iteration out of 16
  $PY -m rlwg.fit --config configs/grounding.yaml --trainer.accelerator cpu --trainer.precision 32-true \
    --trainer.max_steps $ITERS --trainer.max_time 00:02:00:00 --model.init_args.rewards "$rewards" \
    --model.init_args.group_size 4 --model.init_args.sampler.num_steps 10 --model.init_args.update.timestep_fraction 0.3 \
    --model.init_args.update.lr 2.5e-5 --model.init_args.advantage.unreadable_weight 2.0 \
    --model.init_args.export_path $R/$name --trainer.logger.init_args.save_dir $R \
    --trainer.logger.init_args.name $name --trainer.default_root_dir $R/$name.run \
    --data.init_args.num_train 16 --data.init_args.batch_size 2 --data.init_args.num_workers 1 \
    --data.init_args.cache_dir runs/cache > $R/grpo_$name.log 2>&1
  echo "[cpu_grounding] $name done after $(( $(date +%s) - T0 )) s" | tee -a $R/times.txt
done
$PY -m rlwg.evaluate --checkpoints sft=sft_default tr=$R/tr.safetensors trd=$R/trd.safetensors \
  trdv=$R/trdv.safetensors copy-x0 oracle --regimes seen counterfactual unseen \
  --num-sequences $NUM_SEQ --rollouts $ROLLOUTS --steps 10 --batch-size 4 \
  --train-logs tr=$R/tr/version_0/metrics.csv trd=$R/trd/version_0/metrics.csv trdv=$R/trdv/version_0/metrics.csv \
  --num-exhibits 1 --no-progress --out $R/eval > $R/evaluate.log 2>&1
echo "[cpu_grounding] evaluation done after $(( $(date +%s) - T0 )) s" | tee -a $R/times.txt
cat $R/eval/table1.md $R/eval/table2.md
