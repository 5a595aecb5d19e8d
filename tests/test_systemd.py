"""deploy/systemd: units a companion computer without Docker runs the secured deployment with."""

import configparser
import shlex
import shutil
import subprocess
import sys

import pytest

from conftest import REPO
from imubus_acquire import service as acquire_cli
from imubus_calibrate import cli as calibrate_cli
from imubus_contract.service import raising_errors
from imubus_fuse import cli as fuse_cli

UNITS = REPO / "deploy" / "systemd"
SERVICES = {"acquire": acquire_cli, "calibrate": calibrate_cli, "fuse": fuse_cli}
VENV_BIN = "/opt/imubus/venv/bin/"


def unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=True, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read(UNITS / name)
    return parser


def environment() -> dict[str, str]:
    return dict(line.split("=", 1) for line in (UNITS / "imubus.env").read_text().splitlines()
                if line and not line.startswith("#"))


@pytest.mark.parametrize("name", ["imubus-router.service", *(f"imubus-{s}.service" for s in SERVICES)])
def test_every_unit_restarts_as_the_imubus_user(name):
    service = unit(name)["Service"]
    assert service["User"] == "imubus" and service["Restart"] == "on-failure"
    assert service["NoNewPrivileges"] == "true" and service["ProtectSystem"] == "strict"
    assert unit(name)["Install"]["WantedBy"] == "imubus.target"


def test_the_router_runs_the_secure_config():
    argv = shlex.split(unit("imubus-router.service")["Service"]["ExecStart"])
    assert argv[0].endswith("/zenohd") and argv[argv.index("-c") + 1] == "/etc/imubus/secure/router.json5"


@pytest.mark.parametrize("svc", SERVICES)
def test_each_service_is_a_pipeline_client_and_its_command_is_valid(svc, monkeypatch):
    service = unit(f"imubus-{svc}.service")
    assert service["Unit"]["Requires"] == "imubus-router.service"
    assert service["Service"]["EnvironmentFile"] == "/etc/imubus/imubus.env"
    argv = shlex.split(service["Service"]["ExecStart"])
    assert argv[0] == f"{VENV_BIN}imubus-{svc}"
    for key, value in environment().items():
        monkeypatch.setenv(key, value)
    args = raising_errors(SERVICES[svc].build_parser()).parse_args(argv[1:])  # its own parser accepts it
    SERVICES[svc].configure(args)
    assert (args.zenoh_config, args.zenoh_mode, args.zenoh_connect) == (None, None, None)  # all from the env file
    env = environment()
    assert env["IMUBUS_ZENOH_CONFIG"] == "/etc/imubus/secure/pipeline.json5"
    assert env["IMUBUS_ZENOH_CONNECT"].startswith("tls/") and env["IMUBUS_ZENOH_MODE"] == "client"


def test_systemd_itself_accepts_the_units(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("no systemd-analyze to verify the units with")
    # The units name programs installed on the robot: point them at ones present here.
    for path in UNITS.iterdir():
        text = path.read_text().replace(VENV_BIN, f"{sys.prefix}/bin/").replace("/usr/local/bin/zenohd", "/bin/true")
        (tmp_path / path.name).write_text(text)
    units = sorted(str(p) for p in tmp_path.iterdir() if p.suffix in (".service", ".target"))
    run = subprocess.run([exe, "verify", *units], capture_output=True, text=True, timeout=60)
    problems = [line for line in (run.stdout + run.stderr).splitlines()
                if "imubus" in line and "does not exist" not in line]  # the imubus user is the robot's
    assert not problems, problems
