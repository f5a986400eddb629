# tiny: the README's main command. The whole job on a laptop without a GPU, within 15 minutes on
# a quiet 2-core CPU, most of it training.
#
#   python -m pipelines.train_from_synthetic                     # = --preset tiny
#
# IC-BIN without a BOP root: its built-in printed stand-ins (the rung icbinprinted). On 2 cores
# the plain carton's (icbinplain) radial error stays above each crop's mean radius for 80,000
# samples, the printed one's falls below it within 16,000 (docs/experiments.md, "Learning
# curves"). With bop_path=ROOT holding IC-BIN's models the real models are used instead.
#
# Budget (2 cores, no GPU): assets ~10 s; 300 training frames at 320x240 with pyrender ~1.5 min;
# 20 test frames ~15 s; training 2,750 steps of batch 16 of a half-width ResNet-18 with a 16-wide
# decoder in bfloat16 at about 120-130 samples/s = ~6-7 min; inference with and without ICP on 20 frames ~1 min; evaluation of both
# CSVs ~1 min; the diagnosis ~2.5 min; report ~10 s. Oracle masks (the generator's ground-truth
# visible masks) stand in for the detector, so no detector is trained.
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: tiny
dataset: icbin             # no BOP root: the printed stand-ins (the plain carton does not learn within this budget)
bop_path: null
device: auto

assets:
  symmetries: auto          # detect from the geometry when models_info.json records none
  keypoints: auto           # symmetric keypoints for symmetric objects, optimized for the others
  num_keypoints: 4
  seed: 0

render_train:
  renderer: pyrender
  scenes: 12
  frames_per_scene: 25      # 300 frames
  image_scale: 0.5          # 320 x 240
  seed: 0
  workers: 1                # two workers do not help on two cores (llvmpipe uses both)

render_test:                # the held-out test split: another seed
  renderer: pyrender
  scenes: 4
  frames_per_scene: 5       # 20 frames
  image_scale: 0.5
  seed: 1000
  workers: 1

detector:                   # not trained here (infer.oracle_masks); CPU-sized for when it is
  backbone: resnet18
  epochs: 2
  batch_size: 2
  min_size: 240
  max_size: 320
  rois_per_image: 128
  box_head_dim: 256
  workers: 0

train:
  backbone: resnet18-w0.5   # a half-width ResNet-18: 2.6x the samples/s of resnet18 on 2 cores, the same curve per sample
  decoder_width: 16         # AR 0.696 against decoder 8's 0.626 without ICP at this budget (docs/experiments.md)
  precision: auto           # bfloat16 convolutions where the CPU has AVX512-BF16/AMX: the same AR as float32 (0.691 / 0.696), 1.3x the samples/s
  crop_size: 64
  batch_size: 16
  epochs: 11
  max_steps: 250            # per epoch: 2,750 steps, 44,000 samples in all
  per_dataset: true         # one network for both objects (half the training time of one each)
  lr: 0.001
  schedule: cosine          # to 0 over the 2,739 steps: AR 0.593 against 0.542 without ICP at 40,000 samples (docs/experiments.md)
  val_fraction: 0.1         # 2 of the 12 scenes validate
  workers: 0                # a loader process takes its CPU from the network's threads on 2 cores (bench.train)
  seed: 0

infer:
  oracle_masks: true
  points: true
  overlays: true
  seed: 0

evaluate:
  workers: 1

diagnose:                   # dltpose.analysis --run: the network beside baselines (docs/training.md)
  max_images: 10
  error_budget: false

report:
  title: null
