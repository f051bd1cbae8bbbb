# The grounding experiment on one GPU: GRPO from the shipped SFT world model with one of the paper's
# Table 1 reward sets (and a null control with random advantages), the same budget for each, the policy
# exported at the end for `python -m rlwg.evaluate` (benchmarks/gpu/grounding.sh runs every run of the
# experiment side by side in slots of GPU time):
#   python -m rlwg.fit --config configs/grounding.yaml --model.init_args.rewards "[trans, rot]" \
#     --model.init_args.export_path runs/grounding/tr --trainer.logger.init_args.name tr
# A run continues from its export with the KL still to the SFT model and the seeds and data order
# of the uninterrupted run (GRPOModule reference_model / start_iteration; AdamW's moments restart):
#   --model.init_args.world_model runs/grounding/tr.safetensors \
#     --model.init_args.reference_model sft_default --model.init_args.start_iteration 40 --trainer.max_steps 40
# Size: 16 contexts x G 8 = 128 rollouts per iteration and 80 iterations (10240 rollouts per run, the
# number the measured per-rollout signal needs: docs/results.md, "The power of the experiment"); 10 SDE
# steps at eta 1, the first 60 % (6) trained. Settings from the paper's Table 5 where it lists them:
# G = 8, AdamW (0.1, (0.9, 0.99), 1e-8), bf16, cfg 0. Not in the paper's table, chosen here:
# clip 1e-4 and KL beta 0.04 with the KL in Flow-GRPO's per-step form (kl_form flow_grpo), the peer
# these values come from; under the exact transition KL the same beta anchors 12-28x harder over the
# 6 trained steps of this schedule (rlwg.training.grpo_loss). lr 1e-5, a tenth of the paper's 1e-4: at
# 5e-5 the null control (random advantages) alone made R 2 rad worse and half the rollouts unreadable in
# 2304 rollouts, at 1e-5 it stayed within noise of SFT on T and R (docs/results.md, session 13).
# The fast path (benchmarks/results/grpo_throughput.md): every context in one sampler call, one update
# forward per trained step, compiled blocks, only frame 0 of each context rendered.
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 1
  precision: bf16-mixed
  max_steps: 80
  max_time: "00:00:07:00"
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
      save_dir: ${trainer.default_root_dir}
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
    sampler:
      num_steps: 10
      cfg_scale: 0.0
    update:
      timestep_fraction: 0.6
      kl_beta: 0.04
      kl_form: flow_grpo
      lr: 1.0e-5
    compile_blocks: true
    # the 3D evaluator: channels-last, compiled network and Gauss-Newton stage (2.3x its phase on an H100)
    evaluator_inference: {channels_last: true, compile_net: true, compile_refine: true}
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
    batch_size: 16
    num_workers: 2
    context_only: true
