"""Fleet keys: one certificate authority per fleet and one key + certificate per member (`formation keys`).

    formation keys init DIR [--force]                       DIR/ca.key, DIR/ca.pem
    formation keys issue DIR --vehicle I | --operator | --recorder | --router [--force]
                                                            DIR/<cn>.key, DIR/<cn>.pem

The common name (CN) is the member's identity: Zenoh's access control matches it (`cert_common_names`),
so it is fixed by role: `vehicle-<id>`, `operator`, `recorder`, `router`. Every member certificate can be
a TLS server as well as a client (peers and routers listen), so it carries serverAuth + clientAuth and a
SAN for DNS:localhost and IP:127.0.0.1 (rustls, under Zenoh, checks the name it dialled against the SAN).

Private keys are ECDSA P-256 in PKCS#8 PEM (what rustls loads), written with mode 0600 at creation
(os.open with O_EXCL and the mode: never a moment at which they are world-readable). Nothing here
prints or logs key material; the functions return paths only.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from dataclasses import dataclass
from pathlib import Path

from agent.scenario import MAX_VEHICLE_ID

CA_KEY = "ca.key"
CA_CERT = "ca.pem"
CA_CN = "formation-fleet-ca"
CA_DAYS = 3650
MEMBER_DAYS = 825  # the longest validity common TLS clients still accept for a leaf
KEY_MODE = 0o600
DIR_MODE = 0o700
ROLES = ("operator", "recorder", "router")
_CN_RE = re.compile(r"^(vehicle-[1-9][0-9]{0,5}|operator|recorder|router)$")


class KeysError(ValueError):
    """Bad input or a refused overwrite: the CLI prints it as one line, exit 2."""


@dataclass(frozen=True)
class Member:
    cn: str
    key: Path
    cert: Path


def vehicle_cn(vid: int) -> str:
    return f"vehicle-{vid}"


def check_cn(cn: str) -> str:
    if not _CN_RE.match(cn):
        raise KeysError(f"invalid member name {cn!r} (vehicle-<id>, operator, recorder or router)")
    return cn


def member_paths(keys_dir: str | Path, cn: str) -> Member:
    d = Path(keys_dir)
    return Member(cn, d / f"{cn}.key", d / f"{cn}.pem")


def ca_paths(keys_dir: str | Path) -> tuple[Path, Path]:
    d = Path(keys_dir)
    return d / CA_KEY, d / CA_CERT


# ------------------------------------------------------------------------------------------------ files


def _write_secret(path: Path, data: bytes, force: bool) -> None:
    """Write a private key with mode 0600 from its first byte. With force, an existing file is replaced
    atomically (a fresh 0600 temporary file renamed over it), so the old key is never half-overwritten."""
    if path.exists() and not force:
        raise KeysError(f"{path}: exists (use --force to replace it)")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_MODE)
    try:
        os.fchmod(fd, KEY_MODE)  # the umask can only remove bits; this makes the mode exact
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes, force: bool) -> None:
    if path.exists() and not force:
        raise KeysError(f"{path}: exists (use --force to replace it)")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _ensure_dir(keys_dir: Path) -> None:
    if keys_dir.exists() and not keys_dir.is_dir():
        raise KeysError(f"{keys_dir}: not a directory")
    keys_dir.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)


# ------------------------------------------------------------------------------------------------ certs


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization as ser

    return key.private_bytes(ser.Encoding.PEM, ser.PrivateFormat.PKCS8, ser.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization as ser

    return cert.public_bytes(ser.Encoding.PEM)


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zenoh-formation"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def init_ca(keys_dir: str | Path, force: bool = False, days: int = CA_DAYS) -> tuple[Path, Path]:
    """Create the fleet CA (key + self-signed certificate). Refuses to replace an existing CA unless force:
    a new CA silently invalidates every member certificate issued by the old one."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    d = Path(keys_dir)
    key_path, cert_path = ca_paths(d)
    if (key_path.exists() or cert_path.exists()) and not force:
        raise KeysError(f"{d}: a fleet CA exists already (use --force to replace it and invalidate every "
                        "certificate it issued)")
    _ensure_dir(d)
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    name = _name(CA_CN)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_secret(key_path, _key_pem(key), force=True)
    _write_public(cert_path, _cert_pem(cert), force=True)
    return key_path, cert_path


