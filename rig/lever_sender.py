"""The lever sensor's side, on the Raspberry Pi: read the MCP3001 and send the lever angle to the
host (rig.lever_link), as `mimir lever-sensor send` does, with nothing of mimir's heavy
dependencies: the standard library, numpy and spidev. From a copy of this repository on the Pi:

    python3 -m pip install --no-deps . "numpy<2" spidev
    python3 -m rig.lever_sender --to HOST --key lever.key

(`--no-deps` leaves out Drake, torch, MuJoCo and MediaPipe; this module and what it imports need
none of them: tests/rig/test_lever_sender.py runs it with them made unimportable.)
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from models.errors import UserError
from rig.lever_link import PORT, RATE, LeverSender, Mcp3001, host_and_port, open_spi


def send(to: str, rate: float = RATE, key: Path | None = None, insecure: bool = False, spi_bus: int = 0,
         spi_device: int = 0) -> None:
    """Send until Ctrl-C; every check is made before the SPI device is opened."""
    target = host_and_port(to, "127.0.0.1")
    LeverSender.check(target, rate, key, insecure)
    sender = LeverSender(Mcp3001(open_spi(spi_bus, spi_device)), target, rate=rate, key=key, insecure=insecure)
    print(f"sending the lever angle to {sender.target[0]}:{sender.target[1]} at {rate:g} Hz (Ctrl-C stops)",
          flush=True)
    try:
        sender.run(threading.Event())
    except KeyboardInterrupt:
        pass
    finally:
        sender.close()


def parser() -> argparse.ArgumentParser:
    made = argparse.ArgumentParser(prog="python -m rig.lever_sender", description=__doc__.split("\n\n")[0])
    made.add_argument("--to", required=True, help=f"the host, HOST[:PORT] (port {PORT} by default)")
    made.add_argument("--key", type=Path, help="the link's shared key file (mimir lever-sensor keygen on the host)")
    made.add_argument("--insecure", action="store_true",
                      help="no key although the host is off this machine: anyone on the network can send readings")
    made.add_argument("--rate", type=float, default=RATE, help="readings a second")
    made.add_argument("--spi-bus", type=int, default=0)
    made.add_argument("--spi-device", type=int, default=0)
    return made


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        send(args.to, args.rate, args.key, args.insecure, args.spi_bus, args.spi_device)
    except UserError as error:
        print(f"lever_sender: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
