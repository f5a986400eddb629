# Base of custom datasets: ROOT/NAME/models/obj_OBJID.ply (mm) named with --dataset NAME.
# Override any field in ROOT/NAME/dataset.yaml; a ROOT/NAME/camera.json gives the camera.
# name, title and objects are filled in from the folder. No symmetric_obj_ids: a custom dataset's
# symmetries are its models_info.json's (a dataset.yaml that lists them is checked against it).
camera: {file: camera.json, fx: 572.4114, fy: 573.57043, cx: 319.5, cy: 239.5, width: 640, height: 480, depth_scale: 0.1}
test: {split: test, targets: test_targets_bop19.json, depth_range_mm: [400.0, 1200.0], elevation_deg: [5.0, 89.0]}
models_dir: models
models_eval_dir: models_eval
recipe:
  scene: tabletop
  instances: [5, 15]
  duplicates: true
  distractors: [3, 8]
  camera_radius_m: [0.40, 1.20]
  camera_elevation_deg: [5.0, 89.0]
  frames_per_scene: 25
