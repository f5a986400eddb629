# IC-BIN with the plain built-in stand-ins (assets/icbin/models): the cup in one colour,
# continuously symmetric about z, the carton with a linear colour gradient. `icbin` without a BOP
# root means the printed ones (icbinprinted), which learn on 2 cores far sooner than these.
# The rungs (python -m dltpose.builtin_models, docs/bop-format.md): icbinplain, icbinnocs, icbinprinted.
extends: icbin
name: icbinplain
title: IC-BIN, plain built-in stand-ins (dltpose)
builtin_models: icbin/models
