"""cellctl run: the cell daemon (starts the simulated devices first when the config's sim.enabled)."""
from __future__ import annotations

import logging
import sys

from cellctl.config import ConfigError, load_config

log = logging.getLogger("cellctl.run")


def add_arguments(p):
    p.add_argument("--config", help="cell config YAML (default: the embedded config/sim.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override one config value (YAML syntax), e.g. --set bus.listen=[tcp/127.0.0.1:7500]")
    p.add_argument("--no-sim", action="store_true", help="do not start simulated devices even if sim.enabled")


def run(args) -> int:
    try:
        cfg = load_config(args.config, args.overrides)
        from cellctl.preflight import preflight
        preflight(cfg, args.config or "config/sim.yaml (embedded)")
    except ConfigError as e:
        for m in e.messages:
            print(m, file=sys.stderr)
        return 2
    if logging.getLogger().level > logging.INFO:
        logging.getLogger().setLevel(logging.INFO)
    from cellctl.daemon import Daemon
    sim = None
    if cfg.sim.enabled and not args.no_sim:
        from cellctl.simcell import SimCell, SimError
        try:
            sim = SimCell(cfg).start()
        except SimError as e:
            print(f"cellctl run: simulated cell failed to start: {e}", file=sys.stderr)
            return 1
    try:
        return Daemon(cfg, sim_cell=sim).run_forever()
    finally:
        if sim is not None:
            sim.stop()
