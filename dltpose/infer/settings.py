"""The pose stage's settings, each with why it is what it is. Lengths in mm."""

SURFACE_SAMPLES = 20_000   # model surface samples ICP aligns to (~1-2 mm apart on IC-BIN's objects)
ICP_MAX_POINTS = 2000      # observed points ICP uses per instance (a seeded subset beyond that)
# RANSAC's inlier threshold and ICP's correspondence distance: fractions of the object's diameter
# (errors of the surface points grow with the object), clipped to ranges in mm so that tiny and huge
# objects keep usable values. Chosen on a validation split (docs/experiments.md).
RANSAC_THRESH_FRACTION = 0.1
RANSAC_THRESH_RANGE_MM = (3.0, 30.0)
RANSAC_MAX_POINTS = 500       # pairs that score the hypotheses (all pairs refit)
ICP_MAX_DIST_FRACTION = 0.2
ICP_MAX_DIST_RANGE_MM = (10.0, 40.0)
# ICP also starts from the RANSAC pose turned by the shape's half-turns (dltpose.pose.icp_starts)
# and keeps the start that fits the depth best: a coarse estimate is typically the object turned end
# over end, which ICP cannot leave. All matches within the distance count (trim fraction 1): trimming
# the farthest matches keeps ICP from pulling in a far start. Chosen on a validation split
# (docs/experiments.md).
ICP_HALF_TURNS = True
ICP_TRIM_FRACTION = 1.0
ICP_MAX_ITERATIONS = 30
ICP_COARSE_POINTS = 500
# Nearest-sample lookup voxels: the diagonal of the model samples' box / 100, clipped to this range (mm).
GRID_VOXELS_PER_DIAGONAL = 100.0
GRID_VOXEL_RANGE_MM = (1.0, 20.0)   # a 1 m object gets 10 mm voxels, still 1/100 of its size
