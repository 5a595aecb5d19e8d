"""The web viewer's front door: forwards to rerun's local web-viewer server and keeps the browser offline.

rerun's packaged web viewer is served from the wheel, but the page it serves would still reach
out from the browser (web fonts from Google, and usage analytics posted by the viewer itself).
Every response passing through here carries a Content-Security-Policy that lets the page load
only from this server and talk only to the rerun gRPC port, so nothing leaves for the internet.
"""

import http.client
import http.server
import threading

_HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "te", "trailer", "upgrade",
               "proxy-authorization", "proxy-authenticate", "content-security-policy"}


def content_security_policy(grpc_port: int) -> str:
    """A policy that allows this origin and the gRPC server on any host of the given port, nothing else."""
    grpc = f"http://*:{grpc_port} https://*:{grpc_port}"
    # Inline scripts, eval and wasm stay allowed: the policy is about where data may go, not what runs.
    return (f"default-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' data: blob: {grpc}; "
            f"connect-src 'self' data: blob: {grpc}")


class WebViewerProxy:
    """An HTTP server on (host, port) forwarding GET/HEAD to 127.0.0.1:upstream_port with a CSP added."""

    def __init__(self, host: str, port: int, upstream_port: int, grpc_port: int, timeout_s: float = 10.0):
        policy = content_security_policy(grpc_port)

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def do_GET(self):  # noqa: N802 (http.server's naming)
                self._forward(body=True)

            def do_HEAD(self):  # noqa: N802
                self._forward(body=False)

            def _forward(self, body: bool):
                conn = http.client.HTTPConnection("127.0.0.1", upstream_port, timeout=timeout_s)
                try:
                    conn.request("GET", self.path)
                    up = conn.getresponse()
                    data = up.read()  # the viewer's files are few and served once per page load
                except OSError as e:
                    self.send_error(502, f"web viewer unavailable: {e}")
                    return
                finally:
                    conn.close()
                self.send_response(up.status)
                for k, v in up.getheaders():
                    if k.lower() not in _HOP_BY_HOP and k.lower() != "content-length":
                        self.send_header(k, v)
                self.send_header("Content-Length", str(len(data)))
                self.send_header("Content-Security-Policy", policy)
                self.end_headers()
                if body:
                    self.wfile.write(data)

            def log_message(self, *args):  # requests are not worth a log line each
                pass

        self._server = http.server.ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="viz-web", daemon=True)

    @property
    def port(self) -> int:
        """The port actually bound (useful with port 0)."""
        return self._server.server_address[1]

    def start(self) -> "WebViewerProxy":
        """Start serving in a background thread."""
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the port."""
        self._server.shutdown()
        self._server.server_close()
