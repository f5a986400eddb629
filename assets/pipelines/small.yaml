# small: a bigger run than tiny, with every stage of the method: 600 full-size training frames, a
# Cycles-rendered held-out test split, a trained Mask R-CNN detector instead of oracle masks.
#
#   python -m pipelines.train_from_synthetic --preset small
#
# Estimated time on the 2-core laptop without a GPU: about 2 hours (not measured end to end):
# 600 pyrender frames at 640x480 ~3 min (3.75 frames/s); 20 Cycles test frames at 16 samples
# ~12 min (~37 s a frame on the CPU; seconds on a GPU); detector 2 epochs of ~270 steps at
# ~3-4 s/step ~30-35 min; DLTPose 8 epochs x 400 steps at crop 96 ~1 s/step ~55 min; inference
# and evaluation ~5 min. With a CUDA GPU the training stages take minutes.
#
# Keys not given here take the defaults listed in pipelines/config.py (SCHEMA).
preset: small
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
  scenes: 24
  frames_per_scene: 25      # 600 frames
  image_scale: 1.0          # 640 x 480
  seed: 0
  workers: 1

render_test:
  renderer: auto            # Cycles (photoreal RGB) where Blender is available, else pyrender
  scenes: 4
  frames_per_scene: 5       # 20 frames
  image_scale: 1.0
  seed: 1000
  samples: 16
  denoise: fast
  workers: 1

detector:
  backbone: resnet18        # CPU-sized Mask R-CNN
  epochs: 2
  batch_size: 2
  min_size: 480
  max_size: 640
  rois_per_image: 256
  box_head_dim: 256
  val_fraction: 0.1
  workers: 2
  seed: 0

train:
  backbone: resnet18
  decoder_width: 32
  crop_size: 96
  batch_size: 16
  epochs: 8
  max_steps: 400            # per epoch: 3,200 steps in all
  per_dataset: true
  lr: 0.001
  val_fraction: 0.1
  workers: 1
  seed: 0

infer:
  oracle_masks: false       # the detector trained above
  score_thresh: 0.3
  points: true
  overlays: true
  seed: 0

evaluate:
  workers: 2

report:
  title: null
