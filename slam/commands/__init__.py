"""One module per ``sensor-slam`` subcommand (see slam/cli.py)."""
