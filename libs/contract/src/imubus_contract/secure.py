"""A secured deployment's files: a CA, the router's certificate, credentials per role, Zenoh configs.

Roles (docs/deployment.md), enforced by the router's access control, default deny:
  pipeline  the services: publish raw, calibrated, attitude, truth and status, answer the
            calibration queryables, subscribe to and query the bus
  monitor   read-only: subscribe to and query-read imu/**; no put, no zero-rate measurement
  admin     a monitor that may also start a zero-rate measurement
Every client config is complete except the endpoint it connects to (`--zenoh-connect`), and
self-contained: it carries the CA certificate, so a monitor needs that one file.
"""

import base64
import datetime
import ipaddress
import json
import os
import secrets
from pathlib import Path

from . import codec

ROLES = ("pipeline", "monitor", "admin")
ROUTER_USER = "router"
DEFAULT_PORT = 7447
FILES = ("ca.pem", "ca.key", "router.pem", "router.key", "credentials.txt", "router.json5",
         *(f"{role}.json5" for role in ROLES))
PRIVATE = {"ca.key", "router.key", "credentials.txt", *(f"{role}.json5" for role in ROLES)}
CA_DAYS = 3650
CERT_DAYS = 825  # the longest validity clients accept for a server certificate

# What each role may do, as Zenoh ACL rules: (id, flows, messages, key expressions).
_PUBLISHED = ["imu/*/raw", "imu/*/calibrated", "imu/*/attitude/*", "imu/*/truth", "imu/*/status/*"]
_QUERYABLES = ["imu/*/calibration", "imu/*/calibration/zero_rate"]
_RULES = [
    ("pipeline-publish", ["ingress"], ["put", "delete"], _PUBLISHED),
    ("pipeline-serve", ["ingress"], ["declare_queryable", "reply"], _QUERYABLES),
    ("pipeline-alive", ["ingress"], ["liveliness_token"], ["imu/*/alive/*"]),
    ("pipeline-deliver", ["egress"], ["query"], _QUERYABLES),
    ("read", ["ingress"], ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
     ["imu/**"]),
    # What the router passes on: data, and the declarations a declared publisher needs to know it has
    # subscribers (without them it sends nothing).
    ("deliver", ["egress"], ["put", "delete", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"],
     ["imu/**"]),
    # A query for exactly this key starts a measurement (a wildcard one only reads it): deny wins over allow.
    ("no-zero-rate", ["ingress"], ["query"], ["imu/*/calibration/zero_rate"]),
    ("zero-rate", ["ingress"], ["query"], ["imu/*/calibration/zero_rate"]),
]
_POLICIES = {"pipeline": ["pipeline-publish", "pipeline-serve", "pipeline-alive", "pipeline-deliver", "read",
                          "deliver"],
             "monitor": ["read", "deliver", "no-zero-rate"],
             "admin": ["read", "deliver", "zero-rate"]}


class SecureError(ValueError):
    """A deployment directory that cannot be written or used; the message says why."""


def access_control() -> dict:
    """The router's ACL: default deny, one subject per role (by user name), the rules above."""
    rules = [{"id": rid, "permission": "deny" if rid.startswith("no-") else "allow", "flows": flows,
              "messages": messages, "key_exprs": keys} for rid, flows, messages, keys in _RULES]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": role, "usernames": [role]} for role in ROLES],
            "policies": [{"id": role, "rules": _POLICIES[role], "subjects": [role]} for role in ROLES]}


def router_config(base: Path, listen: list[str]) -> dict:
    """The router: TLS listener, user/password authentication against credentials.txt, ACL, size limit."""
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"root_ca_certificate": str(base / "ca.pem"),
                             "listen_certificate": str(base / "router.pem"),
                             "listen_private_key": str(base / "router.key")}},
            "auth": {"usrpwd": {"dictionary_file": str(base / "credentials.txt")}},
        },
        "access_control": access_control(),
        # Refused at the router already: a payload no imubus receiver would accept.
        "low_pass_filter": [{"id": "payload-size", "messages": ["put", "reply"], "key_exprs": ["imu/**"],
                             "size_limit": codec.MAX_PAYLOAD_BYTES}],
    }


