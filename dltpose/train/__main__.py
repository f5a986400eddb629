"""``python -m dltpose.train``: see :mod:`dltpose.train.command`."""
from dltpose.cli import run_cli
from dltpose.train.command import main

run_cli(main)
