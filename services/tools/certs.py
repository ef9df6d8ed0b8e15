"""`lucidgames certs DIR`: a certificate authority and one certificate per role, for
`--secure DIR` (`protocol.secure`). Each certificate's common name is its role, which is what
the router's access control knows a process by; with `--workers N` and `--scene S` also one per
worker and one per scene's coordinator, whose rules reach only their own worker ids and scene.

The router's certificate must name the address clients dial (TLS verifies it): localhost and
127.0.0.1 always, and every `--host` given (a DNS name or an IP address). It alone may serve
TLS; every other role's certificate is for a client only and names no address.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from lucidgames.protocol.secure import IDENTITIES_FILE, ROLES, cert_files, identity_role


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "lucidgames"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alt_names(hosts: list[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in ["localhost", "127.0.0.1", *hosts]:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return list(dict.fromkeys(out))


def _write_key(path: str, key) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # private keys: owner only
    # the mode given to open applies only to a new file: one overwritten keeps its own
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def make_certificates(directory: str, hosts: list[str] | None = None, days: int = 365,
                      overwrite: bool = False, workers: int = 0, scenes: list[str] | tuple = ()) -> dict[str, str]:
    """Write `ca.pem` (and `ca-key.pem`) and, per role, `<role>.pem` and `<role>-key.pem`;
    with `workers` N, also one certificate per worker (`worker-1` ... `worker-N`), and per scene
    of `scenes` one for its coordinator (`coordinator-<scene>`), listed in IDENTITIES_FILE for
    the router's rules. Returns the paths written by name."""
    if days < 1:
        raise ValueError("certs: --days must be at least 1")
    if workers < 0:
        raise ValueError("certs: --workers must be at least 0")
    identities = {"workers": [f"worker-{i}" for i in range(1, workers + 1)], "scenes": list(dict.fromkeys(scenes))}
    for sc in identities["scenes"]:
        try:
            identity_role(f"coordinator-{sc}")
        except ValueError:
            raise ValueError(f"certs: --scene {sc!r}: a scene name of letters, digits, '_' and '-'") from None
    os.makedirs(directory, exist_ok=True)
    ca_path = os.path.join(directory, "ca.pem")
    if os.path.exists(ca_path) and not overwrite:
        raise ValueError(f"certs: {ca_path} exists; use --overwrite to make a new authority (every old "
                         "certificate then stops being accepted)")
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("lucidgames CA")).issuer_name(_name("lucidgames CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    written = {"ca": ca_path, "ca-key": os.path.join(directory, "ca-key.pem")}
    with open(ca_path, "wb") as f:
        f.write(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(written["ca-key"], ca_key)
    ids_path = os.path.join(directory, IDENTITIES_FILE)
    with open(ids_path, "w") as f:
        json.dump(identities, f, indent=2)
    written["identities"] = ids_path
    for role in [*ROLES, *identities["workers"], *(f"coordinator-{sc}" for sc in identities["scenes"])]:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (x509.CertificateBuilder().subject_name(_name(role)).issuer_name(ca.subject)
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(start).not_valid_after(end)
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True))
        if role == "router":
            # only the router serves: no other role's certificate names its addresses or may
            # serve TLS, so a process holding one cannot pose as the router
            builder = (builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=True)
                       .add_extension(x509.SubjectAlternativeName(_alt_names(list(hosts or []))), critical=False))
        else:
            builder = builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=True)
        cert = builder.sign(ca_key, hashes.SHA256())
        files = cert_files(directory, role)
        with open(files["cert"], "wb") as f:
            f.write(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(files["key"], key)
        written[role] = files["cert"]
    return written
