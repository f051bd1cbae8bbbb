#!/usr/bin/env bash
# TinyGeometryNet training (configs/evaluator.yaml) and its report into one directory ($1), as run by
# benchmarks/gpu/train_defaults.sh beside the SFT runs, or alone. EV_TIME / EV_SCHEDULE_S shorten it.
# Continuing from exported weights (each GPU call is at most 10 minutes, so training accumulates
# across calls): EV_INIT=tiny_geometry (the shipped weights) or EV_INIT=path/to/NAME.safetensors;
# empty (default) trains from scratch. When continuing, a lower peak lr and a short warm-up are
# usually right: EV_LR=5e-4 EV_WARMUP=50 (both default to the config's values: lr 1e-3, 300 steps).
# The export's json records init_weights and the cumulative steps / seconds / clips over the chain.
#   EV_INIT=tiny_geometry EV_LR=5e-4 EV_WARMUP=50 bash benchmarks/gpu/evaluator_job.sh $OUT/ev
# EV_ARGS: further rlwg.fit overrides; EV_NUM / EV_WORKERS: the report's clips per regime / workers.
# CPU smoke run (seconds):
#   EV_TIME=00:00:00:20 EV_SCHEDULE_S=20 EV_NUM=2 EV_WORKERS=0 EV_ARGS="--trainer.accelerator cpu
#   --trainer.precision 32-true --model.init_args.clips.render_threads 0 --model.init_args.clips.replay_size 64
#   --model.init_args.clips.batch_total 4 --model.init_args.print_every 2 --data.init_args.num_workers 1"
#   EV_INIT=tiny_geometry bash benchmarks/gpu/evaluator_job.sh /tmp/ev_smoke
EV=$1 && mkdir -p $EV
EV_TIME=${EV_TIME:-00:00:07:15}
EV_SCHEDULE_S=${EV_SCHEDULE_S:-425}
EV_NUM=${EV_NUM:-32}
EV_WORKERS=${EV_WORKERS:-8}
INIT=()
[ -n "${EV_INIT:-}" ] && INIT+=(--model.init_args.init_weights "$EV_INIT")
[ -n "${EV_LR:-}" ] && INIT+=(--model.init_args.optimizer.lr "$EV_LR")
[ -n "${EV_WARMUP:-}" ] && INIT+=(--model.init_args.schedule.warmup_steps "$EV_WARMUP")
# shellcheck disable=SC2086  # EV_ARGS is split into its words on purpose
python3 -m rlwg.fit --config configs/evaluator.yaml --model.init_args.export_path $EV/tiny_geometry \
  --trainer.max_time $EV_TIME --model.init_args.schedule.seconds $EV_SCHEDULE_S "${INIT[@]}" ${EV_ARGS:-} \
  > $EV/fit.log 2>&1
python3 -m rlwg.evaluator_report --weights $EV/tiny_geometry --num $EV_NUM --workers $EV_WORKERS \
  --compare-network --out $EV/report.json --markdown $EV/report.md >> $EV/fit.log 2>&1
grep -E "^step|exported|failed|Error|clips in|valid fraction" $EV/fit.log | tail -n 30
python3 -c "import json, sys; m = json.load(open(sys.argv[1])); print('init_weights', m.get('init_weights')); \
print('cumulative', m.get('cumulative'))" $EV/tiny_geometry.json
