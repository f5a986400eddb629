# cpu30: the learning issue's accuracy run on a 2-core CPU without a GPU: 2,000 generated frames
# at 320x240, 24 minutes of ResNet-18 training (within the 30-minute budget), oracle masks, and an
# 80-frame held-out test split (another seed).
#
#   python -m pipelines.train_from_synthetic --preset cpu30 --out runs/icbin-cpu30
#
# Time on the 2-core machine, about 32 minutes: 2,000 pyrender frames with 2 workers ~3.5 min
# (10.7 frames/s); 80 test frames ~20 s; training 14 epochs x 275 steps of batch 16 ~24 min
# (0.38 s/step when measured; 0.97 s/step, 63 min, on a later day of the shared machine, see
# docs/experiments.md; --patience 1 lets the learning rate drop to 1e-4 inside the budget); inference
# with and without ICP ~1.5 min; evaluation and report ~1 min. Its figures (with the paper's minmax
# input, before the xyz default) are in docs/measurements.md.
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: cpu30
dataset: icbin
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
  backbone: resnet18
  decoder_width: 16
  crop_size: 64
  batch_size: 16
  epochs: 14
  max_steps: 275            # per epoch: 3,850 steps in all
  patience: 1
  mix_images: 8
  per_dataset: true
  lr: 0.001
  val_fraction: 0.025       # 2 of the 80 scenes validate
  workers: 1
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
