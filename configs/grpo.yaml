# GRPO post-training (GrndCtrl) on the embedded default, the README's main command:
#   python -m rlwg.fit --config configs/grpo.yaml
# The shipped SFT world model (ActionDiT_CPU, pixel space), the shipped TinyGeometryNet, the
# weight-free video proxy, rewards T + R + DTRI + V; sized for 2 CPU cores (at most 10 minutes).
# It ends by printing T, R, V, DTRI before -> after on held-out `seen` and `counterfactual`
# sequences, and where the checkpoints and logs (CSV, TensorBoard) went.
# Defaults live in rlwg.training.grpo.GRPOModule (paper: AdamW 1e-4 / 0.1 / (0.9, 0.99) / 1e-8,
# constant LR, first 60 % of the steps trained); this file only says what differs on the CPU.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 40
  max_time: "00:00:07:30"
  log_every_n_steps: 1
  val_check_interval: 20
  check_val_every_n_epoch: null
  limit_val_batches: 1
  num_sanity_val_steps: 0
  enable_model_summary: false
  default_root_dir: runs/grpo
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/grpo
        name: csv
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args:
        save_dir: runs/grpo
        name: tensorboard
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/grpo/checkpoints
        filename: "grpo-{step}"
        monitor: val/reward
        mode: max
        save_last: true
    - class_path: rlwg.training.callbacks.CollapseGuard
      init_args:
        # the small SFT model's rollouts often fail the evaluator's check already (about half)
        max_invalid_ratio: 0.95
        patience: 3
        save_every_n: 20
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
    num_steps: 10
    # below the paper's 1e-4: with one context per iteration the first AdamW steps move this small
    # model far (at 2e-4, three iterations turned every held-out rollout's reading around)
    lr: 5.0e-5
    val_group_size: 2
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    regime: seen
    # 4 training contexts, 10 passes: the first and the last 10 % of iterations see the same contexts
    num_train: 4
    num_val: 4
    num_eval: 4
    batch_size: 1
