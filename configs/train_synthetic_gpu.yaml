# The GPU round: a wider detector, then a wider Siamese head on its frozen features, on the
# synthetic world, on one GPU, in one command. Make the worlds beforehand on a CPU:
#   egoloc synth --out work/synthetic/train --seed 1000 --scenes 10 --clips-per-scene 2 \
#       --frames 150 --queries-per-clip 8 --difficulty medium --size 480x360 --renderings 0
#   egoloc synth --out work/synthetic/train2 --seed 1001 --scenes 10 --clips-per-scene 2 \
#       --frames 150 --queries-per-clip 16 --difficulty medium --size 480x360 --renderings 0
#   egoloc synth --out work/synthetic/val --seed 2000 --scenes 2 --clips-per-scene 1 \
#       --frames 100 --queries-per-clip 8 --difficulty medium --size 480x360 --renderings 0
#   (the detector's worlds, egoloc/assets/README.md step 1) and the head's, train3 and val2 (the
#   egoloc synth lines of configs/synthetic_worlds.yaml; train.py makes those two if missing),
# then, on the GPU machine:
#   python train.py fit --config configs/train_synthetic_gpu.yaml
# model.detector.weights names a missing file, so detector_training trains it first (its rounds
# on the GPU, written to the file once the last is done; a later run reuses it, and refuses a
# file other rounds made), then the head trains on it, as the CPU recipe does by hand
# (egoloc/assets/README.md, steps 2 and 3).
#
# Time, estimated, not measured: no GPU was lent when this was written (2026-12-25). Detector:
# 3000 steps of 16 crops of 256 px through ResNet-18-D (layers 1-3, 3.5 M parameters with the
# FPN and RPN), a few tens of milliseconds a step, most of it the crops' sampling on the CPU:
# about 2-3 minutes, plus about 1 minute reading the 3000 frames. Head: the cache fill runs the
# detector once over train3's 600 training frames (under a minute), then 3000 steps of
# 64 samples x 257 RoIs train the head alone (a few minutes). Under 10 minutes of one GPU's time
# in all, to be measured when one is lent (benchmarks/training.py then gives the figures).
# Several GPUs: --trainer.devices N --trainer.strategy ddp (the batch is per GPU; process 0
# trains the detector before the others start).
# --trainer.fast_dev_run checks the head's steps; the detector's rounds run as written (shorten
# them with --detector_training.rounds). CI runs the one command on CPU, shortened, then with
# --trainer.fast_dev_run: tests/models/test_module.py::test_the_gpu_round_trains_its_detector_then_the_head
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 1
  strategy: auto
  precision: bf16-mixed  # Ampere and later; 16-mixed on older GPUs
  max_steps: 3000
  val_check_interval: 500
  check_val_every_n_epoch: null
  log_every_n_steps: 25
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs
      name: synthetic_gpu
  callbacks:
    # the best validation top-1, the one to export
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/top1_accuracy
        mode: max
        filename: "step{step}-top1{val/top1_accuracy:.3f}"
        auto_insert_metric_name: false
    # last.ckpt, the latest step, that --ckpt_path last.ckpt resumes from: a monitored
    # checkpoint's save_last is written only when the monitor improves (Lightning 2.6)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_top_k: 0
        save_last: true
        every_n_train_steps: 50
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
# the detector, trained first when model.detector.weights is missing (DetectorRecipe): the CPU
# recipe's rounds (egoloc/assets/README.md step 2) in two, with 4x the crops a step
detector_training:
  train: [work/synthetic/train, work/synthetic/train2]
  val: [work/synthetic/val]
  rounds:
    - steps: 1000  # the RPN first: the appearance loss comes in once proposals exist
      batch_size: 16
      lr: 0.002
      warmup_steps: 100
      appearance_weight: 0.0
      every: 2
      save_every: 500
      seed: 1
    - steps: 2000
      batch_size: 16
      lr: 0.001
      warmup_steps: 20
      fg_iou: 0.5
      appearance_weight: 0.5
      every: 2
      save_every: 500
      seed: 2
model:
  detector:  # the CPU detector's anchors and frame size, twice its FPN width, a deeper backbone
    backbone: timm:resnet18d
    weights: work/detector_synthetic_gpu.pt
    num_proposals: 200
    roi_size: 5
    min_size: 360
    max_size: 480
    fpn_channels: 128
    returned_layers: [1, 2, 3]
    anchor_sizes: [8, 16, 32, 64]
    aspect_ratios: [0.5, 1.0, 2.0]
    pre_nms_top_n: 600
    nms_threshold: 0.7
  head:  # twice the CPU head's block width and embedding, on the detector's 128 channels
    in_channels: 128
    channels: 64
    num_blocks: 4
    hidden: 1024
    embed_dim: 512
    groups: 16
  crop:
    context: 4
    size: 32
  loss:
    iou_threshold: 0.5
    proposals_per_sample: 256
    num_negatives: 64
    positive_fraction: 0.25
    cross_batch_negatives: true
  score:  # trained and validated ranking by the head alone; the shipped export sets 0.3,
    # chosen on val2 afterwards (egoloc/assets/README.md, step 3)
    objectness_weight: 0.0
  optim:  # AdamW: SGD at lr 0.02 did not move this small head off a constant in 300 steps
    name: adamw
    lr: 0.002
    momentum: 0.9
    weight_decay: 0.0001
    warmup_steps: 100
    milestones: [3000]  # a constant rate after the warm-up
    gamma: 0.1
data:
  # scenes the detector never saw: on the detector's own training scenes its p3 features
  # tell the memorised instances apart and the head overfits to them (val AP 0.13 vs 0.32)
  train: [work/synthetic/train3]
  val: [work/synthetic/val2]
  batch_size: 64
  num_workers: 0
  max_frames_per_track: 4
  crop_variants: 8
  cache: memory
  cache_dtype: float16
  seed: 0
