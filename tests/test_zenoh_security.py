"""Zenoh with mutual TLS and the router's access-control rules, on real loopback sessions.

A Python session in router mode stands in for zenohd: it listens on
``tls/127.0.0.1:PORT``, requires client certificates from the test CA and
enforces :func:`protocol.zenoh_security.acl_rules`. Every "is not delivered"
check publishes the denied frame and then an allowed sentinel on the same
session towards the same subscriber, so the sentinel's arrival proves the
denied frame would have arrived by then; the same scenario without the ACL
(the control) delivers the denied frame.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import certs, keys
from protocol.errors import ConfigError
from protocol.zenoh_config import DEFAULT_CONNECT_TIMEOUT_S, ZenohEndpoint, add_zenoh_args, endpoint_from_args, free_tcp_port
from protocol.zenoh_security import acl_rules, agent_grants, allowed, load_acl, render_router_config, router_config

SEEKERS = 2
TIMEOUT = 10.0

pytestmark = pytest.mark.skipif(certs.openssl_binary() is None, reason="openssl is needed to make test certificates")


@pytest.fixture(scope="module")
def tls_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    certs.generate(d, SEEKERS + 1)  # seeker3 has a valid certificate but no place in a 2-seeker run
    # A second CA whose certificates the router must refuse.
    certs.generate(d / "rogue", SEEKERS)
    return d


@pytest.fixture(scope="module")
def zbus():
    from protocol import zenoh_bus

    return zenoh_bus


def _acl_file(tmp_path, run_id, seekers=SEEKERS):
    f = tmp_path / "acl.json"
    f.write_text(json.dumps(acl_rules(run_id, seekers)))
    return str(f)


class Net:
    """A TLS router (with or without the ACL) and the clients of one run."""

    def __init__(self, zbus, tls_dir, tmp_path, run_id, *, acl=True, seekers=SEEKERS):
        self.zbus, self.tls_dir, self.run = zbus, tls_dir, run_id
        self.port = free_tcp_port()
        try:
            self.router = zbus.ZenohBus(ZenohEndpoint.tls_router(
                self.port, tls_dir, acl_file=_acl_file(tmp_path, run_id, seekers) if acl else None))
        except zbus.ZenohOpenError as exc:
            if "tls" in str(exc).lower() and "protocol" in str(exc).lower():
                pytest.skip(f"this eclipse-zenoh build has no TLS link: {exc}")
            raise
        self.buses = [self.router]

    def client(self, name, tls_dir=None):
        b = self.zbus.ZenohBus(ZenohEndpoint.tls_client(self.port, tls_dir or self.tls_dir, name))
        self.buses.append(b)
        return b

    def close(self):
        for b in reversed(self.buses):
            b.close()


@pytest.fixture
def net(zbus, tls_dir, tmp_path, run_id):
    n = Net(zbus, tls_dir, tmp_path, run_id)
    yield n
    n.close()


def _only(sub, expected):
    """The next frame is ``expected`` and nothing else arrived before it."""
    assert sub.get(TIMEOUT) == expected
    assert sub.drain() == []


# ---------------------------------------------------------------- the rules (pure)

def _every_key(run, seekers):
    ks = [keys.tick_key(run)]
    for k in range(seekers + 3):
        ks += [keys.request_key(run, k), keys.cells_key(run, k), keys.ack_key(run, k), keys.done_key(run, k),
               keys.report_key(run, k), keys.sensor_key(run, k), keys.vehicle_tx_key(run, k),
               keys.vehicle_rx_key(run, k)]
    return ks


def _expected_put(name, key, run, seekers):
    kind, ident = keys.parse_key(key)
    if name == "clock":
        return kind == "tick"
    if name == "supporter":
        return ((kind == "cells" and 1 <= ident <= seekers) or (kind in ("done", "report") and ident == 0)
                or (kind in ("tx", "rx") and ident == 1))  # copies of its own vehicle link (sysid 1)
    if name.startswith("seeker") and int(name[6:]) <= seekers:
        k = int(name[6:])
        return ((kind in ("request", "ack", "done", "report") and ident == k)
                or (kind in ("tx", "rx") and ident == 1 + k))  # its UGV is sysid 1 + k
    return False


def _expected_receive(name, key, run, seekers):
    kind, ident = keys.parse_key(key)
    if name == "clock":
        return True
    if name == "supporter":
        return kind in ("request", "ack", "done", "tick")
    if name.startswith("seeker") and int(name[6:]) <= seekers:
        return kind == "tick" or (kind == "cells" and ident == int(name[6:])) or (kind == "done" and ident == 0)
    return False


@settings(max_examples=15, deadline=None)
@given(seekers=st.integers(1, 4), run=st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_-]{0,7}", fullmatch=True))
def test_rules_grant_exactly_the_services_pattern(seekers, run):
    acl = acl_rules(run, seekers)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    names = ["clock", "supporter", "router", "intruder"] + [f"seeker{k}" for k in range(1, seekers + 2)]
    for key in _every_key(run, seekers) + _every_key(run + "x", seekers):
        for name in names:
            mine = keys.run_of(key) == run
            assert allowed(acl, name, "ingress", "put", key) == (mine and _expected_put(name, key, run, seekers)), \
                (name, key)
            assert allowed(acl, name, "egress", "put", key) == (mine and _expected_receive(name, key, run, seekers)), \
                (name, key)
            # A subscriber may only be declared where samples may be received.
            assert allowed(acl, name, "ingress", "declare_subscriber", key) == allowed(acl, name, "egress", "put", key)


def test_rules_hand_checked_for_one_seeker():
    g = agent_grants("r", 1)
    assert g["seeker1"] == {
        "put": ["flysend/r/seeker/1/request", "flysend/r/seeker/1/ack", "flysend/r/clock/done/1", "flysend/r/report/1",
                "flysend/r/vehicle/2/tx", "flysend/r/vehicle/2/rx"],
        "subscribe": ["flysend/r/seeker/1/cells", "flysend/r/clock/done/0", "flysend/r/clock/tick"]}
    assert g["supporter"]["subscribe"] == ["flysend/r/seeker/*/request", "flysend/r/seeker/*/ack",
                                           "flysend/r/clock/done/*", "flysend/r/clock/tick"]
    acl = acl_rules("r", 1)
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "clock": ["clock"], "supporter": ["supporter"], "seeker1": ["seeker1"]}
    assert allowed(acl, "supporter", "ingress", "declare_subscriber", "flysend/r/seeker/*/request")
    assert not allowed(acl, "seeker1", "ingress", "declare_subscriber", "flysend/r/seeker/*/cells")
    assert allowed(acl, "seeker1", "ingress", "liveliness_token", "flysend_bus/sub/abc-0/flysend/r/seeker/1/cells")
    assert not allowed(acl, "seeker1", "ingress", "liveliness_token", "flysend_bus/sub/abc-0/flysend/r/seeker/2/cells")
    with pytest.raises(ValueError):
        acl_rules("bad run", 1)
    with pytest.raises(ConfigError):
        acl_rules("r", [])


def test_zenoh_accepts_the_generated_configs(tls_dir, tmp_path):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("access_control", json.dumps(acl_rules("r", 3)))
    assert json.loads(c.get_json("access_control/default_permission")) == "deny"
    f = tmp_path / "router.json5"
    f.write_text(render_router_config("r", 3, cert_dir=str(tls_dir)))
    z = zenoh.Config.from_file(str(f))
    assert json.loads(z.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(z.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]


def test_docker_router_config_is_generated(tmp_path):
    """docker/zenoh-tls/router.json5 is the generated config of the compose run (run, 3 seekers)."""
    shipped = Path(__file__).resolve().parents[1] / "docker" / "zenoh-tls" / "router.json5"
    assert shipped.read_text() == render_router_config("run", 3)
    body = "\n".join(line for line in shipped.read_text().splitlines() if not line.startswith("//"))
    assert json.loads(body) == router_config("run", 3)


# ---------------------------------------------------------------- flags and endpoints

def test_tls_flags_round_trip(tls_dir, tmp_path):
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    ns = p.parse_args(["--zenoh-mode", "client", "--zenoh-tls-dir", str(tls_dir)])
    e = endpoint_from_args(ns, tls_name="seeker1")
    assert e == ZenohEndpoint(mode="client", connect=("tls/127.0.0.1:7447",), tls_dir=str(tls_dir), tls_name="seeker1",
                              connect_timeout_s=DEFAULT_CONNECT_TIMEOUT_S)
    assert "mtls as seeker1" in e.describe()
    items = e.config_items()
    assert items["transport/link/protocols"] == ["tls"]
    assert items["transport/link/tls/enable_mtls"] is True
    assert items["transport/link/tls/connect_certificate"].endswith("seeker1.pem")
    assert "transport/link/tls/listen_certificate" not in items  # a client does not listen
    ns = p.parse_args(["--zenoh-mode", "client", "--zenoh-tls-dir", str(tls_dir), "--zenoh-tls-name", "clock"])
    assert endpoint_from_args(ns, tls_name="seeker1").tls_name == "clock"  # the flag wins
    acl = _acl_file(tmp_path, "r")
    ns = p.parse_args(["--zenoh-mode", "router", "--zenoh-tls-dir", str(tls_dir), "--zenoh-acl", acl])
    r = endpoint_from_args(ns)
    assert (r.listen, r.tls_name, r.acl_file) == (("tls/127.0.0.1:7447",), "router", acl)
    assert r.config_items()["access_control"] == acl_rules("r", SEEKERS)
    assert endpoint_from_args(p.parse_args([])) == ZenohEndpoint(connect_timeout_s=DEFAULT_CONNECT_TIMEOUT_S)


@pytest.mark.parametrize("kw, match", [
    (dict(mode="client", tls_dir="D"), "needs --zenoh-tls-name"),
    (dict(mode="client", tls_name="seeker1"), "needs --zenoh-tls-dir"),
    (dict(mode="client", connect=("tcp/127.0.0.1:7447",), tls_dir="D", tls_name="clock"), "must be tls/"),
    (dict(mode="router", listen=("tcp/127.0.0.1:7447",), tls_dir="D"), "must be tls/"),
    (dict(mode="client", acl_file="acl.json"), "enforced by the router"),
])
def test_bad_tls_settings_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match) as info:
        ZenohEndpoint(**kw)
    assert "\n" not in str(info.value)


def test_missing_files_are_config_errors_naming_them(tls_dir, tmp_path):
    with pytest.raises(ConfigError, match="seeker9.pem not found"):
        ZenohEndpoint.tls_client(7447, tls_dir, "seeker9").to_config()
    with pytest.raises(ConfigError, match="--zenoh-tls-name"):
        ZenohEndpoint.tls_client(7447, tls_dir, "../ca").to_config()
    with pytest.raises(ConfigError, match="--zenoh-acl .*missing.json"):
        ZenohEndpoint.tls_router(7447, tls_dir, acl_file=str(tmp_path / "missing.json")).to_config()
    bad = tmp_path / "bad.json"
    bad.write_text("{ rules: [")
    with pytest.raises(ConfigError, match="not JSON"):
        load_acl(bad)


def test_certificates_name_their_agent_and_chain_to_the_ca(tls_dir):
    made = certs.agent_names(SEEKERS + 1)
    assert made == ["router", "clock", "supporter", "seeker1", "seeker2", "seeker3"]
    for name in made:
        p = certs.cert_paths(tls_dir, name)
        subject = subprocess.run(["openssl", "x509", "-in", str(p.cert), "-noout", "-subject"],
                                 capture_output=True, text=True, check=True).stdout
        assert subject.strip().endswith(f"CN = {name}") or subject.strip().endswith(f"CN={name}")
        assert (p.key.stat().st_mode & 0o077) == 0  # private keys are not world- or group-readable
        subprocess.run(["openssl", "verify", "-CAfile", str(p.ca), str(p.cert)], capture_output=True, check=True)
    assert not (tls_dir / "ca.key").exists()  # the CA key is thrown away
    with pytest.raises(ConfigError, match="already exists"):
        certs.generate(tls_dir, 1)


def test_cert_command_line(tmp_path):
    import protocol

    env = dict(os.environ, PYTHONPATH=str(Path(protocol.__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-m", "protocol.certs", "c", "--seekers", "1"],  # relative to cwd
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr
    assert sorted(f.name for f in (tmp_path / "c").iterdir()) == sorted(
        ["ca.pem"] + [f"{n}.{ext}" for n in ("router", "clock", "supporter", "seeker1") for ext in ("pem", "key")])
    again = subprocess.run([sys.executable, "-m", "protocol.certs", str(tmp_path / "c"), "--seekers", "1"],
                           capture_output=True, text=True)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "already exists" in again.stderr


# ---------------------------------------------------------------- real sessions

def test_clients_without_a_valid_certificate_cannot_connect(zbus, net, tls_dir, tmp_path):
    no_cert = ZenohEndpoint(mode="client", connect=(f"tls/127.0.0.1:{net.port}",))  # TLS, but no client cert
    cfg = no_cert.to_config()
    cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_dir / "ca.pem")))
    with pytest.raises(zbus.ZenohOpenError, match="cannot open Zenoh session"):
        zbus.ZenohBus(no_cert, config=cfg)
    with pytest.raises(zbus.ZenohOpenError):  # plain TCP to the TLS port
        zbus.ZenohBus(ZenohEndpoint.client(net.port))
    with pytest.raises(zbus.ZenohOpenError):  # a certificate from another CA
        zbus.ZenohBus(ZenohEndpoint(mode="client", connect=(f"tls/127.0.0.1:{net.port}",),
                                    tls_dir=str(tls_dir / "rogue"), tls_name="seeker1"))
    net.client("seeker1").close()  # and the genuine certificate connects


def test_seeker_request_reaches_the_supporter_and_forgeries_do_not(net):
    run = net.run
    clock, sup, s1, s2 = (net.client(n) for n in ("clock", "supporter", "seeker1", "seeker2"))
    requests = sup.subscribe(keys.all_requests(run))
    tap = clock.subscribe(keys.all_keys(run))
    own = keys.request_key(run, 1)
    s1.wait_for_subscribers(own, 2, TIMEOUT)  # the supporter and the recorder
    # seeker1 forges seeker2's request, the supporter's cells and a tick, then sends its own request.
    for forged in (keys.request_key(run, 2), keys.cells_key(run, 2), keys.tick_key(run), keys.done_key(run, 0)):
        s1.publish(forged, b"forged")
    s1.publish(own, b"mine")
    _only(requests, (own, b"mine"))
    _only(tap, (own, b"mine"))
    # The supporter receives every seeker's request.
    s2.publish(keys.request_key(run, 2), b"two")
    _only(requests, (keys.request_key(run, 2), b"two"))


def test_without_the_acl_the_same_forgery_is_delivered(zbus, tls_dir, tmp_path, run_id):
    """The control: TLS alone authenticates but does not authorise."""
    n = Net(zbus, tls_dir, tmp_path, run_id, acl=False)
    try:
        sup, s1 = n.client("supporter"), n.client("seeker1")
        requests = sup.subscribe(keys.all_requests(run_id))
        s1.wait_for_subscribers(keys.request_key(run_id, 2), 1, TIMEOUT)
        s1.publish(keys.request_key(run_id, 2), b"forged")
        s1.publish(keys.request_key(run_id, 1), b"mine")
        assert requests.get(TIMEOUT) == (keys.request_key(run_id, 2), b"forged")
        assert requests.get(TIMEOUT) == (keys.request_key(run_id, 1), b"mine")
    finally:
        n.close()


def test_a_seeker_receives_only_its_own_cells(net):
    run = net.run
    sup, s1, s2 = (net.client(n) for n in ("supporter", "seeker1", "seeker2"))
    # seeker1 also tries to listen to seeker2's cells, directly and by wildcard; one queue, arrival order.
    inbox1 = s1.subscribe([keys.cells_key(run, 2), f"{keys.run_prefix(run)}/seeker/*/cells",
                           keys.cells_key(run, 1)])
    inbox2 = s2.subscribe(keys.cells_key(run, 2))
    for k in (1, 2):
        sup.wait_for_subscribers(keys.cells_key(run, k), 1, TIMEOUT)
    sup.publish(keys.cells_key(run, 2), b"for two")
    sup.publish(keys.cells_key(run, 1), b"for one")
    _only(inbox2, (keys.cells_key(run, 2), b"for two"))
    _only(inbox1, (keys.cells_key(run, 1), b"for one"))


def test_unknown_identities_get_nothing(net):
    """seeker3 (valid CA, not in this run) can connect but not publish."""
    run = net.run
    sup, s1, s3 = (net.client(n) for n in ("supporter", "seeker1", "seeker3"))
    requests = sup.subscribe(keys.all_requests(run))
    s1.wait_for_subscribers(keys.request_key(run, 1), 1, TIMEOUT)
    # seeker3 is not even told who subscribes (its client may then keep the frames to itself);
    # the router would refuse them anyway: no rule names seeker3 (test_rules_grant_exactly_…).
    s3.publish(keys.request_key(run, 3), b"forged")
    s3.publish(keys.request_key(run, 1), b"forged")
    s1.publish(keys.request_key(run, 1), b"mine")
    _only(requests, (keys.request_key(run, 1), b"mine"))


def test_a_whole_run_through_the_acl_router_equals_the_simulator(zbus, tls_dir, tmp_path, run_id):
    """Every frame of a real lockstep run (and every subscriber count) passes the rules."""
    from test_agents import run_services, same

    from services.processes.agents import RunSpec
    from services.runtime.runs import make_transport
    from services.runtime.config import load_config, trial_team
    from services.core.simulator import run_simulation

    sc = load_config("configs/maze30.yaml")
    team = trial_team(sc, 1)
    assert len(team.seekers) == SEEKERS + 1  # the fixture made certificates for seeker1..3
    spec = RunSpec(sc, "milp1", 6, team, 1, run_id)
    ref = run_simulation(sc, "milp1", 6, team=team, trial=1, transport=make_transport(sc, "milp1", 6, team))
    net = Net(zbus, tls_dir, tmp_path, run_id, seekers=len(team.seekers))
    try:
        names = iter(["clock", "supporter"] + [f"seeker{k}" for k in spec.seeker_ids])
        got = run_services(spec, lambda: net.client(next(names)))
    finally:
        net.close()
    same(ref, got)


def test_the_zenohd_router_config_enforces_the_same_rules(zbus, tls_dir, tmp_path, run_id):
    """The file shipped for zenohd (here loaded by a Python router) gives TLS + the ACL."""
    import zenoh

    port = free_tcp_port()
    f = tmp_path / "router.json5"
    f.write_text(render_router_config(run_id, SEEKERS, cert_dir=str(tls_dir), listen=(f"tls/127.0.0.1:{port}",)))
    router = zbus.ZenohBus(ZenohEndpoint(mode="router"), config=zenoh.Config.from_file(str(f)))
    buses = [router]
    try:
        sup, s1 = (zbus.ZenohBus(ZenohEndpoint.tls_client(port, tls_dir, n)) for n in ("supporter", "seeker1"))
        buses += [sup, s1]
        requests = sup.subscribe(keys.all_requests(run_id))
        s1.wait_for_subscribers(keys.request_key(run_id, 1), 1, TIMEOUT)
        s1.publish(keys.request_key(run_id, 2), b"forged")
        s1.publish(keys.request_key(run_id, 1), b"mine")
        _only(requests, (keys.request_key(run_id, 1), b"mine"))
        with pytest.raises(zbus.ZenohOpenError):
            zbus.ZenohBus(ZenohEndpoint.client(port))
    finally:
        for b in reversed(buses):
            b.close()
