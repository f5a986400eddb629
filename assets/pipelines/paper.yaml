# paper: the settings of the DLTPose paper (Jadhav & Greenspan), for GPU machines.
#
#   python -m pipelines.train_from_synthetic --preset paper [--dataset lmo --bop-path ROOT]
#
# - Data of the size of BOP's PBR training sets (50,000 physically based renders: BOP ships them
#   as 50 scenes x 1,000 images; here 2,000 physics-settled scenes x 25 views, the recipe's
#   views per scene), rendered with Cycles at the dataset's full image size. A held-out Cycles
#   test split of 100 frames with another seed.
# - Mask R-CNN with a ResNet-50 backbone for the detections.
# - DLTPose with a ResNet-152 encoder and the full decoder (the encoder's skip widths), batch 32,
#   200 epochs (the paper trains 200-250), Adam at 1e-3 with ReduceLROnPlateau, one network per
#   object.
#
# Scale: rendering 50,000 Cycles frames takes about a day on one GPU (seconds a frame; raise
# render_train.workers on machines with several GPUs or many cores); the DLTPose training is
# ~11,000 steps per epoch and object at batch 32: days per object on one GPU. Not meant for a
# laptop; `small` and `tiny` are. The ReduceLROnPlateau patience is not given in the paper: 10
# epochs here (the default of 3 suits short runs).
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: paper
dataset: icbin
bop_path: null
device: auto

assets:
  symmetries: auto
  keypoints: auto
  num_keypoints: 4
  seed: 0

render_train:
  renderer: blender
  scenes: 2000
  frames_per_scene: 25      # 50,000 frames
  image_scale: 1.0
  seed: 0
  samples: 32
  denoise: fast
  workers: 4

render_test:
  renderer: blender
  scenes: 20
  frames_per_scene: 5       # 100 frames
  image_scale: 1.0
  seed: 1000
  samples: 32
  denoise: fast
  workers: 2

detector:
  backbone: resnet50
  epochs: 10
  batch_size: 4
  min_size: 480
  max_size: 640
  rois_per_image: 512
  box_head_dim: 1024
  val_fraction: 0.02
  workers: 4
  seed: 0

train:
  backbone: resnet152
  decoder_width: null       # the encoder's skip widths
  crop_size: 128
  batch_size: 32
  epochs: 200
  max_steps: null
  per_dataset: false        # one network per object
  lr: 0.001
  patience: 10
  val_fraction: 0.02
  workers: 8
  seed: 0

infer:
  oracle_masks: false
  score_thresh: 0.3
  points: true
  overlays: true
  seed: 0

evaluate:
  workers: 8

report:
  title: null
