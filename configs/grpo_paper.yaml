# GRPO post-training with the paper's settings (Table 5, appendix "GRPO Post-Training"):
# G = 8 rollouts per context, 1 context per GPU over 8 GPUs (effective batch 8), 35 sampler steps
# of which the first 21 (60 %) are trained, cfg 0, AdamW 1e-4 / 0.1 / (0.9, 0.99) / 1e-8 constant,
# bfloat16, FSDP (FSDP2 `fully_shard` over the transformer blocks and the root), 100 iterations.
#   python -m rlwg.fit --config configs/grpo_paper.yaml
# The world model here is the shipped SFT one (sft_default, ActionDiT_CPU); for Cosmos-Predict2 set model.init_args
# world_model / autoencoder as configs/cosmos_tiny.yaml shows, with the diffusers folder's path.
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  # bfloat16 compute: FSDP2's MixedPrecisionPolicy (configure_model) all-gathers bf16 parameters and
  # reduces gradients in fp32, while the sharded master weights and AdamW state stay fp32
  precision: 32-true
  strategy:
    class_path: lightning.pytorch.strategies.ModelParallelStrategy
    init_args:
      data_parallel_size: 8
      tensor_parallel_size: 1
  max_steps: 100
  log_every_n_steps: 1
  val_check_interval: 25
  check_val_every_n_epoch: null
  limit_val_batches: 4
  default_root_dir: runs/grpo_paper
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
        every_n_train_steps: 25
    - class_path: rlwg.training.callbacks.CollapseGuard
      init_args:
        save_every_n: 10
    - class_path: rlwg.training.callbacks.BeforeAfterTable
      init_args:
        num_sequences: 16
model:
  class_path: rlwg.training.grpo.GRPOModule
  init_args:
    world_model: sft_default
    geometry_evaluator: tiny_geometry
    video_evaluator:
      class_path: rlwg.evaluators.proxy_video.ProxyVideoQuality
    rewards: [trans, rot, dtri, video]
    group_size: 8
    sampler:
      num_steps: 35
      cfg_scale: 0.0
    update:
      timestep_fraction: 0.6
    offload_evaluators: true
    val_group_size: 8
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    regime: seen
    num_train: 2000
    num_val: 32
    num_eval: 200
    batch_size: 1
