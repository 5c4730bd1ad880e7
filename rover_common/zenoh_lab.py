"""The Zenoh lab profile (docs/SAFETY.md): mutual TLS, and access control on who may publish.

    python -m rover_common.zenoh_lab certs DIR [--roles gcs,mocap-bridge,rover-sitl]
    python -m rover_common.zenoh_lab config ROLE --certs DIR -o FILE.json5

`certs` writes a lab CA (DIR/ca.pem, DIR/ca-key.pem: keep the CA key off the lab machines) and
one key pair per role (DIR/<role>.pem, DIR/<role>-key.pem); the role is the certificate's common
name. `config` writes the `--zenoh-config` file of one process: TLS with client certificates
required (`enable_mtls`: a peer without a certificate signed by the lab CA cannot connect) and
the access-control rules below, the same in every process, so each one filters what it receives:

- `put` on `rover/*/mocap/pose` is accepted only from the `mocap-bridge` certificate;
- `put` on `rover/*/truth` only from `rover-sitl`;
- `put` on `rover/*/gcs/estimate` only from `gcs`;
- declarations (subscribers, liveliness) from any authenticated peer; nothing else.

Certificates need the `cryptography` package (the `test` extra); the tests make theirs in a
temporary folder.
"""
from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

DEFAULT_ROLES = ("gcs", "mocap-bridge", "rover-sitl")


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(k) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                           serialization.NoEncryption())


def make_lab_certs(folder: str | Path, roles=DEFAULT_ROLES, days: int = 365,
                   hosts=("localhost", "127.0.0.1")) -> dict[str, Path]:
    """Write a CA and a certificate per role (CN = role, SAN = `hosts`); returns the paths."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(minutes=5)
    ca_key = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "rover-lab-ca")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(now + _dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    out = {"ca": d / "ca.pem", "ca_key": d / "ca-key.pem"}
    out["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    out["ca_key"].write_bytes(_pem_key(ca_key))
    sans = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for role in roles:
        k = _key()
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
                .issuer_name(ca_name).public_key(k.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(now + _dt.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        out[role] = d / f"{role}.pem"
        out[role + "_key"] = d / f"{role}-key.pem"
        out[role].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out[role + "_key"].write_bytes(_pem_key(k))
    return out


PUBLISHERS = {"rover/*/mocap/pose": "mocap-bridge", "rover/*/truth": "rover-sitl",
              "rover/*/gcs/estimate": "gcs"}
"""Key -> the only certificate common name whose `put` on it is accepted."""


def acl_block(publishers: dict[str, str] = PUBLISHERS) -> dict:
    """The `access_control` section: default deny, puts by role, declarations from anyone."""
    roles = sorted(set(publishers.values()))
    rules = [{"id": f"put-{k}", "messages": ["put", "delete"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": [k]} for k in publishers]
    rules += [{"id": "own-puts", "messages": ["put", "delete"], "flows": ["egress"], "permission": "allow",
               "key_exprs": ["rover/**"]},
              {"id": "declarations", "flows": ["ingress", "egress"], "permission": "allow",
               "messages": ["declare_subscriber", "declare_queryable", "liveliness_token",
                            "declare_liveliness_subscriber", "liveliness_query"],
               "key_exprs": ["**"]}]
    subjects = [{"id": r, "cert_common_names": [r]} for r in roles] + [{"id": "authenticated"}]
    policies = [{"id": f"pub-{k}", "rules": [f"put-{k}"], "subjects": [r]} for k, r in publishers.items()]
    policies.append({"id": "everyone", "rules": ["own-puts", "declarations"], "subjects": ["authenticated"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def lab_config(role: str, certs: str | Path, listen=(), connect=(), mode: str = "peer") -> dict:
    """The zenoh configuration (a dict for JSON5) of the process with certificate `role`."""
    c = Path(certs)
    tls = {"root_ca_certificate": str(c / "ca.pem"),
           "listen_private_key": str(c / f"{role}-key.pem"), "listen_certificate": str(c / f"{role}.pem"),
           "connect_private_key": str(c / f"{role}-key.pem"), "connect_certificate": str(c / f"{role}.pem"),
           "enable_mtls": True, "verify_name_on_connect": False}
    return {"mode": mode,
            "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": ["tls"], "tls": tls}},
            "access_control": acl_block()}


def write_lab_config(path: str | Path, role: str, certs: str | Path, **kw) -> Path:
    import json

    p = Path(path)
    p.write_text(f"// zenoh lab profile of '{role}' (rover_common.zenoh_lab; docs/SAFETY.md)\n"
                 + json.dumps(lab_config(role, certs, **kw), indent=2) + "\n")
    return p


def main(argv: list[str] | None = None) -> int:
    from rover_common.cli import ArgumentParser

    p = ArgumentParser(prog="python -m rover_common.zenoh_lab", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("certs", help="a lab CA and one certificate per role")
    c.add_argument("folder", help="where to write the PEM files")
    c.add_argument("--roles", default=",".join(DEFAULT_ROLES), help="comma list of common names")
    g = sub.add_parser("config", help="the --zenoh-config file of one role")
    g.add_argument("role", help="certificate common name: gcs, mocap-bridge, rover-sitl")
    g.add_argument("--certs", required=True, metavar="DIR", help="folder of ca.pem and ROLE.pem")
    g.add_argument("-o", "--output", required=True, metavar="FILE")
    a = p.parse_args(argv)
    if a.cmd == "certs":
        paths = make_lab_certs(a.folder, tuple(r.strip() for r in a.roles.split(",") if r.strip()))
        print("\n".join(f"{k}: {v}" for k, v in paths.items()))
    else:
        print(write_lab_config(a.output, a.role, a.certs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
