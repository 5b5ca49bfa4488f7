"""The launch plan: which processes one multi-process run needs, and their command lines.

One run (docs/hil.md) is a clock + recorder, a supporter service and its UAV
SITL (none for UI), and for every seeker k a seeker service and its UGV SITL.
:func:`plan` builds their command lines for two topologies that differ ONLY in
endpoints:

* ``local`` (``flysend launch``): every bus process is a Zenoh peer with
  gossip on (multicast scouting is always off), the clock listens on
  ``tcp/127.0.0.1:<free port>`` and the others connect to it (and listen on
  ``tcp/127.0.0.1:0``, so that gossip can connect them to each other); each service
  reaches its vehicle on a free loopback UDP port.
* ``compose`` (``docker-compose.yml``): every bus process is a client of the
  ``zenoh`` router service (``tcp/zenoh:7447``); each vehicle runs in its own
  container on a fixed well-known port, and the service that commands it joins
  that container's network namespace (``network_mode: service:<vehicle>``, a
  companion computer beside its autopilot), so the link is loopback there too:
  ``flysend sitl`` and the MAVLink link take IP addresses only and refuse
  non-loopback ones unless told otherwise.

Structurally: :func:`_build` makes every spec from the scenario and an
:class:`Endpoints` object, the only thing the two topologies choose.

``python -m services.processes.launch_plan --compose > docker-compose.yml`` writes the
committed compose file from this plan (``tests/test_compose.py`` checks they
have not drifted apart).
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

from protocol.signing import ENV_VAR as SIGNING_ENV_VAR
from protocol.zenoh_config import DEFAULT_ROUTER_PORT, ZENOH_VERSION, free_tcp_port, tcp_endpoint

TOPOLOGIES = ("local", "compose", "compose-tls")
DEFAULT_RUN_ID = "run"
"""The in-process ``flysend run`` uses the same run id, so result.json files compare equal."""

READY = r"\bready\b"
"""A process with dependants prints a stdout line matching this once it can be used."""

PASSTHROUGH_ENV = (SIGNING_ENV_VAR,)
"""Variables a process inherits from the launcher when set; their values never enter a spec."""

BASE_ENV = {"PYTHONUNBUFFERED": "1"}
"""Line-by-line output through pipes: the supervisor prefixes lines and waits for readiness lines."""

COMPOSE_ROUTER_SERVICE = "zenoh"
COMPOSE_ROUTER_IMAGE = f"eclipse/zenoh:{ZENOH_VERSION}"
"""The router runs the Zenoh version the image's eclipse-zenoh is pinned to (one constant)."""
COMPOSE_ROUTER_HEALTHCHECK = {
    # The router image is Alpine with BusyBox: `nc -z` succeeds once the router accepts connections.
    "test": ["CMD", "nc", "-z", "127.0.0.1", str(DEFAULT_ROUTER_PORT)],
    "interval": "2s", "timeout": "2s", "retries": 15, "start_period": "1s",
}
COMPOSE_IMAGE = "flysend:0.1.0"
COMPOSE_BUILD = {"context": ".", "dockerfile": "docker/Dockerfile",
                 "args": {"ZENOH_VERSION": ZENOH_VERSION,
                          # the image's user: run `FLYSEND_UID=$(id -u) FLYSEND_GID=$(id -g) docker compose ...`
                          # so that ./out fills with files you own
                          "FLYSEND_UID": "${FLYSEND_UID:-1000}", "FLYSEND_GID": "${FLYSEND_GID:-1000}"}}
"""How compose builds the flysend image (docker/Dockerfile)."""
COMPOSE_APP_DIR = "/app"
COMPOSE_VEHICLE_PORT_BASE = 14540
"""Vehicle instance i (UAV 0, UGV k = k) listens on 14540 + i, as PX4 SITL numbers its offboard ports."""
COMPOSE_DEFAULTS = {"config": "configs/terrain32.yaml", "framework": "milp1", "budget_cells": 27,
                    "out": "out/compose", "run_id": DEFAULT_RUN_ID}
"""The scenario docker-compose.yml runs."""


