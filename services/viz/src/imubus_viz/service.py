"""The viz service: subscribes to imu/** and draws every stream of its device in rerun or Foxglove.

Zenoh callbacks only append (key, payload) to a bounded inbox; one worker thread, waking every
WAKE_S rather than for each sample, takes it whole, decodes and does every rerun and Foxglove call,
so a recording is only ever touched from one thread. The worker hands each batch to every outlet
(outlets.py): the live view at the display rate, the .rrd file at its own rate, each gathering its
streams and sending one call per stream per flush.
"""

import argparse
import importlib.util
import json
import math
import os
import re
import shutil
import socket
import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field

import numpy as np
import zenoh

from imubus_contract import codec, keys, messages
from imubus_contract.service import Service, make_parser, port_number, positive_float

from . import display
from .outlets import FILE_GATHER_S, LIVE_GATHER_S, Outlet, RerunDrawer

MODES = ("auto", "spawn", "web", "grpc", "save", "foxglove")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_FOXGLOVE_PORT = 8765
DEFAULT_CONNECT = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
DEFAULT_DISPLAY_RATE_HZ = 30.0
DEFAULT_VIEWER_HISTORY = "10s"
FLUSH_TIMEOUT_S = 2.0
WAKE_S = 0.05  # the worker takes the inbox this often: far below a flush period, far above a sample period
_KINDS = {"raw": messages.Kind.RAW, "calibrated": messages.Kind.CALIBRATED,
          "attitude": messages.Kind.ATTITUDE, "truth": messages.Kind.TRUTH}


