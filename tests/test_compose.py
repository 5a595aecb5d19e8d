"""Static checks of the deployment files: docker-compose.yml and the Dockerfile.

No Docker engine is needed and no YAML library is used. docker-compose.yml is written in a small,
strict subset of YAML that `read_yaml_subset` below reads: block mappings and block sequences by
indentation (spaces only), values that are plain scalars (ints, true/false, null, bare words)
or JSON (double-quoted strings, [flow] lists and {flow} maps), and whole-line comments. Anything
outside the subset is an error, so the file stays both valid YAML for Docker and readable here;
the reader is the simplest thing that can check the real file rather than a copy of it.
"""

import json
import re
import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("acquire", "calibrate", "fuse", "viz")
IMUBUS_ENV = ("IMUBUS_DEVICE", "IMUBUS_ZENOH_MODE", "IMUBUS_ZENOH_CONNECT", "IMUBUS_ZENOH_LISTEN",
              "IMUBUS_ZENOH_MULTICAST", "IMUBUS_ZENOH_CONFIG", "IMUBUS_LOG_LEVEL")


# -- the YAML subset reader ---------------------------------------------------------------------
_KEY = re.compile(r"^([A-Za-z0-9_.-]+):(?: +(.*))?$")
_INT = re.compile(r"^-?[0-9]+$")


def _scalar(text: str, where: str):
    if text[0] in "\"[{":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{where}: not JSON: {text!r} ({e})") from None
    if "#" in text or ": " in text or text[0] in "&*!|>'%@`":
        raise ValueError(f"{where}: outside the YAML subset: {text!r}")
    if _INT.match(text):
        return int(text)
    return {"true": True, "false": False, "null": None, "~": None}.get(text, text)


def _block(lines, i, indent):
    """Parse the block starting at lines[i] (all at `indent`); return (value, next index)."""
    if lines[i][1].startswith("- "):
        items = []
        while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
            items.append(_scalar(lines[i][1][2:].strip(), f"line {lines[i][2]}"))
            i += 1
        value = items
    else:
        value = {}
        while i < len(lines) and lines[i][0] == indent:
            _, text, no = lines[i]
            m = _KEY.match(text)
            if not m:
                raise ValueError(f"line {no}: expected 'key:' or 'key: value', got {text!r}")
            key, rest = m.groups()
            if key in value:
                raise ValueError(f"line {no}: duplicate key {key!r}")
            i += 1
            if rest:
                value[key] = _scalar(rest, f"line {no}")
            elif i < len(lines) and lines[i][0] > indent:
                value[key], i = _block(lines, i, lines[i][0])
            else:
                value[key] = None
    if i < len(lines) and lines[i][0] > indent:
        raise ValueError(f"line {lines[i][2]}: unexpected indentation")
    return value, i


def read_yaml_subset(text: str):
    """Parse the YAML subset described in the module docstring."""
    lines = []
    for no, line in enumerate(text.splitlines(), 1):
        body = line.lstrip(" ")
        if not body.strip() or body.startswith("#"):
            continue
        if body[0] == "\t" or line.rstrip() != line:
            raise ValueError(f"line {no}: tab indentation or trailing whitespace")
        lines.append((len(line) - len(body), body, no))
    value, i = _block(lines, 0, lines[0][0])
    if i != len(lines):
        raise ValueError(f"line {lines[i][2]}: indentation goes back past the top level")
    return value


def test_reader_accepts_the_subset_and_refuses_the_rest():
    text = 'a:\n  b: "x:1"\n  c: ["p", "q"]\n  d:\n    - 7\n    - true\n  e: {}\n# note\nf: word\n'
    assert read_yaml_subset(text) == {"a": {"b": "x:1", "c": ["p", "q"], "d": [7, True], "e": {}}, "f": "word"}
    for bad in ("a: &anchor x\n", "a: b # comment\n", "a:\n  b: 1\n c: 2\n", "a: 1\na: 2\n", "a: 'single'\n"):
        with pytest.raises(ValueError):
            read_yaml_subset(bad)


