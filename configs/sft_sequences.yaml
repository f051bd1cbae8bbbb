# Supervised fine-tuning of the embedded world model on real navigation data: configs/sft.yaml with
# the synthetic world replaced by sequence folders from `python -m rlwg.convert` (README, "Your
# own data"). Point `root` at the converted folder:
#   python -m rlwg.fit --config configs/sft_sequences.yaml --data.init_args.root data/coda
# The train loader reads the folders of split "train", validation the first num_val of split "eval".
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
  default_root_dir: runs/sft_sequences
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
    # one bar over max_steps (not "Epoch 4/-2"), a line with the loss every 100 steps, the output paths
    # at start and end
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
    # EDM preconditioning around the context frame (rlwg.models.ActionDiT docstring): the model
    # starts from "x0 plus a residual of std 0.5", the measured RMS frame change of `seen` clips
    # in [-1, 1] units; sigma_data = residual_std makes the loss unit-weighted in the raw output.
    world_model_kwargs:
      parametrisation: context_edm
      residual_std: 0.5
    loss:
      sigma_data: 0.5
      action_dropout: 0.1
      shift: 5.0  # timestep shift of the training draw, as configs/sft.yaml (benchmarks/results/sft.md, session 11)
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
    # the weights GRPO starts from (configs/grpo_sequences.yaml): runs/sft_sequences/export.safetensors
    export_path: ${trainer.default_root_dir}/export
data:
  class_path: rlwg.data.SequenceDataModule
  init_args:
    root: data/sequences
    # 64 x 64, the embedded model's resolution; the converters' --size 64 64 (their default) stores it
    height: 64
    width: 64
    num_val: 16
    batch_size: 8
    num_workers: 2
