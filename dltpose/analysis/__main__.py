from dltpose.analysis.command import main
from dltpose.cli import run_cli

run_cli(main)
