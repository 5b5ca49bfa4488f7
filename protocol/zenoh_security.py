"""Zenoh security for several hosts: mutual TLS identities and the router's access-control rules.

Every process is a client of one router over ``tls/…`` with its own
certificate (:mod:`protocol.certs`); the router checks each certificate
against the test CA and matches the certificate's common name against the
subjects of its ``access_control`` rules, derived here from
:mod:`protocol.keys` and the publish/subscribe pattern of the services
(``services/processes/agents.py``):

=========  ==========================================  =============================================
agent      may put                                     may subscribe to / receive
=========  ==========================================  =============================================
seeker k   ``seeker/k/request``, ``seeker/k/ack``,     ``seeker/k/cells``, ``clock/done/0`` (the
           ``clock/done/k``, ``report/k``              supporter's step barrier), ``clock/tick``
supporter  ``seeker/j/cells`` (every seeker j),        ``seeker/*/request``, ``seeker/*/ack``,
           ``clock/done/0``, ``report/0``              ``clock/done/*``, ``clock/tick``
clock      ``clock/tick``                              ``**`` (the recorder)
=========  ==========================================  =============================================

All keys are under ``flysend/<run>/``; everything else is denied (default
deny), for these subjects and for any other certificate. Two further grants
keep :meth:`protocol.zenoh_bus.ZenohBus.wait_for_subscribers` working:

* every agent learns of every subscriber declaration of the run (egress
  ``declare_subscriber`` on ``flysend/<run>/**``) — a publisher's matching
  status needs them; they tell which keys are subscribed, never any data;
* the subscription liveliness tokens ``flysend_bus/sub/<token>/<keyexpr>``: an
  agent may declare a token only for an expression it may subscribe to, may
  watch tokens only for keys it may publish, and sees every token of the run.

The rules are router-side: peers talking directly to each other bypass them,
so a secured deployment uses ``client`` mode everywhere.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterable
from pathlib import Path

from protocol import keys
from protocol.ids import agent_sysid
from protocol.certs import CLOCK, ROUTER, SUPPORTER, cert_paths, seeker_name
from protocol.errors import ConfigError
from protocol.ids import SUPPORTER_AGENT

INGRESS, EGRESS = "ingress", "egress"


def subject_name(agent: int) -> str:
    """Certificate common name of agent ``agent`` (0 = ``supporter``, k = ``seeker<k>``)."""
    return SUPPORTER if agent == SUPPORTER_AGENT else seeker_name(agent)


def _seeker_ids(seekers: int | Iterable[int]) -> list[int]:
    ids = list(range(1, seekers + 1)) if isinstance(seekers, int) else sorted(set(seekers))
    if not ids:
        raise ConfigError("access control: a run needs at least one seeker")
    for k in ids:
        seeker_name(k)  # ValueError on a bad id
    return ids


def _token(keyexpr: str) -> str:
    """Liveliness key expression covering every subscription token on ``keyexpr``."""
    return f"{keys.TOKEN_PREFIX}/*/{keyexpr}"


def agent_grants(run_id: str, seekers: int | Iterable[int]) -> dict[str, dict[str, list[str]]]:
    """Who may do what: certificate name -> ``{"put": […], "subscribe": […]}`` key expressions.

    This mirrors what ``services/processes/agents.py`` publishes and subscribes to
    (tests/test_zenoh_security.py runs a whole lockstep run through the rules
    to catch drift). ``seekers``: their number (ids 1..n) or the ids themselves. ``put`` lists
    the keys the agent may publish; ``subscribe`` the key expressions it may
    declare subscribers on (and so receive samples from).
    """
    keys.check_run_id(run_id)
    ids = _seeker_ids(seekers)
    grants = {
        CLOCK: {"put": [keys.tick_key(run_id)], "subscribe": [keys.all_keys(run_id)]},
        SUPPORTER: {
            "put": [keys.cells_key(run_id, k) for k in ids]
            + [keys.done_key(run_id, SUPPORTER_AGENT), keys.report_key(run_id, SUPPORTER_AGENT)]
            # copies of its vehicle link's frames, for the recorder
            + [keys.vehicle_tx_key(run_id, agent_sysid(SUPPORTER_AGENT)),
               keys.vehicle_rx_key(run_id, agent_sysid(SUPPORTER_AGENT))],
            "subscribe": [keys.all_requests(run_id), keys.all_acks(run_id), keys.all_done(run_id),
                          keys.tick_key(run_id)],
        },
    }
    for k in ids:
        grants[seeker_name(k)] = {
            "put": [keys.request_key(run_id, k), keys.ack_key(run_id, k), keys.done_key(run_id, k),
                    keys.report_key(run_id, k), keys.vehicle_tx_key(run_id, agent_sysid(k)),
                    keys.vehicle_rx_key(run_id, agent_sysid(k))],
            "subscribe": [keys.cells_key(run_id, k), keys.done_key(run_id, SUPPORTER_AGENT), keys.tick_key(run_id)],
        }
    return grants


def acl_rules(run_id: str, seekers: int | Iterable[int]) -> dict:
    """The router's ``access_control`` object (Zenoh 1.x syntax) for one run, default deny.

    One subject per agent, matched by certificate common name, with one
    policy tying it to its rules (see the module docstring for what they grant).
    """
    grants = agent_grants(run_id, seekers)
    everything = keys.all_keys(run_id)
    rules, subjects, policies = [], [], []

    def rule(name: str, what: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> str:
        rid = f"{name} {what}"
        rules.append({"id": rid, "permission": "allow", "flows": flows, "messages": messages,
                      "key_exprs": list(dict.fromkeys(key_exprs))})
        return rid

    for name, g in grants.items():
        ids = [
            rule(name, "puts", [INGRESS], ["put"], g["put"]),
            rule(name, "subscribes", [INGRESS], ["declare_subscriber"], g["subscribe"]),
            rule(name, "receives", [EGRESS], ["put"], g["subscribe"]),
            rule(name, "sees subscribers", [EGRESS], ["declare_subscriber"], [everything]),
            rule(name, "announces its subscriptions", [INGRESS], ["liveliness_token"],
                 [_token(e) for e in g["subscribe"]]),
            rule(name, "counts subscribers", [INGRESS], ["declare_liveliness_subscriber", "liveliness_query"],
                 [_token(k) for k in g["put"]]),
            rule(name, "sees subscriptions", [EGRESS], ["liveliness_token"], [_token(everything)]),
        ]
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": f"{name} policy", "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def allowed(acl: dict, name: str, flow: str, message: str, key: str) -> bool:
    """Whether ``acl`` (an :func:`acl_rules` object) lets certificate ``name`` do ``message`` on ``key``.

    A model of the router's decision for allow-only rules: some rule of one of
    the subject's policies, with this flow and message, has a key expression
    that includes ``key`` (a concrete key). For tests and for reading a policy.
    """
    subjects = {s["id"] for s in acl.get("subjects", []) if name in s.get("cert_common_names", [])}
    by_id = {r["id"]: r for r in acl.get("rules", [])}
    for p in acl.get("policies", []):
        if not subjects & set(p["subjects"]):
            continue
        for rid in p["rules"]:
            r = by_id[rid]
            if flow in r["flows"] and message in r["messages"] and any(
                    keys.key_matches(e, key) for e in r["key_exprs"]):
                return True
    return acl.get("default_permission") == "allow"


def tls_items(tls_dir: str | Path, name: str, *, listens: bool) -> dict[str, object]:
    """Zenoh config entries for mutual TLS as identity ``name`` (files of :func:`protocol.certs.generate`).

    Every side presents its certificate and checks the other's against the
    CA (``enable_mtls``, which a client must set too); clients verify the
    router's name against the address they connect to. Only ``tls`` links are
    allowed, so no plain-TCP endpoint can slip in through a config file.
    Raises :class:`ConfigError` naming the first missing file.
    """
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise ConfigError(f"--zenoh-tls-name {name!r}: expected a certificate name such as seeker1")
    paths = cert_paths(tls_dir, name)
    for what, p in (("CA certificate", paths.ca), ("certificate", paths.cert), ("private key", paths.key)):
        if not p.is_file():
            raise ConfigError(f"--zenoh-tls-dir {tls_dir}: {what} {p.name} not found "
                              f"(generate with: python -m protocol.certs {tls_dir} --seekers N)")
    items: dict[str, object] = {
        "transport/link/protocols": ["tls"],
        "transport/link/tls/root_ca_certificate": str(paths.ca),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/verify_name_on_connect": True,
        "transport/link/tls/connect_private_key": str(paths.key),
        "transport/link/tls/connect_certificate": str(paths.cert),
    }
    if listens:
        items["transport/link/tls/listen_private_key"] = str(paths.key)
        items["transport/link/tls/listen_certificate"] = str(paths.cert)
    return items


def load_acl(path: str | Path) -> dict:
    """The ``access_control`` object in a JSON file (as written by ``python -m protocol.zenoh_security acl``).

    A file holding a whole Zenoh config is accepted too (its ``access_control``
    entry is used). Raises :class:`ConfigError` naming the file.
    """
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"--zenoh-acl {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--zenoh-acl {path}: not JSON (line {exc.lineno}: {exc.msg})") from None
    if isinstance(doc, dict) and "access_control" in doc:
        doc = doc["access_control"]
    if not isinstance(doc, dict) or not isinstance(doc.get("rules"), list):
        raise ConfigError(f"--zenoh-acl {path}: expected an access_control object with 'rules'")
    return doc


def router_config(run_id: str, seekers: int | Iterable[int], *, cert_dir: str = "/etc/zenoh/certs",
                  listen: Iterable[str] = ("tls/0.0.0.0:7447",)) -> dict:
    """A whole ``zenohd`` config: TLS listener with mutual TLS as ``router``, the run's ACL, no scouting.

    ``cert_dir`` is where the router finds ``ca.pem``, ``router.pem`` and
    ``router.key`` (inside its container). For ``docker/zenoh-tls/router.json5``.
    """
    base = Path(cert_dir)
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": str(base / "ca.pem"),
                "listen_private_key": str(base / f"{ROUTER}.key"),
                "listen_certificate": str(base / f"{ROUTER}.pem"),
                "enable_mtls": True,
            },
        }},
        "access_control": acl_rules(run_id, seekers),
    }


ROUTER_CONFIG_HEADER = """\
// GENERATED by `python -m protocol.zenoh_security router-config --run-id {run} --seekers {n}`: do not edit.
// The Zenoh router of the TLS deployment (docs/security.md): mutual TLS on tls/0.0.0.0:7447 and
// access-control rules per certificate common name for run '{run}' with {n} seekers.
// Mount the certificates of `python -m protocol.certs DIR --seekers {n}` at /etc/zenoh/certs.
"""


def render_router_config(run_id: str, seekers: int, **kw) -> str:
    """The text of a generated router config file (a comment header, then JSON)."""
    return (ROUTER_CONFIG_HEADER.format(run=run_id, n=seekers)
            + json.dumps(router_config(run_id, seekers, **kw), indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m protocol.zenoh_security",
                                description="Write the router's access-control rules or a whole TLS router config.")
    sub = p.add_subparsers(dest="what", required=True)
    a = sub.add_parser("acl", help="the access_control object (for --zenoh-acl)")
    r = sub.add_parser("router-config", help="a zenohd config: TLS + mutual TLS + ACL")
    for q in (a, r):
        q.add_argument("--run-id", default="run", help="the run's key prefix (default: %(default)s)")
        q.add_argument("--seekers", type=int, required=True, help="number of seekers")
        q.add_argument("-o", "--output", default=None, help="file to write (default: stdout)")
    r.add_argument("--cert-dir", default="/etc/zenoh/certs", help="certificates as seen by the router")
    r.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (default tls/0.0.0.0:7447; repeatable)")
    ns = p.parse_args(argv)
    try:
        if ns.seekers < 1:
            raise ConfigError(f"--seekers {ns.seekers}: expected at least 1")
        keys.check_run_id(ns.run_id)
        if ns.what == "acl":
            text = json.dumps(acl_rules(ns.run_id, ns.seekers), indent=2) + "\n"
        else:
            text = render_router_config(ns.run_id, ns.seekers, cert_dir=ns.cert_dir,
                                        listen=tuple(ns.listen or ("tls/0.0.0.0:7447",)))
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if ns.output:
        Path(ns.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