# -- fixtures -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def compose():
    return read_yaml_subset((ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def services(compose):
    return compose["services"]


def parse_dockerfile(text: str) -> dict[str, dict]:
    """Stages by name: {'from': image or stage, 'lines': [instruction, ...]}; ARG defaults resolved."""
    args, stages, current = {}, {}, None
    joined = re.sub(r"\\\n", " ", text)
    for line in joined.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        word = word.upper()
        if word == "ARG" and current is None:
            name, _, default = rest.partition("=")
            args[name.strip()] = default.strip()
        elif word == "FROM":
            m = re.match(r"^(\S+)\s+AS\s+(\S+)$", rest.strip(), re.IGNORECASE)
            assert m, f"every stage is named: {line!r}"
            image = re.sub(r"\$\{(\w+)\}", lambda g: args[g.group(1)], m.group(1))
            current = stages[m.group(2)] = {"from": image, "lines": []}
        elif current is not None:
            current["lines"].append((word, rest.strip()))
    return stages


@pytest.fixture(scope="module")
def stages():
    return parse_dockerfile((ROOT / "Dockerfile").read_text())


def pyproject(svc: str) -> dict:
    return tomllib.loads((ROOT / "services" / svc / "pyproject.toml").read_text())


def argv_of(spec: dict) -> list[str]:
    """The full command line of a compose service: entrypoint then command."""
    return [*spec.get("entrypoint", []), *spec.get("command", [])]


def flag_value(argv: list[str], flag: str) -> str | None:
    """The value given to --flag in argv ('--flag v' or '--flag=v'), or None."""
    for i, word in enumerate(argv):
        if word == flag and i + 1 < len(argv):
            return argv[i + 1]
        if word.startswith(flag + "="):
            return word.split("=", 1)[1]
    return None


def zenoh_setting(spec: dict, name: str) -> str | None:
    """A --zenoh-<name> setting of a compose service, from its command or its environment."""
    return flag_value(argv_of(spec), f"--zenoh-{name}") or spec.get("environment", {}).get(f"IMUBUS_ZENOH_{name.upper()}")


# -- docker-compose.yml ---------------------------------------------------------------------------
SECURE_MOUNT = "/secure"


def test_service_names(services):
    assert set(services) == {"secure-init", "zenohd", *SERVICES}


def test_zenohd_image_is_the_installed_zenoh_version(services):
    zenoh_version = version("eclipse-zenoh")
    assert services["zenohd"]["image"] == f"eclipse/zenoh:{zenoh_version}"
    assert f"eclipse-zenoh=={zenoh_version}" in (ROOT / "constraints.txt").read_text().split()


def test_the_deployment_is_written_once_by_the_init_service(services):
    init = services["secure-init"]
    argv = argv_of(init)
    assert argv[:3] == ["python", "-m", "imubus_contract.secure"]
    from imubus_contract.secure import build_parser

    args = build_parser().parse_args(argv[3:])  # the command the init container runs is valid
    assert args.action == "init" and args.directory == SECURE_MOUNT and args.keep, "kept after the first start"
    assert "zenohd" in args.host, "the services reach the router by its service name: the certificate names it"
    assert init["volumes"] == [f"secure:{SECURE_MOUNT}"] and init["restart"] == "no"
    assert init["build"] == {"context": ".", "target": "secure"}


def test_zenohd_runs_the_secure_router_config(services):
    zenohd = services["zenohd"]
    assert flag_value(zenohd["command"], "-c") == f"{SECURE_MOUNT}/router.json5"
    assert f"secure:{SECURE_MOUNT}:ro" in zenohd["volumes"]
    assert zenohd["depends_on"] == {"secure-init": {"condition": "service_completed_successfully"}}
    from imubus_contract.secure import DEFAULT_PORT, router_config

    config = router_config(Path(SECURE_MOUNT), [f"tls/[::]:{DEFAULT_PORT}"])
    assert config["listen"]["endpoints"] == [f"tls/[::]:{zenohd_port(services)}"], "the port compose publishes"
    assert config["access_control"]["default_permission"] == "deny"


def zenohd_port(services) -> int:
    (published,) = services["zenohd"]["ports"]
    return int(published.rsplit(":", 1)[1])


@pytest.mark.parametrize("svc", SERVICES)
def test_service_is_a_client_of_zenohd_with_its_role(services, svc):
    spec = services[svc]
    assert zenoh_setting(spec, "mode") == "client"
    endpoints = zenoh_setting(spec, "connect").split(",")
    assert endpoints == [f"tls/zenohd:{zenohd_port(services)}"], "connects to the router over TLS and nothing else"
    role = "monitor" if svc == "viz" else "pipeline"  # viz only reads
    assert zenoh_setting(spec, "config") == f"{SECURE_MOUNT}/{role}.json5"
    assert f"secure:{SECURE_MOUNT}:ro" in spec["volumes"]
    assert not zenoh_setting(spec, "multicast"), "no multicast scouting inside the compose network"
    assert spec["depends_on"] == ["zenohd"]
    assert spec["restart"] in ("always", "unless-stopped", "on-failure")
    assert spec["build"] == {"context": ".", "target": svc}


def test_every_long_running_service_restarts(services):
    assert all(spec.get("restart") not in (None, "no") for name, spec in services.items() if name != "secure-init")


def test_device_name_is_one_and_the_same(services):
    devices = {services[svc]["environment"]["IMUBUS_DEVICE"] for svc in SERVICES}
    assert len(devices) == 1
    assert all(flag_value(argv_of(services[svc]), "--device") is None for svc in SERVICES), \
        "the device comes from IMUBUS_DEVICE only, so it cannot drift between services"


def test_environment_names_are_known(services):
    for svc in SERVICES:
        unknown = set(services[svc].get("environment", {})) - set(IMUBUS_ENV)
        assert not unknown, f"{svc}: environment variables no imubus service reads: {unknown}"


@pytest.mark.parametrize("svc", SERVICES)
def test_command_starts_with_the_service_console_script(services, stages, svc):
    argv = argv_of(services[svc])
    scripts = pyproject(svc)["project"]["scripts"]
    assert argv[0] == f"imubus-{svc}" and argv[0] in scripts
    assert scripts[argv[0]] == f"imubus_{svc}.__main__:main"
    entrypoints = [json.loads(rest) for word, rest in stages[svc]["lines"] if word == "ENTRYPOINT"]
    assert entrypoints == [services[svc]["entrypoint"]], "compose and the image run the same script"


@pytest.fixture(scope="module")
def help_texts():
    """`python -m imubus_<svc> --help` of every service, or None where that fails."""
    texts = {}
    for svc in SERVICES:
        run = subprocess.run([sys.executable, "-m", f"imubus_{svc}", "--help"],
                             capture_output=True, text=True, timeout=60)
        texts[svc] = run.stdout if run.returncode == 0 and "--help" in run.stdout else None
    return texts


@pytest.mark.parametrize("svc", SERVICES)
def test_every_flag_and_choice_is_accepted(services, help_texts, svc):
    text = help_texts[svc]
    assert text is not None, f"python -m imubus_{svc} --help failed"
    argv = argv_of(services[svc])
    flags = [w.split("=", 1)[0] for w in argv[1:] if w.startswith("--")]
    assert flags, "the command passes options"
    for flag in flags:
        assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), f"{svc} does not accept {flag}"
        choices = re.search(rf"{re.escape(flag)} \{{([^}}]*)\}}", text)
        if choices:
            assert flag_value(argv, flag) in choices.group(1).split(","), f"{svc}: bad value for {flag}"
    for name in services[svc].get("environment", {}):
        assert name in text, f"{svc} --help does not mention {name}"


def test_viz_ports_are_on_the_host_loopback_and_recordings_in_a_volume(compose, services):
    viz = services["viz"]
    argv = argv_of(viz)
    web, grpc = flag_value(argv, "--web-port"), flag_value(argv, "--grpc-port")
    assert (web, grpc) == ("9090", "9876")
    assert viz["ports"] == [f"127.0.0.1:{web}:{web}", f"127.0.0.1:{grpc}:{grpc}"], "no viewer port on the network"
    assert flag_value(argv, "--bind") == "0.0.0.0", "inside its container, for the host's port mapping"
    volume, _, mount = next(v for v in viz["volumes"] if not v.startswith("secure:")).partition(":")
    assert volume in compose["volumes"], "a named volume, so recordings outlive the container"
    rrd = flag_value(argv, "--rrd")
    assert rrd.endswith(".rrd") and Path(rrd).parent == Path(mount)


def test_only_the_router_port_is_open_to_the_network(services):
    for name, spec in services.items():
        for published in spec.get("ports", []):
            if published.count(":") < 2 or not published.startswith("127.0.0.1:"):
                assert name == "zenohd", f"{name} publishes {published} beyond the host loopback"


def test_a_real_compose_implementation_accepts_the_file():
    import shutil

    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("no docker-compose (Debian: apt-get install docker-compose) to validate the file with")
    run = subprocess.run([exe, "-f", str(ROOT / "docker-compose.yml"), "config", "--quiet"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 0, run.stderr


# -- Dockerfile ---------------------------------------------------------------------------------
def pip_installs(stage: dict) -> list[str]:
    """The local paths a stage pip-installs (options and the constraints file left out)."""
    paths = []
    for word, rest in stage["lines"]:
        for m in re.finditer(r"pip install ([^&;]*)", rest if word == "RUN" else ""):
            tokens = m.group(1).split()
            skip = {i + 1 for i, t in enumerate(tokens) if t in ("-c", "--constraint")}
            paths += [t for i, t in enumerate(tokens) if i not in skip and not t.startswith("-")]
    return paths


def test_secure_stage_holds_only_the_contract_with_its_certificate_tools(stages):
    stage = stages["secure"]
    assert stage["from"] == "base"
    assert pip_installs(stage) == ['"./libs/contract[secure]"']


def test_base_stage_is_pinned_python_311_slim_with_the_contract(stages):
    image = stages["base"]["from"]
    assert re.fullmatch(r"python:3\.11\.\d+-slim(-\w+)?", image), f"pinned python 3.11 slim tag: {image}"
    assert pip_installs(stages["base"]) == ["./libs/contract"]
    assert any(w == "RUN" and "-c constraints.txt" in r for w, r in stages["base"]["lines"])


@pytest.mark.parametrize("svc", [*SERVICES, "record"])  # record: an image, not in the compose file
def test_target_installs_only_its_own_package(stages, svc):
    stage = stages[svc]
    assert stage["from"] == "base"
    assert pip_installs(stage) == [f"./services/{svc}"]
    copies = [rest.split()[0] for word, rest in stage["lines"] if word == "COPY"]
    assert copies == [f"services/{svc}"]
    users = [rest for word, rest in stage["lines"] if word == "USER"]
    assert users and users[-1] not in ("root", "0"), "runs as a non-root user"


def test_only_viz_pulls_in_rerun():
    contract = tomllib.loads((ROOT / "libs" / "contract" / "pyproject.toml").read_text())
    assert not any("rerun" in d for d in contract["project"]["dependencies"])
    for svc in [*SERVICES, "record"]:
        deps = pyproject(svc)["project"]["dependencies"]
        assert any("rerun" in d for d in deps) == (svc == "viz"), svc
