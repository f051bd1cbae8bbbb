# GRPO post-training (GrndCtrl) on the embedded default, the README's main command:
#   python -m rlwg.fit --config configs/grpo.yaml
# The shipped SFT world model (ActionDiT_CPU, pixel space), the shipped TinyGeometryNet, the
# weight-free video proxy, rewards T + R + DTRI + V; sized for 2 CPU cores.
# It ends by printing T, R, V, DTRI of SFT, this run (and a shipped grpo_default) on held-out `seen` and `counterfactual`
# sequences, and where the checkpoints and logs (CSV, TensorBoard) went.
# Defaults live in rlwg.training.grpo.GRPOModule (paper: AdamW 1e-4 / 0.1 / (0.9, 0.99) / 1e-8,
# constant LR, first 60 % of the steps trained); this file only says what differs on the CPU.
# It is a smoke run of the whole pipeline, not a demonstration of learning: 16 rollouts per iteration
# give the policy gradient no consistent direction, so its before/after figures are noise; a
# measurable gain needs several hundred rollouts per update (configs/grounding.yaml).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  # 16 iterations of all 4 training contexts (16 rollouts each, about 30 s an iteration on 2 cores);
  # max_time is only a guard: a run it cuts short loses the paired last iterations (noise_period below)
  max_steps: 16
  max_time: "00:00:12:00"
  log_every_n_steps: 1
  val_check_interval: 8
  check_val_every_n_epoch: null
  limit_val_batches: 1
  num_sanity_val_steps: 0
  enable_model_summary: false
  # every output goes under default_root_dir (--trainer.default_root_dir DIR moves them all); a rerun
  # into the same folder replaces checkpoints/last.ckpt (the README's resume path), with a warning
  default_root_dir: runs/grpo
  enable_progress_bar: true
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
        enable_version_counter: false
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
    rewards: [trans, rot, dtri, video]
    group_size: 4
    sampler:
      num_steps: 10
      # iterations 14 and 15 replay the contexts and noise of 0 and 1: the first-versus-last 2 iterations'
      # summed reward is a paired comparison (same contexts, same noise), not two independent draws;
      # with another max_steps set it to max_steps - 2, or null for fresh noise throughout
      noise_period: 14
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
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    regime: seen
    # every iteration is one pass over the same 4 training contexts (one group of G each)
    num_train: 4
    num_val: 4
    num_eval: 4
    batch_size: 4
