"""`endoscan cert make`: a self-signed certificate and its key, so that a test bench can serve beyond loopback on TLS.

A console beyond loopback must be served over TLS (`endoscan serve --tls-cert --tls-key`), since its tokens and
the surgeon's commands would otherwise cross the ward's network in clear. A hospital's own certificate authority is
the right source of a certificate; for a bench, this makes one that names the machine (its host name, localhost,
127.0.0.1, ::1 and any --name given) which clients are then told to trust by its file (curl --cacert, httpx
verify=, a browser's certificate store). The key is an ECDSA P-256 key, written readable by its owner only.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import socket
from pathlib import Path

from endoscan.cli import CommandError

CERTIFICATE_NAME = "endoscan-cert.pem"
KEY_NAME = "endoscan-key.pem"
DEFAULT_DAYS = 365


def register(subparsers: argparse._SubParsersAction) -> None:
    cert = subparsers.add_parser("cert", help="TLS certificates for the console server")
    actions = cert.add_subparsers(dest="cert_action", metavar="ACTION", required=True)
    make = actions.add_parser("make", help="make a self-signed certificate and key for a test bench")
    make.add_argument("--out", type=Path, required=True, help=f"folder for {CERTIFICATE_NAME} and {KEY_NAME}")
    make.add_argument(
        "--name",
        action="append",
        default=[],
        help="another host name or IP address the server is reached by (repeatable)",
    )
    make.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity (default {DEFAULT_DAYS} days)")
    cert.set_defaults(handler=_make)


def _subject_names(extra: list[str]) -> list[str]:
    """The names the certificate is for: this machine's, loopback's and the extra ones, each once, in order."""
    names = [socket.gethostname(), "localhost", "127.0.0.1", "::1", *extra]
    return list(dict.fromkeys(name for name in names if name))


def make_self_signed(out_dir: Path, names: list[str], days: int) -> tuple[Path, Path, str]:
    """Write the certificate and key into out_dir; returns their paths and the certificate's SHA-256 fingerprint."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    certificate_path, key_path = out_dir / CERTIFICATE_NAME, out_dir / KEY_NAME
    existing = [str(path) for path in (certificate_path, key_path) if path.exists()]
    if existing:
        raise CommandError(f"{', '.join(existing)} already exist: remove them or choose another --out")
    if days < 1:
        raise CommandError(f"--days {days}: at least 1")
    alternative_names: list[x509.GeneralName] = []
    for name in names:
        try:
            alternative_names.append(x509.IPAddress(ipaddress.ip_address(name.strip("[]"))))
        except ValueError:
            alternative_names.append(x509.DNSName(name))
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, names[0]),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "endoscan test bench"),
        ]
    )
    now = datetime.datetime.now(datetime.UTC)
    public_key = key.public_key()
    certificate = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alternative_names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(public_key), critical=False)
        .sign(key, hashes.SHA256())
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    key_bytes = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    descriptor = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "wb") as key_file:
        key_file.write(key_bytes)
    certificate_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    return certificate_path, key_path, certificate.fingerprint(hashes.SHA256()).hex(":")


def _make(args: argparse.Namespace) -> int:
    names = _subject_names(args.name)
    certificate_path, key_path, fingerprint = make_self_signed(args.out, names, args.days)
    print(f"certificate: {certificate_path} (self-signed, {args.days} days, for {', '.join(names)})")
    print(f"key:         {key_path} (readable by its owner only)")
    print(f"SHA-256 fingerprint: {fingerprint}")
    print(f"serve with:  endoscan serve --host HOST --tls-cert {certificate_path} --tls-key {key_path}")
    return 0
