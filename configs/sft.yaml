# Supervised fine-tuning of the embedded world model (ActionDiT_CPU, pixel space) on the synthetic
# world's `seen` regime. Defaults live in rlwg.training.SFTModule (paper hyperparameters: AdamW
# 1e-4 / 0.1 / (0.9, 0.99) / 1e-8, constant LR, EDM loss scale 10, sigma_data 1); this file only
# says what the run needs.
#   python -m rlwg.fit --config configs/sft.yaml
# On a GPU (the shipped rlwg/weights/sft_default were trained from this file; benchmarks/results/sft.md
# has the exact command):
#   --trainer.accelerator gpu --trainer.precision bf16-mixed --data.init_args.batch_size 128 --data.init_args.preload true ...
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true
  max_steps: 20000
  val_check_interval: 500
  check_val_every_n_epoch: null
  limit_val_batches: 4
  log_every_n_steps: 25
  # logs, checkpoints and the export all go under default_root_dir (--trainer.default_root_dir DIR)
  default_root_dir: runs/sft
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
    # one bar over max_steps, a line with the loss every 100 steps, the output paths at start and end
    - class_path: rlwg.training.callbacks.IterationProgressBar
      init_args:
        every_n: 100
        line_metrics: {loss: train/loss, lr: train/lr, "val PSNR gain (dB)": val/psnr_gain}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${trainer.default_root_dir}/checkpoints
        filename: "sft-{step}"
        monitor: val/psnr_gain
        mode: max
        save_last: true
        enable_version_counter: false
model:
  class_path: rlwg.training.SFTModule
  init_args:
    world_model: ActionDiT_CPU
    # x-prediction around the context frame (rlwg.models.ActionDiT docstring): the network outputs the
    # clean residual "x0 - context" in units of residual_std 0.5, the measured RMS frame change of `seen`
    # clips in [-1, 1] units; per-token camera rays carry the commanded motion to every patch. The
    # shipped sft_default has both (benchmarks/results/sft.md, sessions 8 and 12).
    world_model_kwargs:
      parametrisation: context_x
      residual_std: 0.5
      camera_rays: true
    loss:
      sigma_data: 0.5
      action_dropout: 0.1
      # SD3's timestep shift on the training draw (FlowMatchingLoss): more training at high noise, where
      # the sampler's first steps decide the motion. The shipped sft_default learned to follow the
      # commanded translation only with it (benchmarks/results/sft.md, session 11: shift 3, then 5).
      shift: 5.0
    schedule:
      # lr after the warm-up: constant (the paper). "cosine" falls to min_lr_ratio * lr over `seconds`
      # of wall clock (for runs bounded by --trainer.max_time), or `steps`, or the trainer's max_steps;
      # benchmarks/gpu/train_defaults.sh variant B passes
      #   --model.init_args.schedule.kind cosine --model.init_args.schedule.seconds <max_time - 20 s>
      kind: constant
    ema_decay: 0.999
    validation:
      num_rollouts: 4
      num_steps: 10
    # the sampling weights (EMA) at the end of fit, for load_pretrained / rlwg.evaluate / GRPO's
    # world_model: DIR/sft_world_model.safetensors + .json
    export_path: ${trainer.default_root_dir}/sft_world_model
data:
  class_path: rlwg.data.synthetic.SyntheticDataModule
  init_args:
    regime: seen
    # each clip's speed scaled by a factor drawn per clip (turns unchanged), so translation varies apart
    # from rotation (the shipped sft_default's last 26638 clips)
    speed_scale: [0.25, 2.0]
    num_train: 2000
    num_val: 16
    batch_size: 8
    num_workers: 2
    cache_dir: runs/cache
