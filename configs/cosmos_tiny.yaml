# GRPO with the Cosmos-Predict2 world model at diffusers' tiny test size (CPU smoke run, issue 10):
#   python -m rlwg.fit --config configs/cosmos_tiny.yaml
# SFT of the same model and data: add --model=rlwg.training.SFTModule (world_model / autoencoder carry over).
# The paper's model: world_model.init_args {path: /path/to/diffusers-folder} (or preset:
# cosmos_predict2_2b for random weights), autoencoder.init_args {path: same folder}, 480 x 640 data.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 2
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  enable_model_summary: false
  limit_val_batches: 0
model:
  class_path: rlwg.training.grpo.GRPOModule
  init_args:
    world_model:
      class_path: rlwg.models.cosmos.CosmosActionWorldModel
      init_args:
        preset: cosmos_tiny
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
    num_steps: 3
    val_group_size: 1
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    num_train: 2
    num_val: 1
    num_eval: 1
    batch_size: 1
    height: 32
    width: 32
