"""A private CA and the certificates of a secured ctm deployment (mutual TLS through the router).

    python deploy/secure/certs.py OUT_DIR --router-host HOST [--router-host HOST ...] [--days N]
                                  [--service NAME ...]

Writes into OUT_DIR: ca.pem and ca-key.pem (keep the key offline), router.pem / router-key.pem
(valid for every --router-host, a DNS name or an IP address), and <service>.pem /
<service>-key.pem for each service (default: plant, controller, recorder) with the common name
`ctm-<service>`: the router's access-control list (router.json5) grants rights by that name.
Run it again with --service to issue one more client (say, `--service dashboard`) from the same
CA; the CA is reused when OUT_DIR already holds one.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

SERVICES = ("plant", "controller", "recorder")
Issuer = tuple[x509.Certificate, ec.EllipticCurvePrivateKey]


def common_name(service: str) -> str:
    return f"ctm-{service}"


def subject_alt_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def certificate(name: str, key: ec.EllipticCurvePrivateKey, issuer: Issuer | None, days: int,
                usage: x509.ObjectIdentifier | None = None, hosts: tuple[str, ...] = ()) -> x509.Certificate:
    """A CA certificate when `issuer` is None, else a leaf for `usage` (server or client auth)."""
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(subject)
               .issuer_name(subject if issuer is None else issuer[0].subject)
               .public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate clocks a little apart
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=issuer is None, path_length=None), critical=True))
    if issuer is None:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
            key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
            decipher_only=False), critical=True)
    else:
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([subject_alt_name(h) for h in hosts]),
                                        critical=False)
    return builder.sign(key if issuer is None else issuer[1], hashes.SHA256())


def write_pair(out: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
    (out / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_file = out / f"{stem}-key.pem"
    key_file.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    key_file.chmod(0o600)


def authority(out: Path, days: int) -> Issuer:
    """The CA in `out`, made first if it is not there yet."""
    cert_file, key_file = out / "ca.pem", out / "ca-key.pem"
    if cert_file.exists() and key_file.exists():
        return (x509.load_pem_x509_certificate(cert_file.read_bytes()),
                serialization.load_pem_private_key(key_file.read_bytes(), password=None))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = certificate("ctm deployment CA", key, None, days)
    write_pair(out, "ca", cert, key)
    return cert, key


def issue(out: Path, router_hosts: tuple[str, ...], services: tuple[str, ...], days: int) -> list[Path]:
    """The router's certificate (when `router_hosts` is given) and one per service, signed by the CA."""
    out.mkdir(parents=True, exist_ok=True)
    ca = authority(out, days)
    leaves = [("router", "router", ExtendedKeyUsageOID.SERVER_AUTH, router_hosts)] if router_hosts else []
    leaves += [(service, common_name(service), ExtendedKeyUsageOID.CLIENT_AUTH, ()) for service in services]
    for stem, name, usage, hosts in leaves:
        key = ec.generate_private_key(ec.SECP256R1())
        write_pair(out, stem, certificate(name, key, ca, days, usage, hosts), key)
    return [out / f"{stem}.pem" for stem, *_ in leaves]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--router-host", action="append", default=[],
                        help="a name or address clients use to reach the router, repeatable")
    parser.add_argument("--service", action="append", help="a client to issue a certificate for, repeatable")
    parser.add_argument("--days", type=int, default=365)
    args = parser.parse_args()
    services = tuple(args.service or SERVICES)
    if not args.router_host and args.service is None:
        parser.error("--router-host is needed to issue the router's certificate")
    for path in issue(args.out, tuple(args.router_host), services, args.days):
        print(path)


if __name__ == "__main__":
    main()
