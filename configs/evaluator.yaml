# TinyGeometryNet, the embedded 3D evaluator (issue 7), trained on the synthetic world's exact depth
# and poses:
#   python -m rlwg.fit --config configs/evaluator.yaml
# writes runs/evaluator/weights/tiny_geometry.safetensors + .json (export_dir follows
# --trainer.default_root_dir; --model.init_args.export_dir DIR puts them elsewhere). A run never writes
# into the package: shipping new weights is a deliberate step, copying the two files over
# rlwg/weights/tiny_geometry.* of a clone (after `python -m rlwg.evaluator_report` on them) and committing.
# The shipped weights (session 4) are this config run for 7 min 15 s with the LR cosine over 425 s, on
# one NVIDIA H200 beside an SFT run: benchmarks/gpu/evaluator_job.sh, started by
#   VARIANTS=B EVALUATOR=1 SFT_TIME=00:00:05:45 RENDER_S=75 bash benchmarks/gpu/train_defaults.sh
# i.e. this file with --trainer.max_time 00:00:07:15 --model.init_args.schedule_seconds 425
# (1122 steps, 125664 clip-samples, 19413 fresh clips: 2244 loader + 17169 GPU-rendered).
# Fresh clips per step: 2 from the 6 CPU render workers (indices [0, 500000) of each regime's train
# split) plus up to 16 rendered on the GPU by 2 background threads (indices [500000, 1000000), their
# scenes built by 2 forked processes); the rest of the 112-clip batch comes from a 24000-clip GPU
# replay buffer. Validation is off: the acceptance figures come from `python -m rlwg.evaluator_report`
# on the exported weights (benchmarks/results/evaluator_session4_report.{json,md}).
# See benchmarks/results/evaluators.md for the figures of each run.
# Continuing from exported weights instead of training from scratch (a GPU call is at most 10
# minutes, so training accumulates across calls): --model.init_args.init_weights tiny_geometry (the
# shipped weights) or PATH/NAME.safetensors of an earlier export; `net` stays unset (the export's
# architecture is taken). When continuing, a lower peak lr and a short warm-up are usually right:
# --model.init_args.lr 5e-4 --model.init_args.warmup_steps 50 (the cosine over schedule_seconds runs
# again from the top; the optimizer state starts afresh). The export's json then records
# `init_weights` (source, path, sha256, the totals it started from) and `cumulative` (trained_steps,
# train_seconds, clips_seen, runs over the chain). benchmarks/gpu/evaluator_job.sh: EV_INIT, EV_LR,
# EV_WARMUP.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_time: "00:00:07:45"
  max_epochs: -1
  limit_val_batches: 0
  num_sanity_val_steps: 0
  log_every_n_steps: 50
  enable_checkpointing: false
  gradient_clip_val: 1.0
  default_root_dir: runs/evaluator
  callbacks:
    # a bar of the steps (bounded by max_time: a count and its rate) from the first step, a line every
    # 50 steps; on the CPU the first step waits for the render workers' first clips
    - class_path: rlwg.training.callbacks.IterationProgressBar
      init_args:
        every_n: 50
        line_metrics: {loss: train/loss, lr: train/lr}
model:
  class_path: rlwg.training.evaluator.EvaluatorModule
  init_args:
    schedule_seconds: 455
    depth_loss: split
    w_clip_scale: 1.0
    w_frame_scale: 1.0
    w_temporal: 2.0
    replay_size: 24000
    batch_total: 112
    render_threads: 2
    render_builders: 2
    render_per_step: 16
    render_queue: 256
    export_dir: ${trainer.default_root_dir}/weights
    print_every: 250
    init_weights: null  # scratch; tiny_geometry or PATH.safetensors continues an export (see above)
data:
  class_path: rlwg.data.synthetic.EvaluatorDataModule
  init_args:
    regimes: [seen, unseen]
    num_train: 500000
    num_val: 32
    batch_size: 2
    num_workers: 6
