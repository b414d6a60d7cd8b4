"""`mimir rig check` and `mimir lever-sensor send / listen`: the real hardware."""

from __future__ import annotations

import argparse
import math
import time

from mimir.cli.common import path, positive_float
from models.errors import InvalidValue
from rig.control_table import BAUDRATE


def _keygen(args: argparse.Namespace) -> int:
    from rig.lever_link import write_key

    if args.key_file.exists() and not args.force:
        raise InvalidValue(f"{args.key_file} exists; give another --out, or --force to replace it (the Pi then "
                           f"needs the new one)")
    print(f"wrote {write_key(args.key_file)}: copy it to the Raspberry Pi and give both sides --key {args.key_file}")
    return 0


def _lever_send(args: argparse.Namespace) -> int:
    from rig.lever_sender import send

    send(args.to, args.rate, args.key, args.insecure, args.spi_bus, args.spi_device)
    return 0


def _lever_listen(args: argparse.Namespace) -> int:
    from rig.lever_link import LeverReceiver, host_and_port

    receiver = LeverReceiver(host_and_port(args.bind, "0.0.0.0"), allowed_senders=args.allow or None, key=args.key,
                             insecure=args.insecure)
    print(f"listening on {receiver.address[0]}:{receiver.address[1]} (Ctrl-C stops)")
    end = time.monotonic() + args.seconds if args.seconds else float("inf")
    try:
        while time.monotonic() < end:
            reading = receiver.latest()
            print(f"lever {math.degrees(reading.angle):+7.2f} deg" if reading else
                  f"lever: no fresh reading; {receiver.why_silent()}", flush=True)
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        receiver.close()
    print("counts:", receiver.stats())
    return 0


def _rig_check(args: argparse.Namespace) -> int:
    from rig.control_table import MODEL_XM430_W350
    from rig.dynamixel import ALL_IDS, latency_advice, latency_timer, survey

    found, missing = survey(args.port, args.baudrate)
    timer = latency_timer(args.port)
    print(f"USB adapter latency timer: {'none found' if timer is None else f'{timer} ms'}")
    advice = latency_advice(args.port)
    if advice:
        print(advice)
    print(f"{'id':>3} {'model':>6} {'fw':>3} {'volt':>6} {'temp':>5} {'torque':>6}  errors")
    for s in found:
        print(f"{s.servo_id:>3} {s.model:>6} {s.firmware:>3} {s.voltage:>5.1f}V {s.temperature:>4}C "
              f"{'on' if s.torque else 'off':>6}  {', '.join(s.hardware_error) or '-'}")
    for servo_id in missing:
        print(f"{servo_id:>3}  missing: no answer to a ping")
    faulty = [s.servo_id for s in found if s.hardware_error or s.model != MODEL_XM430_W350]
    healthy = not missing and not faulty
    print(f"bus {args.port}: {len(found)}/{len(ALL_IDS)} servos answer" + ("" if healthy else
          f"; missing {missing or 'none'}, faulty {faulty or 'none'}"))
    return 0 if healthy else 1


def add_commands(commands) -> None:
    rig_cmd = commands.add_parser("rig", help="the real hardware")
    rig_parts = rig_cmd.add_subparsers(dest="part", required=True)
    check = rig_parts.add_parser("check", help="what is on the Dynamixel bus, and its health")
    check.add_argument("--port", default="/dev/ttyUSB0")
    check.add_argument("--baudrate", type=int, default=BAUDRATE)
    check.set_defaults(run=_rig_check)

    lever_sensor = commands.add_parser("lever-sensor", help="the lever potentiometer link")
    sides = lever_sensor.add_subparsers(dest="side", required=True)
    send = sides.add_parser("send", help="on the Raspberry Pi: read the MCP3001, send over UDP")
    send.add_argument("--to", required=True, help="the host, HOST[:PORT] (port 20000 by default)")
    send.add_argument("--spi-bus", type=int, default=0)
    send.add_argument("--spi-device", type=int, default=0)
    send.add_argument("--rate", type=positive_float, default=10.0, help="readings a second")
    send.set_defaults(run=_lever_send)
    keygen = sides.add_parser("keygen", help="a new shared key for the link: copy the file to the Pi")
    keygen.add_argument("--out", type=path, required=True, dest="key_file", help="the key file to write")
    keygen.add_argument("--force", action="store_true", help="replace an existing key file")
    keygen.set_defaults(run=_keygen)
    listen = sides.add_parser("listen", help="on the host: receive, validate and print the lever angle")
    listen.add_argument("--bind", default="0.0.0.0:20000", help="HOST:PORT to listen on")
    listen.add_argument("--allow", action="append", help="a sender address to accept (repeat; default: any)")
    listen.add_argument("--seconds", type=positive_float, help="stop after this long")
    listen.set_defaults(run=_lever_listen)
    for side in (send, listen):
        side.add_argument("--key", type=path, help="the link's shared key file (mimir lever-sensor keygen)")
        side.add_argument("--insecure", action="store_true",
                          help="no key although the other side is off this machine: anyone on the network can "
                               "send lever readings")
