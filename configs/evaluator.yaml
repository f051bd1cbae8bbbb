# TinyGeometryNet, the embedded 3D evaluator, trained on the synthetic world's exact depth and poses.
# A GPU job (bf16, clips rendered on the GPU beside the CPU render workers, a replay buffer); it also
# runs on the CPU at small settings (fewer render workers and threads, a smaller batch, a shorter max_time):
#   python -m rlwg.fit --config configs/evaluator.yaml
# writes runs/evaluator/weights/tiny_geometry.safetensors + .json (export_path follows
# --trainer.default_root_dir; --model.init_args.export_path DIR/NAME puts them elsewhere). A run never writes
# into the package: shipping new weights is a deliberate step, copying the two files over
# rlwg/weights/tiny_geometry.* of a clone (after `python -m rlwg.evaluator_report` on them) and committing.
# Each step's batch of 112 clips: fresh clips from the CPU render workers (indices [0, 500000) of each
# regime's train split), up to 16 rendered on the GPU by background threads (indices [500000, 1000000)),
# the rest from the replay buffer. Validation is off: `python -m rlwg.evaluator_report` scores the export.
# Continuing from exported weights instead of training from scratch: --model.init_args.init_weights
# tiny_geometry (the shipped weights) or PATH/NAME.safetensors of an earlier export; `net` stays unset
# (the export's architecture is taken). When continuing, a lower peak lr and a short warm-up are usually
# right: --model.init_args.optimizer.lr 5e-4 --model.init_args.schedule.warmup_steps 50 (the cosine over
# schedule.seconds runs again from the top; the optimizer state starts afresh). The export's json then records
# `init_weights` (source, path, sha256, the totals it started from) and `cumulative` (trained_steps,
# train_seconds, clips_seen, runs over the chain).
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
    schedule:
      seconds: 455
    loss:
      depth_form: split
      w_clip_scale: 1.0
      w_frame_scale: 1.0
      w_temporal: 2.0
    clips:
      replay_size: 24000
      batch_total: 112
      render_threads: 2
      render_builders: 2
      render_per_step: 16
      render_queue: 256
    export_path: ${trainer.default_root_dir}/weights/tiny_geometry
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