@dataclass(frozen=True)
class ProcessSpec:
    """One process of a run.

    ``argv`` starts with ``flysend``; ``env`` holds the variables set explicitly
    (on top of the launcher's environment); ``passthrough`` names variables
    inherited from the launcher's environment when set (never written anywhere);
    ``ready`` is a regex the process prints on stdout when its dependants may
    start; ``depends_on`` names the processes that must be up first; ``vehicle``
    names the vehicle process a service commands.
    """

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    ready: str | None = None
    depends_on: tuple[str, ...] = ()
    passthrough: tuple[str, ...] = ()
    vehicle: str | None = None


@dataclass(frozen=True)
class Endpoints:
    """Everything the two topologies choose differently: Zenoh and vehicle-link endpoints."""

    bus_server: tuple[str, ...]
    """Zenoh arguments of the clock."""
    bus_member: tuple[str, ...]
    """Zenoh arguments of every other bus process."""
    vehicles: Mapping[str, tuple[str, int]]
    """Vehicle process name -> (host, UDP port) of its link."""

    def bus_args(self, name: str) -> list[str]:
        return list(self.bus_server if name == "clock" else self.bus_member)

    def service_link(self, vehicle: str) -> list[str]:
        host, port = self.vehicles[vehicle]
        return ["--vehicle", f"udpout:{host}:{port}"]

    def vehicle_link(self, vehicle: str) -> list[str]:
        host, port = self.vehicles[vehicle]
        return ["--link", f"udpin:{host}:{port}"]


def vehicle_names(n_seekers: int, framework: str) -> list[str]:
    """The vehicle processes: ``uav`` (not for UI) and ``ugv1..r``."""
    return (["uav"] if framework != "ui" else []) + [f"ugv{k}" for k in range(1, n_seekers + 1)]


def _free_udp_ports(n: int) -> list[int]:
    # Hold every socket until all are bound so that the n ports are distinct.
    with ExitStack() as stack:
        ports = []
        for _ in range(n):
            s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


def local_endpoints(vehicles: Sequence[str], *, bus_port: int | None = None,
                    udp_ports: Sequence[int] | None = None) -> Endpoints:
    """Loopback peers with gossip, the clock listening, the others connecting to it; free ports unless given."""
    port = free_tcp_port() if bus_port is None else bus_port
    udp = list(udp_ports) if udp_ports is not None else _free_udp_ports(len(vehicles))
    if len(udp) != len(vehicles):
        raise ValueError(f"{len(vehicles)} vehicles need {len(vehicles)} UDP ports, got {len(udp)}")
    ep = tcp_endpoint(port)
    return Endpoints(
        bus_server=("--zenoh-mode", "peer", "--zenoh-listen", ep, "--zenoh-gossip"),
        # Members listen too (any free port): gossip can only mesh peers that have a locator.
        bus_member=("--zenoh-mode", "peer", "--zenoh-listen", tcp_endpoint(0), "--zenoh-connect", ep,
                    "--zenoh-gossip"),
        vehicles={v: ("127.0.0.1", p) for v, p in zip(vehicles, udp)},
    )


def compose_endpoints(vehicles: Sequence[str]) -> Endpoints:
    """Clients of the ``zenoh`` router service; vehicles on well-known ports, loopback in their namespace."""
    client = ("--zenoh-mode", "client", "--zenoh-connect", f"tcp/{COMPOSE_ROUTER_SERVICE}:{DEFAULT_ROUTER_PORT}")
    return Endpoints(
        bus_server=client,
        bus_member=client,
        vehicles={v: ("127.0.0.1", COMPOSE_VEHICLE_PORT_BASE + (0 if v == "uav" else int(v[3:]))) for v in vehicles},
    )


COMPOSE_CERTS_DIR = "/app/certs"
"""Where a container finds its own certificate, its key and the CA (docs/security.md)."""


@dataclass(frozen=True)
class TlsComposeEndpoints(Endpoints):
    """Compose with mutual TLS: every bus process a client of the router over ``tls/``, named by its certificate."""

    def bus_args(self, name: str) -> list[str]:
        return ["--zenoh-mode", "client", "--zenoh-connect", f"tls/{COMPOSE_ROUTER_SERVICE}:{DEFAULT_ROUTER_PORT}",
                "--zenoh-tls-dir", COMPOSE_CERTS_DIR, "--zenoh-tls-name", name]


