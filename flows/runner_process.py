"""The warm runner's process (`python -m flows.runner_process`, started by flows/runner.py): the runner
serves, and each forked child runs flows/cli.py's `main`. A module of its own so that the CLI, which
starts, stops and asks the runner, and the runner itself do not import each other."""

import sys

from flows import runner
from flows.cli import main as cli_main

if __name__ == "__main__":
    sys.exit(runner.main(cli_main))
