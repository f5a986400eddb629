# IC-BIN (Doumanoglou et al., CVPR 2016): bin picking of many instances of two objects.
# It has no real training images: models are trained on synthetic data only.
name: icbin
title: IC-BIN (Doumanoglou et al., CVPR 2016)
objects: {1: coffee_cup, 2: juice_carton}
symmetric_obj_ids: [1]
camera: {file: camera.json, fx: 550.0, fy: 540.0, cx: 316.0, cy: 244.0, width: 640, height: 480, depth_scale: 1.0}
test: {split: test, targets: test_targets_bop19.json, depth_range_mm: [454.56, 1076.29], elevation_deg: [-59.0, 90.0]}
models_dir: models
models_eval_dir: models_eval
# Without a BOP root (or under one whose icbin/models is a copy of them): the printed built-in
# stand-ins (assets/icbinprinted/models, the rung icbinprinted), whose models_info lists no
# symmetries; symmetric_obj_ids above is the real dataset's. The printed carton learns on 2 cores
# where the plain one does not (docs/experiments.md); the plain ones are icbinplain.
builtin_models: icbinprinted/models
recipe:
  scene: bin
  instances: [15, 25]
  duplicates: true
  distractors: [0, 4]
  camera_radius_m: [0.45, 1.08]
  camera_elevation_deg: [5.0, 89.0]
  frames_per_scene: 25
  bin_size_mm: [450.0, 350.0, 180.0]
  min_visible: 3          # a bin of 15-25 instances: a frame that shows fewer looks at a wall
  min_visib_fract: 0.1