def build_parser():
    """The imubus-viz command line."""
    p = make_parser("viz", "Draw every imubus stream of a device (raw, calibrated, each attitude, truth, "
                           "service health) in rerun (a local viewer, a web viewer, a remote viewer or a file) "
                           "or serve them to Foxglove.")
    p.add_argument("--mode", choices=MODES, default="auto",
                   help="auto: spawn where there is a display, else web; spawn: start a local rerun viewer "
                        "(falls back to web, with a warning, when no display is set); web: serve the web "
                        "viewer for a browser; grpc: stream to a running viewer at --connect; save: only "
                        "write --rrd; foxglove: serve the streams over the Foxglove WebSocket protocol")
    p.add_argument("--rrd", metavar="PATH", help="also write everything to this .rrd file (required by --mode save)")
    p.add_argument("--display-rate", type=non_negative_float, default=DEFAULT_DISPLAY_RATE_HZ, metavar="HZ",
                   help="rate of the live view: each stream reduced to min/max envelopes of 1/HZ seconds "
                        "(0: every sample)")
    p.add_argument("--rrd-rate", type=non_negative_float, default=0.0, metavar="HZ",
                   help="rate of the --rrd file, reduced like the live view (0: every sample)")
    p.add_argument("--viewer-history", type=history, default=DEFAULT_VIEWER_HISTORY, metavar="SIZE|DURATION",
                   help="what the viewer's server keeps for a viewer that connects late (web mode; newest data "
                        "first, so it opens at the live edge): a memory size (256MB, 1GiB, 10%%) or a duration "
                        f"(60s, 10min), converted at about {history_bytes_per_s(DEFAULT_DISPLAY_RATE_HZ) // 1000} "
                        "kB/s per 30 Hz of --display-rate")
    p.add_argument("--plot-window", type=positive_float, default=10.0, metavar="SECONDS",
                   help="the rerun plots scroll, showing the last SECONDS before the time cursor")
    p.add_argument("--web-port", type=port_number, default=DEFAULT_WEB_PORT, help="HTTP port of the web viewer (web mode)")
    p.add_argument("--grpc-port", type=port_number, default=DEFAULT_GRPC_PORT,
                   help="port of the rerun gRPC server the viewer reads from (web and spawn modes)")
    p.add_argument("--foxglove-port", type=port_number, default=DEFAULT_FOXGLOVE_PORT,
                   help="port of the Foxglove WebSocket server (foxglove mode)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                   help="address the web viewer, gRPC server and Foxglove server listen on (web and foxglove "
                        "modes); 0.0.0.0 opens them to every network, with no authentication: prefer an SSH "
                        "tunnel, or viz on the laptop as a monitor of the robot's router (docs/viewing.md)")
    p.add_argument("--connect", default=DEFAULT_CONNECT, metavar="URL",
                   help="rerun viewer to stream to (grpc mode), rerun+http://HOST:PORT/proxy")
    p.add_argument("--queue-size", type=int, default=8192, metavar="BATCHES",
                   help="batches waiting to be drawn before new ones are dropped (and counted)")
    return p


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


# What the live view costs the server per second at 30 Hz (raw, calibrated, two attitudes, truth, status),
# measured by bench/viewer.py, with a margin: a duration of history becomes a memory bound through it.
_HISTORY_BYTES_PER_S_AT_30HZ = 60_000
_DURATION_UNITS = {"s": 1, "min": 60, "h": 3600}
_SIZE = re.compile(r"^\d+(\.\d+)?\s*(B|kB|KB|KiB|MB|MiB|GB|GiB|TB|TiB)$|^\d+(\.\d+)?%$")


def history_bytes_per_s(display_rate_hz: float) -> int:
    """Estimated bytes per second the viewer's server buffers at a display rate (Hz; 0: full rate at 1 kHz)."""
    rate = display_rate_hz or 1000.0
    return int(_HISTORY_BYTES_PER_S_AT_30HZ * max(rate, 1.0) / 30.0)


def history(text: str) -> str:
    """An argparse type: a memory size as rerun reads it ('256MB', '10%') or a duration ('60s'), normalised."""
    t = text.strip()
    if history_seconds(t) is not None:
        seconds = history_seconds(t)
        if seconds <= 0:
            raise argparse.ArgumentTypeError(f"a history must be longer than 0 s, got {text!r}")
        return f"{seconds:g}s"
    if _SIZE.match(t):
        return t.replace(" ", "")
    raise argparse.ArgumentTypeError(f"{text!r} is neither a memory size (256MB, 1GiB, 10%) nor a duration "
                                     "(60s, 10min, 1h)")


def history_seconds(text: str) -> float | None:
    """The seconds of a duration ('60s', '10min', '1h'); None if text is not one."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(s|min|h)", text.strip())
    return float(m.group(1)) * _DURATION_UNITS[m.group(2)] if m else None


def server_memory_limit(args) -> str:
    """--viewer-history as the memory size rerun's server takes."""
    seconds = history_seconds(args.viewer_history)
    if seconds is None:
        return args.viewer_history
    return f"{max(1, round(seconds * history_bytes_per_s(args.display_rate) / 1e3))}kB"


def has_display(env=os.environ) -> bool:
    """True when a local window can be opened (DISPLAY or WAYLAND_DISPLAY set)."""
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def free_port() -> int:
    """A TCP port that was free a moment ago on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_executable() -> str | None:
    """The native rerun viewer: the one shipped in the rerun-sdk wheel, so it works without the venv on PATH."""
    try:
        import rerun_cli
    except ImportError:
        return shutil.which("rerun")
    exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    return exe if os.access(exe, os.X_OK) else shutil.which("rerun")


def viewer_url(web_port: int, grpc_url: str, host: str = "127.0.0.1") -> str:
    """The address to open in a browser: the web viewer, told where the gRPC server is."""
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_url, safe=':/')}"


@dataclass
class Outputs:
    """The outlets and whatever must be closed with them."""

    outlets: list = field(default_factory=list)
    recordings: list = field(default_factory=list)
    closers: list = field(default_factory=list)
    url: str | None = None
    rrd: str | None = None  # compacted once it is complete

    def close(self, log) -> None:
        """Flush everything to the sinks, then close them (completing the .rrd file)."""
        for rec in self.recordings:
            try:
                # Bounded: an unreachable remote viewer must not hold up the exit.
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except Exception as e:
                log.warning("rerun flush incomplete: %s", e)
            finally:
                rec.disconnect()
        for close in self.closers:
            close()
        if self.rrd and os.path.exists(self.rrd):
            from .rrd import optimize

            exe = viewer_executable()
            why = optimize(self.rrd, exe) if exe else "the rerun executable is missing"
            if why:
                log.warning("%s left as written, not compacted: %s", self.rrd, why)


def resolve_mode(mode: str, log) -> str:
    """The mode to run: auto and spawn without a display become web."""
    if mode == "auto":
        return "spawn" if has_display() else "web"
    if mode == "spawn" and not has_display():
        print("no display (DISPLAY and WAYLAND_DISPLAY are unset): serving the web viewer instead", flush=True)
        log.warning("no display: falling back from spawn to web mode")
        return "web"
    return mode


def open_outputs(args, log) -> Outputs:
    """The outlets of the chosen mode: the live view at --display-rate, plus the .rrd file at --rrd-rate."""
    import rerun as rr

    from . import layout

    out = Outputs()
    mode = resolve_mode(args.mode, log)
    recording_id = str(uuid.uuid4())  # the live view and the file are one recording, seen twice

    def recording(*sinks):
        rec = rr.RecordingStream("imubus", recording_id=recording_id, make_default=False)
        rec.set_sinks(*sinks, default_blueprint=layout.blueprint(window_s=args.plot_window))
        out.recordings.append(rec)
        return rec

    live = None
    if mode == "spawn":
        rr.spawn(port=args.grpc_port, connect=False, executable_path=viewer_executable(),
                 server_memory_limit=server_memory_limit(args))
        live = recording(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
    elif mode == "grpc":
        live = recording(rr.GrpcSink(args.connect))
    elif mode == "web":
        live = recording(rr.GrpcServerSink(bind_ip=args.bind, port=args.grpc_port,
                                           server_memory_limit=server_memory_limit(args), newest_first=True))
        _serve_web_viewer(args, out)
    elif mode == "foxglove":
        _serve_foxglove(args, out)
    if live is not None:
        out.outlets.append(Outlet("live", RerunDrawer(live, args.plot_window), args.display_rate, LIVE_GATHER_S))
    if args.rrd:
        out.rrd = args.rrd
        out.outlets.append(Outlet("rrd", RerunDrawer(recording(rr.FileSink(args.rrd)), args.plot_window),
                                  args.rrd_rate, FILE_GATHER_S))
    log.info("mode %s at %g Hz%s", mode, args.display_rate,
             f", also writing {args.rrd} at {args.rrd_rate or 'full'} Hz" if args.rrd else "")
    return out


def _serve_web_viewer(args, out: Outputs) -> None:
    import rerun as rr

    from .webproxy import WebViewerProxy

    host = "127.0.0.1" if args.bind in ("0.0.0.0", "::") else args.bind
    grpc_url = f"rerun+http://{host}:{args.grpc_port}/proxy"
    upstream = free_port()
    rr.serve_web_viewer(web_port=upstream, open_browser=False, connect_to=grpc_url)
    proxy = WebViewerProxy(args.bind, args.web_port, upstream, args.grpc_port).start()
    out.closers.append(proxy.close)
    out.url = viewer_url(proxy.port, grpc_url, host)
    print(f"open {out.url} in a browser"
          + (" (from another machine, use this host's address instead of 127.0.0.1)" if host != args.bind else ""),
          flush=True)


def _serve_foxglove(args, out: Outputs) -> None:
    import foxglove

    from .to_foxglove import FoxgloveDrawer

    context = foxglove.Context()  # this server's channels only, not the SDK's global ones
    server = foxglove.start_server(name=f"imubus {args.device}", host=args.bind, port=args.foxglove_port,
                                   context=context)
    out.closers.append(server.stop)
    out.outlets.append(Outlet("foxglove", FoxgloveDrawer(context), args.display_rate, LIVE_GATHER_S))
    host = "127.0.0.1" if args.bind in ("0.0.0.0", "::") else args.bind
    out.url = f"ws://{host}:{server.port}"
    print(f"Foxglove: open a connection to {out.url} (Foxglove WebSocket)", flush=True)


class Dispatcher:
    """Decodes queued samples by key and payload kind and hands them to every outlet (one thread)."""

    def __init__(self, svc: Service, outlets: list[Outlet]):
        self.svc, self.outlets = svc, outlets
        self._pending: dict[tuple[str, str | None], list[bytes]] = {}  # payloads, decoded when gathered
        # Liveliness changes from Zenoh's threads, drawn by flush(): kept apart from the bounded queue so
        # that a service's coming or going is never dropped with the samples of a full queue.
        self._presence: list[tuple[str, bool, int]] = []
        self._presence_lock = threading.Lock()

    def presence(self, key: str, alive: bool) -> None:
        """A liveliness token imu/<device>/alive/<service> was declared (alive) or withdrawn; from any thread."""
        try:
            device, _, service = keys.parse(key)
        except ValueError:
            return
        if device == self.svc.device and service:
            with self._presence_lock:
                self._presence.append((service, alive, time.time_ns()))  # when it happened, not when drawn

    def handle(self, key: str, payload: bytes) -> None:
        """One Zenoh sample: dispatch it, counting and logging anything unusable."""
        svc = self.svc
        try:
            device, kind, name = keys.parse(key)
        except ValueError as e:
            svc.drop("bad_key", str(e))
            return
        if device != svc.device:
            svc.count("ignored_other_device")
            return
        if kind == "status":
            self._status(name or "?", payload)
        elif kind in _KINDS:
            self._batch(kind, name, payload)
        else:
            svc.count("ignored_key")

    def _status(self, service: str, payload: bytes) -> None:
        try:
            report = json.loads(bytes(payload))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            self.svc.drop("bad_json", f"status of {service}: {e}")
            return
        if not isinstance(report, dict):
            self.svc.drop("bad_json", f"status of {service} is not a JSON object")
            return
        for outlet in self.outlets:
            try:
                outlet.drawer.status(service, report)
            except Exception as e:  # drawing the health view must not end the drawing
                self.svc.drop("render", f"status of {service} ({outlet.name}): {type(e).__name__}: {e}")
        self.svc.count("status_reports")

    def _batch(self, kind: str, name: str | None, payload: bytes) -> None:
        if kind == "attitude" and name is None:
            self.svc.drop("bad_key", "attitude key without an algorithm name")
            return
        self._pending.setdefault((kind, name), []).append(payload)

    def gather(self) -> None:
        """Hand what arrived since the last call to every outlet, one batch per stream, counting it once.

        Per-sample work is done here on whole streams: at 1 kHz with one sample per message, per-message
        numpy calls would cost more than the drawing.
        """
        pending, self._pending = self._pending, {}
        for (kind, name), payloads in pending.items():
            batch, errors = codec.decode_many(payloads, _KINDS[kind])
            for e in errors:
                self.svc.drop("decode", f"{kind}{'/' + name if name else ''}: {e}")
            good = display.drawable(kind, batch)
            skipped = len(batch) - int(np.count_nonzero(good))
            if skipped:
                self.svc.drop("nonfinite", f"{kind}{'/' + name if name else ''}: {skipped} samples with a "
                                           f"non-finite quaternion", skipped)
                batch = batch[good]
            self.svc.count(f"{kind}_samples", len(batch))
            if len(batch):
                self.svc.observe_latency(batch["t_host_ns"].astype(np.int64))
                for outlet in self.outlets:
                    outlet.add(kind, name, batch)

    def flush(self, outlet: Outlet, final: bool = False) -> None:
        """Draw the services that came or went, then the outlet's gathered streams, one call per stream."""
        with self._presence_lock:
            presence, self._presence = self._presence, []
        for service, alive, t_ns in presence:
            for o in self.outlets:
                try:
                    o.drawer.liveliness(service, alive, t_ns)
                except Exception as e:  # drawing the health view must not end the drawing
                    self.svc.drop("render", f"liveliness of {service} ({o.name}): {type(e).__name__}: {e}")
        for kind, name, rows in outlet.take(final):
            try:
                outlet.drawer.draw(kind, name, rows)
            except Exception as e:  # one bad stream must not end the drawing
                self.svc.drop("render", f"{kind} ({outlet.name}): {type(e).__name__}: {e}")


class Inbox:
    """A bounded list of (key, payload) filled from Zenoh's threads and taken whole by the worker."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.closed = threading.Event()
        self._items: list = []
        self._lock = threading.Lock()

    def put(self, item) -> bool:
        """Append item; False (and nothing kept) when the inbox is full."""
        with self._lock:
            if len(self._items) >= self.capacity:
                return False
            self._items.append(item)
            return True

    def take(self) -> list:
        """Everything put since the last take, oldest first."""
        with self._lock:
            items, self._items = self._items, []
        return items


def _work(inbox: Inbox, dispatcher: Dispatcher, svc: Service) -> None:
    gather_s = min([LIVE_GATHER_S] + [o.gather_s for o in dispatcher.outlets])
    deadlines = [time.monotonic() + o.gather_s for o in dispatcher.outlets]
    next_gather = time.monotonic() + gather_s
    while True:
        # Waking on a period, not per sample: at 1 kHz a wake-up per sample cost more than its decoding.
        closing = inbox.closed.wait(max(0.0, min(deadlines + [next_gather, time.monotonic() + WAKE_S])
                                         - time.monotonic()))
        for item in inbox.take():
            try:
                dispatcher.handle(*item)
            except Exception as e:  # one bad sample must not end the drawing
                svc.drop("render", f"{type(e).__name__}: {e}")
        if closing:
            dispatcher.gather()
            for o in dispatcher.outlets:
                dispatcher.flush(o, final=True)
            return
        now = time.monotonic()
        if now >= next_gather:
            dispatcher.gather()
            next_gather = now + gather_s
        for i, o in enumerate(dispatcher.outlets):
            if now >= deadlines[i]:
                dispatcher.flush(o)
                deadlines[i] = now + o.gather_s


def configure(args) -> None:
    """Check that the options go together; ValueError if not."""
    if args.mode == "save" and not args.rrd:
        raise ValueError("--mode save needs --rrd PATH")
    if args.queue_size < 1:
        raise ValueError("--queue-size must be at least 1")
    if args.mode == "foxglove" and importlib.util.find_spec("foxglove") is None:
        raise ValueError("--mode foxglove needs the foxglove-sdk package (pip install foxglove-sdk)")


def main(argv=None) -> int:
    """Run imubus-viz; returns the exit code (0 on a clean stop)."""
    from .privacy import disable_rerun_analytics

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        configure(args)
    except ValueError as e:
        return parser.fail(str(e))
    disable_rerun_analytics()  # before rerun starts anything, see privacy.py
    with Service("viz", args) as svc:
        try:
            out = open_outputs(args, svc.log)
        except Exception as e:
            svc.log.error("cannot start the viewer: %s", e)
            return 1
        svc.detail = {"mode": args.mode, "rrd": args.rrd, "url": out.url, "display_rate_hz": args.display_rate}
        inbox = Inbox(args.queue_size)

        def on_sample(sample) -> None:
            try:
                if not inbox.put((str(sample.key_expr), codec.payload_of(sample))):
                    svc.drop("queue_full", f"drawing falls behind; queue of {args.queue_size} batches is full")
            except codec.CodecError as e:
                svc.drop("oversized", str(e))

        dispatcher = Dispatcher(svc, out.outlets)
        worker = threading.Thread(target=_work, args=(inbox, dispatcher, svc), name="viz-worker")
        worker.start()
        subs = [svc.session.declare_subscriber(keys.ALL, on_sample),
                svc.session.liveliness().declare_subscriber(
                    keys.alive(svc.device, keys.ANY), history=True,
                    handler=lambda s: dispatcher.presence(str(s.key_expr), s.kind == zenoh.SampleKind.PUT))]
        try:
            svc.wait()
        finally:
            for sub in subs:
                sub.undeclare()
            inbox.closed.set()
            worker.join(timeout=10)
            out.close(svc.log)
    return 0
