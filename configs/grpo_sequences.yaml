# GRPO post-training (GrndCtrl) on real navigation data: configs/grpo.yaml with the synthetic world
# replaced by sequence folders from `python -m rlwg.convert` (docs/guide.md, "Your own data"):
#   python -m rlwg.fit --config configs/grpo_sequences.yaml --data.init_args.root data/coda \
#       --model.init_args.world_model runs/sft_sequences/export.safetensors
# The before -> after table scores held-out windows (split "eval") as seen and their mirrored actions
# as counterfactual; real data has no depth, which only the oracle evaluator would read.
# Sized for 2 CPU cores like configs/grpo.yaml (a smoke run, not a demonstration of learning).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  # 20 iterations of all 4 training contexts (16 rollouts each); max_time is only a guard: a run it
  # cuts short loses the paired last iterations (noise_period below)
  max_steps: 20
  max_time: "00:00:12:00"
  log_every_n_steps: 1
  val_check_interval: 10
  check_val_every_n_epoch: null
  limit_val_batches: 1
  num_sanity_val_steps: 0
  enable_model_summary: false
  default_root_dir: runs/grpo_sequences
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: ${trainer.default_root_dir}
        name: csv
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args:
        save_dir: ${trainer.default_root_dir}
        name: tensorboard
  callbacks:
    # one bar over the max_steps iterations with the reward and KL, and a line per iteration's phases
    - class_path: rlwg.training.callbacks.IterationProgressBar
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${trainer.default_root_dir}/checkpoints
        filename: "grpo-{step}"
        monitor: val/reward
        mode: max
        save_last: true
    - class_path: rlwg.training.callbacks.CollapseGuard
      init_args:
        # an SFT model's rollouts may fail the evaluator's check already; the limit is on the
        # 5-iteration mean
        max_invalid_ratio: 0.95
        patience: 3
        save_every_n: 10
    - class_path: rlwg.training.callbacks.RolloutStrip
      init_args:
        every_n: 10
    - class_path: rlwg.training.callbacks.BeforeAfterTable
      init_args:
        num_sequences: 4
model:
  class_path: rlwg.training.grpo.GRPOModule
  init_args:
    world_model: sft_default
    geometry_evaluator: tiny_geometry
    video_evaluator:
      class_path: rlwg.evaluators.proxy_video.ProxyVideoQuality
    # on data without metric scale (converted videos: meta.json "metric_scale": false) compare T after a
    # least-squares scale alignment, as rlwg.evaluate does there:
    #   --model.init_args.rewards '[{name: trans, scale: lstsq}, rot, dtri, video]'
    rewards: [trans, rot, dtri, video]
    group_size: 4
    sampler:
      num_steps: 10
      # iterations 18 and 19 replay the contexts and noise of 0 and 1: the first-versus-last 10 % of the
      # summed reward is a paired comparison (same contexts, same noise), not two independent draws;
      # with another max_steps set it to max_steps - round(0.1 max_steps), or null for fresh noise throughout
      noise_period: 18
    advantage:
      # an unreadable rollout of a mixed group gets a negative advantage instead of none, so the policy is
      # not free to drift into videos the evaluator cannot read (rlwg.rewards.advantage)
      unreadable_weight: 2.0
    update:
      # the 3 noisiest of the 10 steps (the paper trains 60 %; 30 % halves the update's cost here)
      timestep_fraction: 0.3
      # below the paper's 1e-4, for 16 rollouts per iteration (benchmarks/results/grpo.md says why)
      lr: 2.5e-5
    val_group_size: 2
data:
  class_path: rlwg.data.SequenceDataModule
  init_args:
    root: data/sequences
    height: 64
    width: 64
    # every iteration is one pass over the same 4 training windows (one group of G each)
    num_train: 4
    num_val: 4
    num_eval: 4
    batch_size: 4