def compose_tls_endpoints(vehicles: Sequence[str]) -> Endpoints:
    base = compose_endpoints(vehicles)
    return TlsComposeEndpoints(base.bus_server, base.bus_member, base.vehicles)


def scenario_argv(args: argparse.Namespace, *, framework: bool = True) -> list[str]:
    """The ``add_scenario_args`` flags of ``args``, as given (each process resolves them itself)."""
    out = ["--config", str(args.config)]
    if framework:
        out += ["--framework", args.framework]
    for flag, attr in (("--budget-cells", "budget_cells"), ("--budget-bits", "budget_bits"),
                       ("--trial", "trial"), ("--seed", "seed"), ("--map", "map"), ("--unknown", "unknown"),
                       ("--link-loss", "link_loss"), ("--link-delay", "link_delay"), ("--link-dup", "link_dup"),
                       ("--link-reorder", "link_reorder"), ("--link-seed", "link_seed")):
        value = getattr(args, attr, None)
        if value is not None:
            out += [flag, str(value)]
    if getattr(args, "crop_known", None):
        out.append("--crop-known")
    for window in getattr(args, "outage", None) or ():
        out += ["--outage", str(window)]
    if getattr(args, "profile", None) not in (None, "paper"):  # paper is every process's default
        out += ["--profile", str(args.profile)]
    return out


def count_seekers(args: argparse.Namespace) -> int:
    """r, the team size of the scenario (a --trial team has as many seekers as the config's)."""
    from services.runtime.config import load_config

    return len(load_config(args.config, getattr(args, "map", None), validate_team=getattr(args, "trial", None) is None,
                           unknown=getattr(args, "unknown", None),
                           crop_known=getattr(args, "crop_known", None)).team.seekers)


def _build(args: argparse.Namespace, n_seekers: int, ep: Endpoints) -> list[ProcessSpec]:
    run_id = getattr(args, "run_id", None) or DEFAULT_RUN_ID
    scen = scenario_argv(args)
    scen_vehicle = scenario_argv(args, framework=False)
    common = ["--run-id", run_id]

    def spec(name: str, argv: list[str], *, ready: str | None = None, vehicle: str | None = None) -> ProcessSpec:
        depends_on = ("clock", vehicle) if vehicle else ()
        return ProcessSpec(name, ["flysend", *argv], dict(BASE_ENV), ready, depends_on, PASSTHROUGH_ENV, vehicle)

    specs = [spec("clock", ["service", "clock", *scen, *common, "--out", str(args.out), *ep.bus_args("clock")],
                  ready=READY)]
    vehicles = vehicle_names(n_seekers, args.framework)
    for v in vehicles:
        kind = ["sitl", "uav"] if v == "uav" else ["sitl", "ugv", "--seeker", v[3:]]
        specs.append(spec(v, [*kind, *scen_vehicle, *ep.vehicle_link(v), "--lockstep"], ready=READY))
    if "uav" in vehicles:
        specs.append(spec("supporter", ["service", "supporter", *scen, *common, *ep.service_link("uav"),
                                        *ep.bus_args("supporter")], ready=READY, vehicle="uav"))
    for k in range(1, n_seekers + 1):
        specs.append(spec(f"seeker{k}", ["service", "seeker", "--seeker", str(k), *scen, *common,
                                         *ep.service_link(f"ugv{k}"), *ep.bus_args(f"seeker{k}")],
                          ready=READY, vehicle=f"ugv{k}"))
    return specs


def plan(args: argparse.Namespace, *, topology: str = "local", n_seekers: int | None = None,
         endpoints: Endpoints | None = None) -> list[ProcessSpec]:
    """The processes of one run, in start order (dependencies first).

    ``args`` is an ``add_scenario_args`` namespace plus ``out`` (the run's output
    directory) and optionally ``run_id``. ``n_seekers`` defaults to the config's
    team size; ``endpoints`` (tests) replaces the topology's endpoints.
    """
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology {topology!r}: expected one of {', '.join(TOPOLOGIES)}")
    r = count_seekers(args) if n_seekers is None else n_seekers
    if endpoints is None:
        vehicles = vehicle_names(r, args.framework)
        endpoints = {"local": local_endpoints, "compose": compose_endpoints,
                     "compose-tls": compose_tls_endpoints}[topology](vehicles)
    return _build(args, r, endpoints)


