# IC-BIN with the built-in plain stand-ins (assets/icbin/models): the same as `icbin` without a
# BOP root, under a name of its own, so that `icbin` can later point at another rung.
# The rungs (python -m dltpose.builtin_models, docs/bop-format.md): icbinplain, icbinnocs, icbinprinted.
extends: icbin
name: icbinplain
title: IC-BIN, plain built-in stand-ins (dltpose)
