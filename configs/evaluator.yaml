# TinyGeometryNet, the embedded 3D evaluator (issue 7), trained on the synthetic world's exact depth
# and poses. The shipped rlwg/weights/tiny_geometry.* come from this file on one H100:
#   python -m rlwg.fit --config configs/evaluator.yaml
# (a 3.75-minute, time-bounded run; see benchmarks/results/evaluators.md for the figures).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_time: "00:00:03:45"
  max_epochs: -1
  val_check_interval: 1000
  check_val_every_n_epoch: null
  limit_val_batches: 2
  num_sanity_val_steps: 0
  log_every_n_steps: 50
  enable_checkpointing: false
  enable_progress_bar: false
  gradient_clip_val: 1.0
model:
  class_path: rlwg.training.evaluator.EvaluatorModule
  init_args:
    schedule_seconds: 215
    replay_size: 16000
    replay_batch: 96
    export_dir: rlwg/weights
    print_every: 250
data:
  class_path: rlwg.training.evaluator.EvaluatorDataModule
  init_args:
    regimes: [seen, unseen]
    num_train: 1000000
    num_val: 32
    batch_size: 16
    num_workers: 14
