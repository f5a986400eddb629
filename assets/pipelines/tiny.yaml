# tiny: the README's main command. The whole job on a laptop without a GPU: on a 2-core CPU it
# should finish in about 20-25 minutes (budget 30), most of it training.
#
#   python -m pipelines.train_from_synthetic                     # = --preset tiny --dataset icbin
#
# Budget (2 cores, no GPU): assets ~10 s; 300 training frames at 320x240 with pyrender ~1.5 min
# (about 4 frames/s); 20 test frames ~15 s; training 6 epochs x 250 steps of batch 16 at
# ~0.3-0.6 s/step = 8-15 min; inference with and without ICP on 20 frames ~1 min; evaluation of
# both CSVs ~1 min; report ~10 s. Oracle masks (the generator's ground-truth visible masks)
# stand in for the detector, so no detector is trained.
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: tiny
dataset: icbin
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
  backbone: resnet18
  decoder_width: 16         # the fast CPU setting
  crop_size: 64
  batch_size: 16
  epochs: 6
  max_steps: 250            # per epoch: 1,500 steps in all
  per_dataset: true         # one network for both objects (half the training time of one each)
  lr: 0.001
  val_fraction: 0.1         # 2 of the 12 scenes validate
  workers: 0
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
