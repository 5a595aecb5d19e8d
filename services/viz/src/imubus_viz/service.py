"""The viz service: subscribes to imu/** and draws every stream of its device in rerun.

Zenoh callbacks only enqueue (key, payload) on a bounded queue; one worker thread decodes and
does every rerun call, so the recording is only ever touched from one thread. The worker gathers
the batches of each stream for a short period and sends them to rerun together: rerun's cost
(and the .rrd's size) is per call, and single-sample batches at 200 Hz would make both explode.
"""

import json
import os
import queue
import shutil
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass, field

import numpy as np
import zenoh

from imubus_contract import codec, keys, messages
from imubus_contract.service import Service, make_parser, port_number

MODES = ("auto", "spawn", "web", "grpc", "save")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_CONNECT = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
FLUSH_TIMEOUT_S = 2.0
GATHER_S = 0.1  # how long batches of one stream are gathered before they go to rerun
_KINDS = {"raw": messages.Kind.RAW, "calibrated": messages.Kind.CALIBRATED,
          "attitude": messages.Kind.ATTITUDE, "truth": messages.Kind.TRUTH}


def build_parser():
    """The imubus-viz command line."""
    p = make_parser("viz", "Draw every imubus stream of a device (raw, calibrated, each attitude, truth, "
                           "service health) in rerun: a local viewer, a web viewer, a remote viewer or a file.")
    p.add_argument("--mode", choices=MODES, default="auto",
                   help="auto: spawn where there is a display, else web; spawn: start a local rerun viewer "
                        "(falls back to web, with a warning, when no display is set); web: serve the web "
                        "viewer for a browser; grpc: stream to a running viewer at --connect; save: only "
                        "write --rrd")
    p.add_argument("--rrd", metavar="PATH", help="also write everything to this .rrd file (required by --mode save)")
    p.add_argument("--web-port", type=port_number, default=DEFAULT_WEB_PORT, help="HTTP port of the web viewer (web mode)")
    p.add_argument("--grpc-port", type=port_number, default=DEFAULT_GRPC_PORT,
                   help="port of the rerun gRPC server the viewer reads from (web and spawn modes)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                   help="address the web viewer and gRPC server listen on (web mode); 0.0.0.0 opens them to "
                        "every network, with no authentication: prefer an SSH tunnel, or viz on the laptop as a "
                        "monitor of the robot's router (docs/deployment.md)")
    p.add_argument("--connect", default=DEFAULT_CONNECT, metavar="URL",
                   help="rerun viewer to stream to (grpc mode), rerun+http://HOST:PORT/proxy")
    p.add_argument("--queue-size", type=int, default=1024, metavar="BATCHES",
                   help="batches waiting to be drawn before new ones are dropped (and counted)")
    return p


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
    """The recording and whatever must be closed with it."""

    rec: object
    closers: list = field(default_factory=list)
    url: str | None = None

    def close(self, log) -> None:
        """Flush everything to the sinks, then close them (completing the .rrd file)."""
        try:
            # Bounded: an unreachable remote viewer must not hold up the exit.
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as e:
            log.warning("rerun flush incomplete: %s", e)
        finally:
            self.rec.disconnect()
            for close in self.closers:
                close()


