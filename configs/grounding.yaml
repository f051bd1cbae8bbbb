# The grounding experiment of issue 9 on one GPU: GRPO from the shipped SFT world model with one of
# the paper's Table 1 reward sets, the same budget for each set, the policy exported at the end for
# `python -m rlwg.evaluate`. benchmarks/gpu/grounding.sh runs the three sets side by side on one H100
# and evaluates them with the SFT baseline (docs/results.md has the commands and the outcome):
#   python -m rlwg.fit --config configs/grounding.yaml --model.init_args.rewards "[trans, rot]" \
#     --model.init_args.export_path runs/grounding/tr --trainer.logger.init_args.name tr
# More iterations than one 10-minute GPU call holds: PART=1 / PART=2 of the script; call 2 continues each
# policy from its fp16 export with the KL still to the SFT model and the seeds and data order of the
# uninterrupted run (GRPOModule reference_model / start_iteration; AdamW's moments restart from zero):
#   --model.init_args.world_model .grounding_part1/trdv_fp16.safetensors \
#     --model.init_args.reference_model sft_default --model.init_args.start_iteration 75 --trainer.max_steps 75
# Paper Table 5 settings where our single GPU allows them: G = 8 rollouts per context, eta 1, the first
# 60 % of the sampler steps trained, KL beta 0.04, clip 1e-4, AdamW (0.1, (0.9, 0.99), 1e-8), cfg 0.
# Differences, for the small world model and one GPU: 20 sampler steps instead of 35, 4 contexts per
# iteration instead of 8 (one per GPU), lr 5e-5 instead of 1e-4.
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 1
  precision: bf16-mixed
  max_steps: 150
  max_time: "00:00:05:30"
  log_every_n_steps: 1
  limit_val_batches: 0
  num_sanity_val_steps: 0
  enable_checkpointing: false
  enable_model_summary: false
  enable_progress_bar: false
  default_root_dir: runs/grounding
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/grounding
      name: trdv
  callbacks:
    - class_path: rlwg.training.callbacks.CollapseGuard
      init_args:
        # same budget for every reward set: warn, never stop
        stop: false
model:
  class_path: rlwg.training.grpo.GRPOModule
  init_args:
    world_model: sft_default
    geometry_evaluator: tiny_geometry
    video_evaluator:
      class_path: rlwg.evaluators.proxy_video.ProxyVideoQuality
    rewards: [trans, rot, dtri, video]
    group_size: 8
    num_steps: 20
    timestep_fraction: 0.6
    cfg_scale: 0.0
    lr: 5.0e-5
    export_path: runs/grounding/trdv
    reference_model: null   # null: the KL anchor is world_model as given
    start_iteration: 0
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    regime: seen
    num_train: 2000
    num_val: 4
    num_eval: 4
    batch_size: 4
    num_workers: 3
