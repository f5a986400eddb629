"""``python -m pipelines.report``: the command of :mod:`pipelines.report.cli`."""
from dltpose.cli import run_cli
from pipelines.report.cli import main

if __name__ == "__main__":
    run_cli(main)
