"""Throwaway test certificates for Zenoh over mutual TLS: one CA, one certificate per agent.

Every certificate is signed by a fresh CA and names its agent in the subject's
common name (``clock``, ``supporter``, ``seeker1`` … and ``router``); the
router's access-control rules (:mod:`protocol.zenoh_security`) match on that
name. The router's certificate also carries ``DNS:localhost`` and
``IP:127.0.0.1`` (plus any ``router_hosts``) so that clients can verify the
name they connect to.

The keys are for tests and trial deployments: they are generated at test or
compose time, written with mode 0600, and never committed. Generation uses the
``openssl`` command-line tool (OpenSSL 1.1.1 or 3.x), which every platform
flysend targets ships; no Python dependency is needed.

Run ``python -m protocol.certs DIR --seekers 3`` to write ``DIR/ca.pem``,
``DIR/<name>.pem`` and ``DIR/<name>.key``.
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from protocol.errors import ConfigError, UserError

CA_NAME = "flysend-test-ca"
ROUTER = "router"
CLOCK = "clock"
SUPPORTER = "supporter"
DEFAULT_DAYS = 30


def seeker_name(seeker: int) -> str:
    """Common name of seeker ``seeker``'s certificate (``seeker1``, ``seeker2``, …)."""
    if isinstance(seeker, bool) or not isinstance(seeker, int) or seeker < 1:
        raise ValueError(f"seeker id {seeker!r} must be a positive integer")
    return f"seeker{seeker}"


def agent_names(seekers: int) -> list[str]:
    """Every certificate name of a run with ``seekers`` seekers, the router included."""
    return [ROUTER, CLOCK, SUPPORTER] + [seeker_name(k) for k in range(1, seekers + 1)]


@dataclass(frozen=True)
class CertPaths:
    """Where one identity's files are: the CA certificate, its certificate, its private key."""

    ca: Path
    cert: Path
    key: Path


def cert_paths(directory: str | Path, name: str) -> CertPaths:
    """The files of identity ``name`` in a directory written by :func:`generate`."""
    d = Path(directory)
    return CertPaths(d / "ca.pem", d / f"{name}.pem", d / f"{name}.key")


def openssl_binary() -> str | None:
    """Path of the ``openssl`` tool, or None when it is not installed."""
    return shutil.which("openssl")


def _run(openssl: str, args: list[str], cwd: Path) -> None:
    proc = subprocess.run([openssl, *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise UserError(f"openssl {args[0]} failed: {last}")


def _new_key(openssl: str, path: Path, cwd: Path) -> None:
    # P-256: generated in milliseconds (RSA takes ~0.1–1 s each) and accepted by rustls.
    _run(openssl, ["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path)], cwd)
    os.chmod(path, 0o600)


def _san(name: str, hosts: list[str]) -> str:
    entries = [f"DNS:{name}"]
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            entries.append(f"IP:{h}")
        except ValueError:
            entries.append(f"DNS:{h}")
    return ",".join(dict.fromkeys(entries))


def generate(directory: str | Path, seekers: int, *, router_hosts: tuple[str, ...] = (),
             days: int = DEFAULT_DAYS, overwrite: bool = False) -> dict[str, CertPaths]:
    """Write a fresh CA and a certificate + key for every name of :func:`agent_names`.

    ``router_hosts``: further DNS names or IP addresses the router is reached
    at (``localhost`` and ``127.0.0.1`` are always included). Returns
    name -> :class:`CertPaths`. Raises :class:`UserError` when ``openssl`` is
    missing, :class:`ConfigError` when ``directory`` already holds a CA and
    ``overwrite`` is false.
    """
    if isinstance(seekers, bool) or not isinstance(seekers, int) or seekers < 1:
        raise ConfigError(f"--seekers {seekers!r}: expected a positive number of seekers")
    openssl = openssl_binary()
    if openssl is None:
        raise UserError("openssl not found on PATH: it is needed to generate the test certificates")
    d = Path(directory).resolve()  # openssl runs in a temporary directory
    d.mkdir(parents=True, exist_ok=True)
    if (d / "ca.pem").exists() and not overwrite:
        raise ConfigError(f"{d / 'ca.pem'} already exists (pass --overwrite to replace every certificate)")
    with tempfile.TemporaryDirectory(prefix="flysend-certs-") as tmp_s:
        tmp = Path(tmp_s)
        ca_key = tmp / "ca.key"  # the CA key never leaves the temporary directory
        _new_key(openssl, ca_key, tmp)
        (tmp / "ca.cnf").write_text(
            "[req]\ndistinguished_name=dn\nprompt=no\nx509_extensions=v3\n[dn]\nCN=" + CA_NAME + "\n"
            "[v3]\nbasicConstraints=critical,CA:TRUE\nkeyUsage=critical,keyCertSign,cRLSign\n"
            "subjectKeyIdentifier=hash\n"
        )
        _run(openssl, ["req", "-x509", "-new", "-key", str(ca_key), "-config", "ca.cnf", "-days", str(days),
                       "-sha256", "-out", str(d / "ca.pem")], tmp)
        out: dict[str, CertPaths] = {}
        for serial, name in enumerate(agent_names(seekers), start=2):
            paths = cert_paths(d, name)
            _new_key(openssl, paths.key, tmp)
            hosts = ["localhost", "127.0.0.1", *router_hosts] if name == ROUTER else []
            (tmp / f"{name}.ext").write_text(
                "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                "extendedKeyUsage=serverAuth,clientAuth\n"
                f"subjectAltName={_san(name, hosts)}\nsubjectKeyIdentifier=hash\n"
                "authorityKeyIdentifier=keyid\n"
            )
            _run(openssl, ["req", "-new", "-key", str(paths.key), "-subj", f"/CN={name}", "-out", f"{name}.csr"], tmp)
            _run(openssl, ["x509", "-req", "-in", f"{name}.csr", "-CA", str(d / "ca.pem"), "-CAkey", str(ca_key),
                           "-set_serial", str(serial), "-days", str(days), "-sha256", "-extfile", f"{name}.ext",
                           "-out", str(paths.cert)], tmp)
            out[name] = paths
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m protocol.certs",
                                description="Generate a throwaway CA and one certificate per flysend agent.")
    p.add_argument("directory", help="where to write ca.pem, <name>.pem and <name>.key")
    p.add_argument("--seekers", type=int, required=True, help="number of seekers (seeker1 … seekerN)")
    p.add_argument("--router-host", action="append", default=[], metavar="HOST",
                   help="a DNS name or IP address the router is reached at (repeatable)")
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity in days (default {DEFAULT_DAYS})")
    p.add_argument("--overwrite", action="store_true", help="replace certificates already in the directory")
    ns = p.parse_args(argv)
    try:
        made = generate(ns.directory, ns.seekers, router_hosts=tuple(ns.router_host), days=ns.days,
                        overwrite=ns.overwrite)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {Path(ns.directory) / 'ca.pem'} and certificates for {', '.join(made)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