def child_env(spec: ProcessSpec, environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The environment a local child gets: the launcher's, then ``spec.env`` on top."""
    env = dict(environ)
    env.update(spec.env)
    return env


# ---------------------------------------------------------------- compose

COMPOSE_HEADER = """\
# GENERATED by `python -m services.processes.launch_plan --compose > docker-compose.yml`: do not edit.
# tests/test_compose.py fails when this file and services/processes/launch_plan.py drift apart.
#
# The default scenario ({config}, {framework}, B = {budget} cells) across containers: one
# service per agent process and one Zenoh router; every bus process is a client of the router.
# A service shares its vehicle's network namespace (network_mode), so their MAVLink link is loopback.
#   mkdir -p out && FLYSEND_UID=$(id -u) FLYSEND_GID=$(id -g) docker compose up --build --abort-on-container-failure
# (the image runs as that uid, so ./out fills with files you own; default 1000). The router
# is healthy once it accepts connections; the bus services start then, and every Zenoh
# client retries its connection for 30 s anyway (--zenoh-connect-timeout-s).
# The run is over when `clock` has exited (result.json and wire.mcap in ./{out}/);
# then `docker compose down` stops the router. FLYSEND_SIGNING_KEY is passed through from
# your shell when set (MAVLink 2 signing); it is never written to this file.
"""


def compose_document(specs: Sequence[ProcessSpec]) -> dict:
    """The docker-compose document (a plain dict) for a compose-topology plan."""
    import json

    router_cfg = "/etc/zenoh/router.json5"
    services: dict[str, dict] = {
        COMPOSE_ROUTER_SERVICE: {
            "image": COMPOSE_ROUTER_IMAGE,
            "command": ["-c", router_cfg],
            "volumes": [f"./docker/zenoh-router.json5:{router_cfg}:ro"],
            "expose": [f"{DEFAULT_ROUTER_PORT}/tcp"],
            "init": True,
            "healthcheck": dict(COMPOSE_ROUTER_HEALTHCHECK),
        }
    }
    for s in specs:
        on_bus = any(a.startswith("--zenoh-") for a in s.argv)
        # The bus services wait for a healthy router; the rest only need their peers started.
        deps = ({COMPOSE_ROUTER_SERVICE: {"condition": "service_healthy"}} if on_bus else {}) \
            | {d: {"condition": "service_started"} for d in s.depends_on}
        svc: dict = {
            "image": COMPOSE_IMAGE,
            "build": json.loads(json.dumps(COMPOSE_BUILD)),
            "command": list(s.argv),
            "working_dir": COMPOSE_APP_DIR,
            "environment": [f"{k}={v}" for k, v in s.env.items()] + list(s.passthrough),
            "volumes": [f"./configs:{COMPOSE_APP_DIR}/configs:ro", f"./out:{COMPOSE_APP_DIR}/out"],
            "init": True,
            "restart": "no",
        }
        if deps:
            svc["depends_on"] = deps
        if s.vehicle is not None:
            svc["network_mode"] = f"service:{s.vehicle}"
        services[s.name] = svc
    return {"name": "flysend", "services": services}


COMPOSE_TLS_HEADER = """\
# GENERATED by `python -m services.processes.launch_plan --compose-tls > docker-compose.tls.yml`: do not edit.
# The same run as docker-compose.yml over mutual TLS with the router's access control
# (docs/security.md): every bus process a client over tls/zenoh:7447 holding only its own
# certificate; the router lets a seeker publish only its own requests and read only its cells.
#   python -m protocol.certs out/certs --seekers {seekers} --router-host zenoh   # throwaway test CA
#   docker compose -f docker-compose.yml -f docker-compose.tls.yml up --build --abort-on-container-failure
"""


def compose_tls_document(specs: Sequence[ProcessSpec]) -> dict:
    """The override that turns the compose plan into its TLS + ACL variant (merged over docker-compose.yml)."""
    certs = "/etc/zenoh/certs"
    services: dict[str, dict] = {
        COMPOSE_ROUTER_SERVICE: {
            "volumes": ["./docker/zenoh-tls/router.json5:/etc/zenoh/router.json5:ro",
                        f"./out/certs/ca.pem:{certs}/ca.pem:ro", f"./out/certs/router.pem:{certs}/router.pem:ro",
                        f"./out/certs/router.key:{certs}/router.key:ro"],
        }
    }
    for s in specs:
        if "--zenoh-tls-name" not in s.argv:
            continue  # vehicles are not on the bus: unchanged
        # Each container gets its own certificate and key, and the CA: nothing else.
        services[s.name] = {"command": list(s.argv),
                            "volumes": [f"./out/certs/ca.pem:{COMPOSE_CERTS_DIR}/ca.pem:ro",
                                        f"./out/certs/{s.name}.pem:{COMPOSE_CERTS_DIR}/{s.name}.pem:ro",
                                        f"./out/certs/{s.name}.key:{COMPOSE_CERTS_DIR}/{s.name}.key:ro"]}
    return {"services": services}


def render_compose_tls(args: argparse.Namespace | None = None) -> str:
    import yaml

    args = compose_args() if args is None else args
    specs = plan(args, topology="compose-tls")
    header = COMPOSE_TLS_HEADER.format(seekers=count_seekers(args))
    return header + yaml.safe_dump(compose_tls_document(specs), sort_keys=False, default_flow_style=None,
                                   width=10_000)


def compose_args() -> argparse.Namespace:
    """The scenario namespace docker-compose.yml is generated from (:data:`COMPOSE_DEFAULTS`)."""
    ns = argparse.Namespace(config=None, framework=None, budget_cells=None, budget_bits=None,
                            trial=None, seed=None, map=None, out=None, run_id=None)
    for k, v in COMPOSE_DEFAULTS.items():
        setattr(ns, k, v)
    return ns


def render_compose(args: argparse.Namespace | None = None) -> str:
    """docker-compose.yml text for ``args`` (default: :func:`compose_args`)."""
    import yaml

    args = compose_args() if args is None else args
    specs = plan(args, topology="compose")
    header = COMPOSE_HEADER.format(config=args.config, framework=args.framework,
                                   budget=args.budget_cells, out=args.out)
    body = yaml.safe_dump(compose_document(specs), sort_keys=False, default_flow_style=None, width=10_000)
    return header + body


# ---------------------------------------------------------------- command line

def format_plan(specs: Sequence[ProcessSpec]) -> str:
    """One shell-quoted line per process (``name: env argv``); pass-through values are never shown."""
    import shlex

    lines = []
    for s in specs:
        words = [f"{k}={shlex.quote(v)}" for k, v in s.env.items()] + [shlex.join(s.argv)]
        lines.append(f"{s.name}: " + " ".join(words))
    return "\n".join(lines)


def _local_argv(argv: list[str]) -> list[str]:
    # The same interpreter as the launcher, whatever is on PATH.
    return [sys.executable, "-m", "services.commands.cli", *argv[1:]] if argv[:1] == ["flysend"] else list(argv)


def reconcile_restarts(result: Path, performed: Sequence[Mapping], cpu_s: Mapping[str, float] | None = None) -> dict:
    """result.json's ``restarts`` (what the clock learnt) made to agree with the restarts the supervisor
    performed: one the clock never heard of (e.g. a vehicle restarted after its last exchange) is added
    with ``"step": null``. ``cpu_s`` (the supervisor's CPU seconds per process) goes in as
    ``process_cpu_s``. Returns the (possibly rewritten) result."""
    import json
    from collections import Counter

    data = json.loads(result.read_text())
    listed = Counter(r["process"] for r in data.get("restarts", []))
    missing = []
    for r in performed:
        if listed[r["process"]] > 0:
            listed[r["process"]] -= 1
        else:
            missing.append({"process": r["process"], "step": None})
    if missing:
        data["restarts"] = list(data.get("restarts", [])) + missing
    if cpu_s:
        data["process_cpu_s"] = dict(cpu_s)
    if missing or cpu_s:
        tmp = result.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(result)
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.processes.launch_plan",
                                 description="print docker-compose.yml (or its TLS overlay) generated from the launch plan")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--compose", action="store_true", help="print docker-compose.yml")
    g.add_argument("--compose-tls", action="store_true", help="print docker-compose.tls.yml")
    a = ap.parse_args(argv)
    sys.stdout.write(render_compose_tls() if a.compose_tls else render_compose())
    return 0


if __name__ == "__main__":
    sys.exit(main())
