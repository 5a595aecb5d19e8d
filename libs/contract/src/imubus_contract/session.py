"""Zenoh session set-up from one place: flags, then environment, then a config file, then defaults.

Local default: a peer on loopback with multicast scouting off, listening on an ephemeral port
and connecting to the rendezvous at tcp/127.0.0.1:7447 (`imubus up` or a zenohd router);
gossip over that link lets the peers find each other.
"""

import argparse
import json
import os

import zenoh

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


def _split(value: str | None) -> list[str] | None:
    """'a,b' -> ['a', 'b']; 'none' or '' -> []; None -> None (unset)."""
    if value is None:
        return None
    if value.strip().lower() in ("", "none"):
        return []
    return [v.strip() for v in value.split(",") if v.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the --zenoh-* options shared by every imubus command."""
    g = parser.add_argument_group("zenoh", "session set-up (each also read from IMUBUS_ZENOH_<NAME>)")
    g.add_argument("--zenoh-mode", choices=MODES, help="session mode (env IMUBUS_ZENOH_MODE; default peer)")
    g.add_argument("--zenoh-connect", metavar="ENDPOINTS",
                   help=f"comma-separated endpoints to connect to, or 'none' (env IMUBUS_ZENOH_CONNECT; "
                        f"default {DEFAULT_RENDEZVOUS})")
    g.add_argument("--zenoh-listen", metavar="ENDPOINTS",
                   help="comma-separated endpoints to listen on, or 'none' (env IMUBUS_ZENOH_LISTEN; "
                        "default tcp/127.0.0.1:0 for a peer, none for a client)")
    g.add_argument("--zenoh-multicast", action="store_true", default=None,
                   help="enable multicast scouting (env IMUBUS_ZENOH_MULTICAST=1; default off)")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a zenoh JSON5 config file as the base (env IMUBUS_ZENOH_CONFIG)")


def _setting(args, name: str):
    value = getattr(args, f"zenoh_{name}", None) if args is not None else None
    return value if value is not None else os.environ.get(f"IMUBUS_ZENOH_{name.upper()}")


def build_config(args: argparse.Namespace | None = None) -> zenoh.Config:
    """A zenoh.Config from the parsed --zenoh-* options and IMUBUS_ZENOH_* environment."""
    path = _setting(args, "config")
    config = zenoh.Config.from_file(path) if path else zenoh.Config()
    mode = _setting(args, "mode") or ("peer" if not path else None)
    if mode is not None:
        if mode not in MODES:
            raise ValueError(f"zenoh mode {mode!r} is not one of {', '.join(MODES)}")
        config.insert_json5("mode", json.dumps(mode))
    connect = _split(_setting(args, "connect"))
    listen = _split(_setting(args, "listen"))
    if not path:
        if connect is None:
            connect = [] if mode == "router" else [DEFAULT_RENDEZVOUS]
        if listen is None:
            listen = {"peer": ["tcp/127.0.0.1:0"], "router": [DEFAULT_RENDEZVOUS], "client": []}[mode]
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    multicast = _setting(args, "multicast")
    if multicast is not None or not path:
        on = multicast is True or str(multicast).lower() in ("1", "true", "yes", "on")
        config.insert_json5("scouting/multicast/enabled", json.dumps(on))
    return config


def open_session(args: argparse.Namespace | None = None) -> zenoh.Session:
    """Open a Zenoh session configured by build_config()."""
    return zenoh.open(build_config(args))


def zenoh_argv(mode: str | None = None, connect: list[str] | None = None, listen: list[str] | None = None) -> list[str]:
    """The command-line flags that reproduce a session set-up in a child process."""
    argv = []
    if mode:
        argv += ["--zenoh-mode", mode]
    if connect is not None:
        argv += ["--zenoh-connect", ",".join(connect) or "none"]
    if listen is not None:
        argv += ["--zenoh-listen", ",".join(listen) or "none"]
    return argv
