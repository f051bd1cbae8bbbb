#!/usr/bin/env bash
# TinyGeometryNet training (configs/evaluator.yaml) and its report into one directory ($1), as run by
# benchmarks/gpu/train_defaults.sh beside the SFT runs. EV_TIME / EV_SCHEDULE_S shorten it.
EV=$1 && mkdir -p $EV
EV_TIME=${EV_TIME:-00:00:07:15}
EV_SCHEDULE_S=${EV_SCHEDULE_S:-425}
python3 -m rlwg.fit --config configs/evaluator.yaml --model.init_args.export_dir $EV \
  --trainer.max_time $EV_TIME --model.init_args.schedule_seconds $EV_SCHEDULE_S > $EV/fit.log 2>&1
python3 -m rlwg.evaluators.report --weights $EV/tiny_geometry --num 32 --workers 8 --compare-network \
  --out $EV/report.json --markdown $EV/report.md >> $EV/fit.log 2>&1
grep -E "^step|exported|failed|Error|clips in|valid fraction" $EV/fit.log | tail -n 30
