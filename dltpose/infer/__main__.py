"""``python -m dltpose.infer``: see :mod:`dltpose.infer.command`."""
from dltpose.cli import run_cli
from dltpose.infer.command import main

run_cli(main)
