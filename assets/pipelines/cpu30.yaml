# cpu30: the accuracy run on a 2-core CPU without a GPU: 2,000 generated frames of the printed
# IC-BIN stand-ins at 320x240, under 30 minutes of training of a half-width ResNet-18 with a
# 16-channel decoder, oracle masks, and an 80-frame held-out test split (another seed).
#
#   python -m pipelines.train_from_synthetic --preset cpu30 --out runs/icbin-cpu30
#
# Time on the quiet 2-core machine, about 35 minutes: 2,000 pyrender frames with 2 workers ~4 min;
# 80 test frames ~30 s; training 30 epochs x 375 steps of batch 16 (180,000 samples) at the loop's
# 130 samples/s (bench.train) ~23 min, the learning rate following half a cosine to 0; inference
# with and without ICP ~1.5 min; evaluation, diagnosis and report ~4 min. The recipe's curves on
# the printed and the plain stand-ins: docs/experiments.md, "The cpu30 budget: decoder, schedule,
# head"; AR with and without ICP: docs/measurements.md.
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: cpu30
dataset: icbin              # no BOP root: the printed stand-ins (docs/experiments.md, "Learning curves")
bop_path: null
device: auto

assets:
  symmetries: auto
  keypoints: auto
  num_keypoints: 4
  seed: 0

render_train:
  renderer: pyrender
  scenes: 80
  frames_per_scene: 25      # 2,000 frames
  image_scale: 0.5          # 320 x 240
  seed: 0
  workers: 2

render_test:
  renderer: pyrender
  scenes: 16
  frames_per_scene: 5       # 80 frames
  image_scale: 0.5
  seed: 1000
  workers: 1

detector:                   # not trained here (infer.oracle_masks)
  backbone: resnet18
  epochs: 2
  batch_size: 2
  min_size: 240
  max_size: 320
  rois_per_image: 128
  box_head_dim: 256
  workers: 0

train:
  backbone: resnet18-w0.5
  decoder_width: 16         # the plain rung's cup 6.4 against 10.4 mm with decoder 8 at 180,000 samples (docs/experiments.md)
  crop_size: 64
  batch_size: 16
  epochs: 30
  max_steps: 375            # per epoch: 11,250 steps, 180,000 samples in all
  schedule: cosine          # to 0 over the 11,250 steps
  mix_images: 8
  per_dataset: true
  lr: 0.001
  val_fraction: 0.025       # 2 of the 80 scenes validate
  workers: 0                # a loader process takes its CPU from the network on 2 cores (bench.train)
  store_mb: 6144            # the decoded windows of all ~29,000 training instances (~180 KB each at 320x240)
  seed: 0

infer:
  oracle_masks: true
  points: true
  overlays: true
  seed: 0

evaluate:
  workers: 2

diagnose:                   # dltpose.analysis --run: the network beside baselines (docs/training.md)
  max_images: 20
  error_budget: true

report:
  title: null
