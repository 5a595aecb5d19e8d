"""Session set-up from flags, environment and files; the service runtime over a real session."""

import argparse
import json
import subprocess
import sys
import textwrap

import pytest

from conftest import stop_service, wait_until
from imubus_contract import keys, session


def _config(argv, monkeypatch, env=None):
    for k in ("MODE", "CONNECT", "LISTEN", "MULTICAST", "CONFIG"):
        monkeypatch.delenv(f"IMUBUS_ZENOH_{k}", raising=False)
    for k, v in (env or {}).items():
        monkeypatch.setenv(k, v)
    p = argparse.ArgumentParser()
    session.add_arguments(p)
    c = session.build_config(p.parse_args(argv))
    return {k: json.loads(c.get_json(k)) for k in
            ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled")}


def test_local_default_is_a_loopback_peer_without_multicast(monkeypatch):
    assert _config([], monkeypatch) == {
        "mode": "peer", "connect/endpoints": ["tcp/127.0.0.1:7447"],
        "listen/endpoints": ["tcp/127.0.0.1:0"], "scouting/multicast/enabled": False}


def test_client_of_a_router(monkeypatch):
    c = _config(["--zenoh-mode", "client", "--zenoh-connect", "tcp/zenohd:7447"], monkeypatch)
    assert c["mode"] == "client" and c["connect/endpoints"] == ["tcp/zenohd:7447"]
    assert c["listen/endpoints"] == []


def test_flags_override_environment(monkeypatch):
    env = {"IMUBUS_ZENOH_CONNECT": "tcp/10.0.0.1:7447", "IMUBUS_ZENOH_MODE": "client",
           "IMUBUS_ZENOH_MULTICAST": "1"}
    c = _config([], monkeypatch, env)
    assert c["mode"] == "client" and c["connect/endpoints"] == ["tcp/10.0.0.1:7447"]
    assert c["scouting/multicast/enabled"] is True
    c = _config(["--zenoh-connect", "tcp/127.0.0.1:1,tcp/127.0.0.1:2", "--zenoh-mode", "peer"], monkeypatch, env)
    assert c["mode"] == "peer" and c["connect/endpoints"] == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


def test_config_file_is_the_base(tmp_path, monkeypatch):
    f = tmp_path / "z.json5"
    f.write_text('{mode: "client", connect: {endpoints: ["tcp/192.0.2.1:7447"]}}')
    c = _config(["--zenoh-config", str(f)], monkeypatch)
    assert c["mode"] == "client" and c["connect/endpoints"] == ["tcp/192.0.2.1:7447"]
    c = _config(["--zenoh-config", str(f), "--zenoh-connect", "none"], monkeypatch)
    assert c["connect/endpoints"] == []


def test_bad_mode_is_refused(monkeypatch):
    monkeypatch.setenv("IMUBUS_ZENOH_MODE", "bogus")
    with pytest.raises(ValueError, match="bogus"):
        session.build_config(None)


SERVICE = textwrap.dedent("""
    import sys
    from imubus_contract.service import Service, make_parser
    args = make_parser("probe", "a test service").parse_args(sys.argv[1:])
    with Service("probe", args) as svc:
        svc.count("ticks", 3)
        svc.drop("decode", "bad payload")
        svc.state = "running"
        print("ready", flush=True)
        svc.wait()
""")


def test_service_reports_status_liveliness_and_stops_cleanly(rendezvous):
    reports, alive = [], []
    s = rendezvous.session
    sub = s.declare_subscriber(keys.status("test0", "probe"), lambda smp: reports.append(json.loads(smp.payload.to_string())))
    live = s.liveliness().declare_subscriber(keys.alive("test0", "*"), lambda smp: alive.append((str(smp.key_expr), str(smp.kind))))
    proc = subprocess.Popen([sys.executable, "-c", SERVICE, *rendezvous.service_args(), "--status-period", "0.2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: any(r["state"] == "running" for r in reports), what="a running status report")
        report = next(r for r in reports if r["state"] == "running")
        assert report["service"] == "probe" and report["device"] == "test0" and report["pid"] == proc.pid
        assert report["counters"] == {"ticks": 3, "dropped_decode": 1}
        assert (keys.alive("test0", "probe"), "SampleKind.PUT") in alive
    finally:
        code, out, err = stop_service(proc)
    assert code == 0, err
    wait_until(lambda: reports[-1]["state"] == "stopped", what="the final stopped report")
    wait_until(lambda: (keys.alive("test0", "probe"), "SampleKind.DELETE") in alive, what="the liveliness token to go")
    assert "dropped (decode, 1 so far): bad payload" in err
    sub.undeclare()
    live.undeclare()