def client_config(ca_pem: bytes, role: str, password: str) -> dict:
    """A client of the router in this role, self-contained (the CA inside); only the endpoint is left to add."""
    return {
        "mode": "client",
        "connect": {"endpoints": []},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode()}},
            "auth": {"usrpwd": {"user": role, "password": password}},
        },
    }


def _json5(config: dict, header: str) -> str:
    return "".join(f"// {line}\n" for line in header.splitlines()) + json.dumps(config, indent=2) + "\n"


def _names(hosts: list[str]):
    """Subject alternative names for the router: the given hosts (names or addresses) and localhost."""
    from cryptography import x509

    names, seen = [], set()
    for host in ["localhost", "127.0.0.1", "::1", *hosts]:
        if host in seen:
            continue
        seen.add(host)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not host or any(c.isspace() for c in host):
                raise SecureError(f"--host {host!r} is neither a host name nor an IP address") from None
            names.append(x509.DNSName(host))
    return names


def _certificates(hosts: list[str]):
    """(CA cert, CA key, router cert, router key) as PEM bytes; ECDSA P-256, SHA-256."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    start = now - datetime.timedelta(minutes=5)  # a clock a little behind still accepts them
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "imubus deployment CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start)
          .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "imubus router")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.SubjectAlternativeName(_names(hosts)), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))

    def pem_key(k):
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    return (ca.public_bytes(serialization.Encoding.PEM), pem_key(ca_key),
            cert.public_bytes(serialization.Encoding.PEM), pem_key(key))


def init(directory, hosts: list[str] = (), force: bool = False, paths_as=None, port: int = DEFAULT_PORT,
         keep: bool = False) -> list[Path]:
    """Write a deployment into directory; the configs name its files as seen from paths_as (default: it).

    An existing deployment is refused unless force (replace it) or keep (leave it, write nothing).
    Returns the files written.
    """
    directory = Path(directory)
    base = Path(paths_as) if paths_as else directory.resolve()
    existing = [name for name in FILES if (directory / name).exists()]
    if existing and keep:
        check(directory)
        return []
    if existing and not force:
        raise SecureError(f"{directory} already holds a deployment ({', '.join(existing)}); "
                          "--force replaces it (every client then needs the new files)")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SecureError(f"{directory}: cannot create: {e.strerror}") from None
    ca, ca_key, cert, key = _certificates(list(hosts))
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    contents = {
        "ca.pem": ca, "ca.key": ca_key, "router.pem": cert, "router.key": key,
        "credentials.txt": "".join(f"{role}:{pw}\n" for role, pw in passwords.items()).encode(),
        "router.json5": _json5(router_config(base, [f"tls/[::]:{port}"]),
                               "imubus router (zenohd -c router.json5): TLS only, authentication required,\n"
                               "access control by role with default deny. See docs/deployment.md.").encode(),
    }
    for role in ROLES:
        contents[f"{role}.json5"] = _json5(
            client_config(ca, role, passwords[role]),
            f"imubus {role} client: add the router's endpoint, e.g.\n"
            f"  --zenoh-config {role}.json5 --zenoh-connect tls/ROBOT:{port}").encode()
    written = []
    for name in FILES:
        path = directory / name
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if name in PRIVATE else 0o644)
            with os.fdopen(fd, "wb") as f:
                f.write(contents[name])
            os.chmod(path, 0o600 if name in PRIVATE else 0o644)  # also when it existed with other modes
        except OSError as e:
            raise SecureError(f"{path}: cannot write: {e.strerror}") from None
        written.append(path)
    return written


def check(directory) -> Path:
    """The directory if it holds a complete deployment, else SecureError naming what is missing."""
    directory = Path(directory)
    missing = [name for name in FILES if name != "ca.key" and not (directory / name).is_file()]
    if missing:
        raise SecureError(f"{directory} is not a deployment made by `imubus secure init` "
                          f"(missing {', '.join(missing)})")
    return directory


def certificate_names(directory) -> list[str]:
    """The names and addresses the router's certificate is valid for."""
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((Path(directory) / "router.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(v) for v in san.get_values_for_type(x509.DNSName)] + \
           [str(v) for v in san.get_values_for_type(x509.IPAddress)]


def _owner(text: str) -> tuple[int, int]:
    """--owner UID:GID."""
    import argparse

    uid, sep, gid = text.partition(":")
    if not (sep and uid.isdigit() and gid.isdigit()):
        raise argparse.ArgumentTypeError(f"expected UID:GID, numbers, e.g. 10001:10001, got {text!r}")
    return int(uid), int(gid)


def build_parser(prog: str = "imubus secure"):
    """`imubus secure init DIR [--host ...] [--force] [--paths-as DIR]`."""
    from .service import ArgumentParser, HelpFormatter, port_number

    p = ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                       description="Write everything a secured deployment needs: a CA, the router's TLS "
                                   "certificate, user/password credentials for the roles pipeline, monitor "
                                   "and admin, and the Zenoh configs router.json5 and <role>.json5 "
                                   "(docs/deployment.md). Private keys and passwords are written with mode 0600.")
    commands = p.add_subparsers(dest="action", metavar="ACTION", parser_class=ArgumentParser, required=True)
    init_p = commands.add_parser("init", help="write a new deployment", formatter_class=HelpFormatter,
                                 description="Write a new deployment into DIR.")
    init_p.add_argument("directory", metavar="DIR", help="where to write it (created if needed)")
    init_p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                        help="a name or address clients reach the router by (repeatable); the certificate "
                             "always names localhost, 127.0.0.1 and ::1 too")
    init_p.add_argument("--force", action="store_true", help="replace a deployment already in DIR")
    init_p.add_argument("--keep", action="store_true",
                        help="leave a complete deployment already in DIR as it is and succeed (for a one-shot "
                             "init container that runs on every start)")
    init_p.add_argument("--paths-as", metavar="DIR",
                        help="name the files in the configs as seen from this directory, e.g. where DIR is "
                             "mounted in a container (default: DIR itself)")
    init_p.add_argument("--port", type=port_number, default=DEFAULT_PORT,
                        help="the router's TLS port in router.json5")
    init_p.add_argument("--owner", type=_owner, metavar="UID:GID",
                        help="hand the files to this user and group (as root, e.g. for services that run as "
                             "another user in their containers)")
    return p


def main(argv=None, prog: str = "imubus secure") -> int:
    """Run `imubus secure ...`; returns the exit code."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    try:
        written = init(args.directory, args.host, args.force, args.paths_as, args.port, args.keep)
    except SecureError as e:
        return parser.fail(str(e))
    if args.owner:
        for path in [Path(args.directory), *(Path(args.directory) / name for name in FILES)]:
            try:
                os.chown(path, *args.owner)
            except OSError as e:
                return parser.fail(f"{path}: cannot hand it to {args.owner[0]}:{args.owner[1]}: {e.strerror}")
    if not written:
        print(f"{prog}: kept the deployment in {Path(args.directory).resolve()}")
        return 0
    names = ", ".join(certificate_names(args.directory))
    print(f"{prog}: wrote {len(written)} files to {Path(args.directory).resolve()}; the router's certificate "
          f"names {names}")
    print(f"{prog}: run `imubus up --secure {args.directory}`; hand monitors monitor.json5 alone (it holds the "
          "CA certificate); keep ca.key, router.key, credentials.txt, pipeline.json5 and admin.json5 on the robot")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(prog="python -m imubus_contract.secure"))