def open_outputs(args, log) -> Outputs:
    """Create the recording and its sinks for the chosen mode (plus a file sink with --rrd)."""
    import rerun as rr

    from . import layout
    from .webproxy import WebViewerProxy

    rec = rr.RecordingStream("imubus", make_default=False)
    sinks, out = [], Outputs(rec)
    if args.rrd:
        sinks.append(rr.FileSink(args.rrd))
    mode = args.mode
    if mode == "auto":
        mode = "spawn" if has_display() else "web"
    elif mode == "spawn" and not has_display():
        print("no display (DISPLAY and WAYLAND_DISPLAY are unset): serving the web viewer instead", flush=True)
        log.warning("no display: falling back from spawn to web mode")
        mode = "web"
    if mode == "spawn":
        rr.spawn(port=args.grpc_port, connect=False, executable_path=viewer_executable(), recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
    elif mode == "grpc":
        sinks.append(rr.GrpcSink(args.connect))
    elif mode == "web":
        server = rr.GrpcServerSink(bind_ip=args.bind, port=args.grpc_port)
        sinks.append(server)
    rec.set_sinks(*sinks, default_blueprint=layout.blueprint())
    if mode == "web":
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
    log.info("rerun mode %s%s", mode, f", also writing {args.rrd}" if args.rrd else "")
    return out


class Dispatcher:
    """Decodes queued samples by key and payload kind and hands them to the rerun mapping (one thread)."""

    def __init__(self, svc: Service, rec):
        from . import layout
        from .to_rerun import RerunMapper

        self.svc, self.rec, self._layout = svc, rec, layout
        self.mapper = RerunMapper(rec)
        self._pending: dict[tuple[str, str | None], list[np.ndarray]] = {}
        # Liveliness changes from Zenoh's threads, drawn by flush(): kept apart from the bounded queue so
        # that a service's coming or going is never dropped with the samples of a full queue.
        self._presence: list[tuple[str, bool]] = []
        self._presence_lock = threading.Lock()

    def presence(self, key: str, alive: bool) -> None:
        """A liveliness token imu/<device>/alive/<service> was declared (alive) or withdrawn; from any thread."""
        try:
            device, _, service = keys.parse(key)
        except ValueError:
            return
        if device == self.svc.device and service:
            with self._presence_lock:
                self._presence.append((service, alive))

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
        self.mapper.status(service, report)
        self.svc.count("status_reports")

    def _batch(self, kind: str, name: str | None, payload: bytes) -> None:
        try:
            _, batch = codec.decode(payload, expected=_KINDS[kind])
        except codec.CodecError as e:
            self.svc.drop("decode", f"{kind}{'/' + name if name else ''}: {e}")
            return
        if kind == "attitude" and name is None:
            self.svc.drop("bad_key", "attitude key without an algorithm name")
            return
        self._pending.setdefault((kind, name), []).append(batch)

    def flush(self) -> None:
        """Draw the services that came or went, then send the gathered batches of every stream, one call per stream."""
        with self._presence_lock:
            presence, self._presence = self._presence, []
        for service, alive in presence:
            try:
                self.mapper.liveliness(service, alive)
            except Exception as e:  # drawing the health view must not end the drawing
                self.svc.drop("render", f"liveliness of {service}: {type(e).__name__}: {e}")
        pending, self._pending = self._pending, {}
        for (kind, name), batches in pending.items():
            try:
                self._draw(kind, name, np.concatenate(batches))
            except Exception as e:  # one bad stream must not end the drawing
                self.svc.drop("render", f"{kind}: {type(e).__name__}: {e}")

    def _draw(self, kind: str, name: str | None, batch: np.ndarray) -> None:
        svc, m = self.svc, self.mapper
        before = (len(m.algorithms), m.has_truth)
        skipped = 0
        if kind == "raw":
            written = m.raw(batch)
        elif kind == "calibrated":
            written = m.calibrated(batch)
        elif kind == "attitude":
            written, skipped = m.attitude(name, batch)
        else:
            written, skipped = m.truth(batch)
        if skipped:
            svc.drop("nonfinite", f"{kind}{'/' + name if name else ''}: {skipped} samples with a non-finite quaternion",
                     skipped)
        svc.count(f"{kind}_samples", written)
        if len(batch):
            svc.observe_latency(batch["t_host_ns"].astype(np.int64))
        if (len(m.algorithms), m.has_truth) != before:
            # A new stream: extend the layout with its views.
            self.rec.send_blueprint(self._layout.blueprint(m.algorithms, m.has_truth))


def _work(q: queue.Queue, dispatcher: Dispatcher, svc: Service) -> None:
    deadline = time.monotonic() + GATHER_S
    while True:
        try:
            item = q.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            item = ()
        if item is None:
            dispatcher.flush()
            return
        if item:
            try:
                dispatcher.handle(*item)
            except Exception as e:  # one bad sample must not end the drawing
                svc.drop("render", f"{type(e).__name__}: {e}")
        if time.monotonic() >= deadline:
            dispatcher.flush()
            deadline = time.monotonic() + GATHER_S


def configure(args) -> None:
    """Check that the options go together; ValueError if not."""
    if args.mode == "save" and not args.rrd:
        raise ValueError("--mode save needs --rrd PATH")
    if args.queue_size < 1:
        raise ValueError("--queue-size must be at least 1")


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
            svc.log.error("cannot start rerun: %s", e)
            return 1
        svc.detail = {"mode": args.mode, "rrd": args.rrd, "url": out.url}
        q: queue.Queue = queue.Queue(maxsize=args.queue_size)

        def on_sample(sample) -> None:
            try:
                q.put_nowait((str(sample.key_expr), codec.payload_of(sample)))
            except codec.CodecError as e:
                svc.drop("oversized", str(e))
            except queue.Full:
                svc.drop("queue_full", f"drawing falls behind; queue of {args.queue_size} batches is full")

        dispatcher = Dispatcher(svc, out.rec)
        worker = threading.Thread(target=_work, args=(q, dispatcher, svc), name="viz-worker")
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
            q.put(None)
            worker.join(timeout=10)
            out.close(svc.log)
    return 0
