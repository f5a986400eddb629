# IC-BIN's camera, test block and recipe with the printed built-in stand-ins
# (assets/icbinprinted/models): the same meshes under a seeded procedural print (stripes and
# blobs of 10-30 mm) that breaks every symmetry, as a real carton's print does.
extends: icbin
name: icbinprinted
title: IC-BIN, printed built-in stand-ins (dltpose)
symmetric_obj_ids: []
builtin_models: icbinprinted/models
