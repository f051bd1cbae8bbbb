# GRPO with the Cosmos-Predict2 world model at diffusers' tiny test size (a CPU smoke run):
#   python -m rlwg.fit --config configs/cosmos_tiny.yaml
# SFT of the same model and data: add --model=rlwg.training.SFTModule (world_model / autoencoder carry over).
# The paper's model: world_model.init_args {path: /path/to/diffusers-folder} (or preset:
# cosmos_predict2_2b for random weights), autoencoder.init_args {path: same folder}, 480 x 640 data.
# The fast GRPO update (benchmarks/grpo_step.py measures it): micro-batch 2 rollouts per backward, no
# activation checkpointing, compiled blocks. Uncomment the lines marked "fast" below. Partial checkpointing instead (less memory): gradient_checkpointing: true
# with checkpoint_blocks: K (the first K blocks); leave GRPOModule's activation_checkpointing off then.
# torch.compile takes tens of seconds per new input shape (rollout G, micro-batch, validation group).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 2
  logger: false
  enable_checkpointing: false
  enable_model_summary: false
  limit_val_batches: 0
  # with no logger the resolved config.yaml goes here (not into the working directory)
  default_root_dir: runs/cosmos_tiny
  callbacks:
    # a line per iteration: the reward, the KL and each phase's seconds
    - class_path: rlwg.training.callbacks.IterationProgressBar
model:
  class_path: rlwg.training.grpo.GRPOModule
  init_args:
    world_model:
      class_path: rlwg.models.cosmos.CosmosActionWorldModel
      init_args:
        preset: cosmos_tiny
        # compile_blocks: true            # fast: torch.compile each block (dynamic=False)
        # gradient_checkpointing: false   # fast: no recompute (the default; or true + checkpoint_blocks: 0)
    autoencoder:
      class_path: rlwg.models.cosmos.WanAutoencoder
      init_args:
        preset: wan_tiny
    geometry_evaluator:
      class_path: rlwg.evaluators.tiny_geometry.TinyGeometryNet
      init_args:
        config:
          dim: 32
          depth: 1
          heads: 2
          widths: [8, 16, 24]
          image_size: 32
    video_evaluator:
      class_path: rlwg.evaluators.proxy_video.ProxyVideoQuality
    group_size: 2
    sampler:
      num_steps: 3
    val_group_size: 1
    # update: {micro_batch_size: 2}     # fast: rollouts per forward/backward of the update (default: G)
    # activation_checkpointing: false   # fast: the default; true wraps every block in checkpoint_wrapper
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    num_train: 2
    num_val: 1
    num_eval: 1
    batch_size: 1
    height: 32
    width: 32
