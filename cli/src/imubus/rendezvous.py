"""Where `imubus up`'s services meet: a plain peer rendezvous on loopback, or a secured router.

Plain: up's own session is a peer listening on tcp/127.0.0.1:PORT with multicast off; the
services are peers that connect to it and find each other by gossip.
Secure (--secure DIR, from `imubus secure init`): a router listening on TLS with authentication
and access control by role, eclipse-zenoh's own in this process or zenohd; the services are its
clients with the pipeline role.
"""

import argparse
import ipaddress
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import zenoh
from imubus_contract import secure, session

LOCAL = ("127.0.0.1", "::1", "localhost")
ZENOHD_START_S = 10.0


def _host(address: str) -> str:
    """An address as it goes into an endpoint: IPv6 in brackets."""
    try:
        return f"[{address}]" if ipaddress.ip_address(address).version == 6 else address
    except ValueError:
        return address


class Plain:
    """The loopback peer rendezvous (no authentication: anyone on this machine can join)."""

    def __init__(self, port: int):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = None

    def open(self) -> None:
        """Listen; exits with one line when the port is taken."""
        config = session.build_config(argparse.Namespace(
            zenoh_mode="peer", zenoh_listen=self.endpoint, zenoh_connect="none", zenoh_multicast=None,
            zenoh_config=None))
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as e:
            raise SystemExit(f"imubus up: cannot listen on {self.endpoint} ({e}); is another imubus up or a "
                             "zenohd running? Choose another --zenoh-port.") from None

    def service_argv(self) -> list[str]:
        """The --zenoh-* flags of every service."""
        return session.zenoh_argv(mode="peer", connect=[self.endpoint], listen=["tcp/127.0.0.1:0"])

    def describe(self) -> str:
        return f"zenoh rendezvous {self.endpoint}"

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


class Secure:
    """A router on TLS with authentication and access control; the services join it as the pipeline role."""

    def __init__(self, directory, port: int, listen: list[str], zenohd: str | None = None):
        self.directory = secure.check(directory).resolve()
        names = secure.certificate_names(self.directory)
        self.connect_host = next((a for a in listen if a not in ("0.0.0.0", "::")), "localhost")
        if self.connect_host in LOCAL:
            self.connect_host = "localhost"
        if self.connect_host not in names:
            raise secure.SecureError(f"the router's certificate in {self.directory} does not name "
                                     f"{self.connect_host} (it names {', '.join(names)}): run imubus secure init "
                                     f"{directory} --host {self.connect_host} --force")
        self.endpoints = [f"tls/{_host(a)}:{port}" for a in listen]
        self.connect = f"tls/{_host(self.connect_host)}:{port}"
        self.zenohd = zenohd and shutil.which(zenohd)
        if zenohd and not self.zenohd:
            raise secure.SecureError(f"--zenohd {zenohd}: not found (cargo install zenohd --version 1.10.2 --locked)")
        self.session = None
        self._zenohd = None
        self._tmp = None

    def open(self) -> None:
        """Start the router (and up's own session on it); exits with one line when it cannot."""
        config = zenoh.Config.from_file(str(self.directory / "router.json5"))
        config.insert_json5("listen/endpoints", json.dumps(self.endpoints))
        try:
            if self.zenohd:
                self._start_zenohd()
                self.session = zenoh.open(self._client_config())
            else:
                self.session = zenoh.open(config)
        except (zenoh.ZError, secure.SecureError) as e:
            self.close()
            raise SystemExit(f"imubus up: cannot open the secure router on {', '.join(self.endpoints)} ({e}); "
                             "is the port taken? Choose another --zenoh-port.") from None

    def _client_config(self) -> zenoh.Config:
        config = zenoh.Config.from_file(str(self.directory / "pipeline.json5"))
        config.insert_json5("connect/endpoints", json.dumps([self.connect]))
        return config

    def _start_zenohd(self) -> None:
        """zenohd with router.json5, listening where --listen says; waits until it accepts clients."""
        self._tmp = tempfile.TemporaryDirectory(prefix="imubus-zenohd-")
        text = (self.directory / "router.json5").read_text()
        config = json.loads("\n".join(line for line in text.splitlines() if not line.startswith("//")))
        config["listen"]["endpoints"] = self.endpoints
        path = Path(self._tmp.name) / "router.json5"
        path.write_text(json.dumps(config))
        log = open(Path(self._tmp.name) / "zenohd.log", "wb")
        self._zenohd = subprocess.Popen([self.zenohd, "-c", str(path), "--rest-http-port", "none"], stdout=log,
                                        stderr=subprocess.STDOUT,
                                        preexec_fn=os.setsid)
        deadline = time.monotonic() + ZENOHD_START_S
        while time.monotonic() < deadline:
            if self._zenohd.poll() is not None:
                raise secure.SecureError(f"zenohd exited with code {self._zenohd.returncode}: "
                                         f"{(Path(self._tmp.name) / 'zenohd.log').read_text()[-500:]}")
            try:
                zenoh.open(self._client_config()).close()
                return
            except zenoh.ZError:
                time.sleep(0.1)
        raise secure.SecureError(f"zenohd did not accept a client within {ZENOHD_START_S:.0f} s")

    def service_argv(self) -> list[str]:
        """The --zenoh-* flags of every service: clients of the router, with the pipeline role."""
        return ["--zenoh-config", str(self.directory / "pipeline.json5"), "--zenoh-mode", "client",
                "--zenoh-connect", self.connect]

    def describe(self) -> str:
        kind = "zenohd" if self._zenohd else "router"
        return (f"secure {kind} on {', '.join(self.endpoints)} (TLS, authentication, access control); "
                f"monitors join with --zenoh-config {self.directory / 'monitor.json5'} "
                f"--zenoh-connect {self.connect}")

    def close(self) -> None:
        if getattr(self, "session", None) is not None:
            self.session.close()
        if self._zenohd is not None and self._zenohd.poll() is None:
            self._zenohd.terminate()
            try:
                self._zenohd.wait(5)
            except subprocess.TimeoutExpired:
                self._zenohd.kill()
        if self._tmp is not None:
            self._tmp.cleanup()


def bus_for(args) -> Plain | Secure:
    """The rendezvous `up`'s options ask for, checked but not opened yet (SecureError if unusable)."""
    if not args.secure:
        return Plain(args.zenoh_port)
    return Secure(args.secure, args.zenoh_port, args.listen, args.zenohd)
