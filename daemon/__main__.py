"""``desectd``: the DESectBot host daemon.

``desectd --sim`` starts the bundled simulator in its own process and runs against it;
``desectd --check-config FILE`` validates a configuration and exits.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys

from daemon.api import default_socket_path
from daemon.config import Config, ConfigError, default_sim_config_path, load_config
from daemon.logs import configure_logging


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="desectd", description="DESectBot host daemon")
    p.add_argument("--config", help="TOML configuration (with --sim: config/sim.toml)")
    p.add_argument("--sim", action="store_true",
                   help="start the bundled simulator (its own process) and run against it")
    p.add_argument("--api-socket", help="JSON-RPC Unix socket path (overrides api.socket)")
    p.add_argument("--estop-port", type=int, metavar="PORT",
                   help="override safety.estop.port (0 = any free port: a tool's private "
                        "simulation beside a running daemon; status tells the port)")
    p.add_argument("--check-config", metavar="FILE", help="validate FILE and exit")
    return p.parse_args(argv)


async def _run(config: Config, config_path: str, args: argparse.Namespace) -> int:
    from daemon.service import Daemon
    from daemon.simlink import SimProcess

    sim = None
    if args.sim:
        sim = await SimProcess.start(config_path, config.sim.start_timeout_s)
    socket_path = args.api_socket or config.api.socket or default_socket_path()
    return await Daemon(config, socket_path, sim).run()


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    if args.check_config:
        try:
            cfg = load_config(args.check_config)
        except ConfigError as exc:
            print(f"invalid: {exc}", file=sys.stderr)
            return 1
        print(f"{args.check_config}: ok ({len(cfg.axes)} axes, bus {cfg.bus.interface}, "
              f"{cfg.bus.cycle_hz:g} Hz)")
        return 0
    config_path = args.config or (str(default_sim_config_path()) if args.sim else None)
    if config_path is None:
        print("desectd: --config FILE is required without --sim", file=sys.stderr)
        return 2
    try:
        config = load_config(config_path)
    except ConfigError as exc:
        print(f"desectd: {exc}", file=sys.stderr)
        return 1
    if args.estop_port is not None:
        if not 0 <= args.estop_port <= 65535:
            print("desectd: --estop-port must be in 0..65535", file=sys.stderr)
            return 2
        estop = dataclasses.replace(config.safety.estop, port=args.estop_port)
        config = dataclasses.replace(config, safety=dataclasses.replace(config.safety, estop=estop))
    configure_logging(config.log_level)
    try:
        return asyncio.run(_run(config, config_path, args))
    except RuntimeError as exc:
        print(f"desectd: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
