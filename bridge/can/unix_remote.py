"""python-can-remote's server on the unix bus, for foreign ``remote`` clients (``bus.remote_port``).

``python -m bridge.can.unix_remote -c DIR -H HOST -p PORT --send-timeout S`` serves
python-can-remote's WebSocket protocol on HOST:PORT; each client it accepts becomes one node of
the unix bus in DIR (:mod:`bridge.can.unix_bus`), as with ``python -m can_remote -i unix_dgram``,
but with the run's ``bus.send_timeout_s``: in lockstep a client's frames wait for a full peer
-- the trace's node -- as every other node's do, instead of being dropped for it (a foreign
client's frame missing from the trace, 59 of 60, issue 16 item 7).
"""

from __future__ import annotations

import argparse
import sys

from can_remote import RemoteServer

from bridge.can.unix_bus import INTERFACE


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.can.unix_remote", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-c", "--channel", required=True, help="the bus directory")
    parser.add_argument("-H", "--host", required=True, help="address to listen on")
    parser.add_argument("-p", "--port", type=int, required=True, help="TCP port")
    parser.add_argument("--send-timeout", type=float, default=0.0, metavar="S",
                        help="a client's node waits this long for a full peer [s]")
    args = parser.parse_args(argv)
    server = RemoteServer(args.host, args.port, bustype=INTERFACE, channel=args.channel,
                          send_timeout=args.send_timeout)
    print(f"python-can-remote server on {args.host}:{args.port} for the unix bus "
          f"{args.channel} (send timeout {args.send_timeout} s)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
