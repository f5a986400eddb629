# IC-BIN's camera, test block and recipe with the colour-coded built-in stand-ins
# (assets/icbinnocs/models): the same meshes, each vertex coloured by its NOCS coordinate,
# sRGB = round(255 * (v - bbox_min) / bbox_size). The sanity rung: the colour is the target.
# The colour breaks the cup's symmetry, so no object is symmetric.
extends: icbin
name: icbinnocs
title: IC-BIN, colour-coded (NOCS) built-in stand-ins (dltpose)
symmetric_obj_ids: []
builtin_models: icbinnocs/models
# Drawn unshaded (by both renderers): every target pixel's colour is its surface point's NOCS
# coordinate as it is, so the input holds the target exactly and only the loop can fail to learn it.
recipe: {unlit_targets: true}
