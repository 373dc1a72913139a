"""cellctl dump-config: print the embedded default config (config/sim.yaml)."""
import sys

from cellctl.config import default_config_text


def add_arguments(p):
    pass


def run(args) -> int:
    sys.stdout.write(default_config_text())
    return 0