def load_ca(keys_dir: str | Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization as ser

    key_path, cert_path = ca_paths(keys_dir)
    if not key_path.exists() or not cert_path.exists():
        raise KeysError(f"{keys_dir}: no fleet CA (run `formation keys init {keys_dir}` first)")
    try:
        key = ser.load_pem_private_key(key_path.read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except ValueError:
        raise KeysError(f"{keys_dir}: the fleet CA files cannot be read") from None
    return key, cert


def issue(keys_dir: str | Path, cn: str, force: bool = False, days: int = MEMBER_DAYS) -> Member:
    """Key + certificate for one member, signed by the fleet CA in keys_dir."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    check_cn(cn)
    ca_key, ca_cert = load_ca(keys_dir)
    m = member_paths(keys_dir, cn)
    if (m.key.exists() or m.cert.exists()) and not force:
        raise KeysError(f"{m.key}: {cn} has a key already (use --force to replace it)")
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                       x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(san, critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_secret(m.key, _key_pem(key), force=True)
    _write_public(m.cert, _cert_pem(cert), force=True)
    return m


def cert_common_name(cert_path: str | Path) -> str:
    """The CN of a PEM certificate (tests, and `formation keys` output)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


# ------------------------------------------------------------------------------------------------ CLI


def add_parser(sub) -> None:
    """`formation keys init|issue` on the CLI's subparsers."""
    k = sub.add_parser("keys", help="fleet CA and member certificates for `formation launch --secure`")
    ks = k.add_subparsers(dest="keys_command", required=True)
    i = ks.add_parser("init", help="create the fleet CA in DIR (ca.key 0600, ca.pem)")
    i.add_argument("dir")
    i.add_argument("--force", action="store_true", help="replace an existing CA (invalidates its certificates)")
    i.set_defaults(func=cli_keys)
    s = ks.add_parser("issue", help="key + certificate for one member, signed by DIR's CA")
    s.add_argument("dir")
    who = s.add_mutually_exclusive_group(required=True)
    who.add_argument("--vehicle", type=int, metavar="I", help="vehicle I (CN vehicle-I)")
    who.add_argument("--operator", action="store_true", help="the operator (CN operator)")
    who.add_argument("--recorder", action="store_true", help="the recorder (CN recorder: subscribe only)")
    who.add_argument("--router", action="store_true", help="the fleet's Zenoh router (CN router)")
    s.add_argument("--force", action="store_true", help="replace this member's existing key")
    s.set_defaults(func=cli_keys)
    for parser in (k, i, s):  # bad input is one line and status 2 here, not argparse's usage block
        parser.error = _one_line_error(parser.prog)


def _one_line_error(prog: str):
    import sys

    def error(message: str):
        print(f"{prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)

    return error


def cli_keys(args) -> int:
    """Prints the paths written (never their content). Errors: one line, exit 2."""
    import sys

    try:
        if args.keys_command == "init":
            key, cert = init_ca(args.dir, force=args.force)
            print(f"fleet CA: {cert} (key {key}, mode 0600)")
            return 0
        if args.vehicle is not None:
            if not 1 <= args.vehicle <= MAX_VEHICLE_ID:  # a scenario's vehicle ids
                raise KeysError(f"--vehicle must be 1..{MAX_VEHICLE_ID} (a vehicle id), got {args.vehicle}")
            cn = vehicle_cn(args.vehicle)
        else:
            cn = "operator" if args.operator else "recorder" if args.recorder else "router"
        m = issue(args.dir, cn, force=args.force)
        print(f"{cn}: {m.cert} (key {m.key}, mode 0600)")
        return 0
    except KeysError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"formation: error: {exc.filename or args.dir}: {exc.strerror or exc}", file=sys.stderr)
        return 2
