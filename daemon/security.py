"""Zenoh configurations for a daemon on an untrusted network: mutual TLS and a read-only ACL.

The daemon publishes tips, points and status and answers two read-only
queries (status, calibration); it declares no subscriber and no queryable
that changes anything, so there is nothing to write to. Off the loopback
that is not enough: anyone who can reach the port can read. These builders
give the JSON5 documents (as dicts) for ``zenoh.config`` in ``idcmmd.toml``
(or ``--zenoh-config``) and for the viewers:

* **mutual TLS** (``transport.link.tls``): the daemon listens on ``tls/``
  only, presents its certificate and demands one from every peer, both
  signed by the lab's own CA; a peer without a valid certificate never
  completes the handshake;
* **access control** (``access_control``): default *deny*; peers whose
  certificate common name is listed may subscribe to and query
  ``idcmm/<arm>/**`` (and receive the daemon's publications, replies and
  liveliness); nothing else, from anyone else, in either direction. A
  future state-changing queryable would need its own rule naming who may
  call it.

Multicast scouting and gossip are written out as off: a Zenoh file that
leaves them out would otherwise get Zenoh's own defaults (multicast on).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: What a reader needs, as Zenoh's ACL names the messages (both flows).
READ_ONLY_MESSAGES = (
    "declare_subscriber",
    "put",
    "delete",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def read_only_acl(readers: Sequence[str], arm: str = "*") -> dict[str, Any]:
    """``access_control``: only certificates named in ``readers`` see ``idcmm/<arm>/**``.

    The rule admits each message kind in ``READ_ONLY_MESSAGES`` in both flows
    on the arm's keys only: the daemon's puts and replies go out, the readers'
    subscriptions and queries come in. A reader's own ``put`` reaches no
    subscriber, because the daemon declares none.
    """
    if not readers:
        raise ValueError("readers: name at least one certificate common name")
    if any(not r or not isinstance(r, str) for r in readers):
        raise ValueError(f"readers: common names must be non-empty strings, got {list(readers)}")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "idcmm-read",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(READ_ONLY_MESSAGES),
                "key_exprs": [f"idcmm/{arm}/**"],
            }
        ],
        "subjects": [{"id": "idcmm-readers", "cert_common_names": list(readers)}],
        "policies": [{"rules": ["idcmm-read"], "subjects": ["idcmm-readers"]}],
    }


def _tls(ca: Path, cert: Path, key: Path, *, listen: bool) -> dict[str, Any]:
    for what, path in (("ca", ca), ("cert", cert), ("key", key)):
        if not Path(path).is_file():
            raise ValueError(f"{what}: no such file {path}")
    tls: dict[str, Any] = {
        "root_ca_certificate": str(ca),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "connect_private_key": str(key),
        "connect_certificate": str(cert),
    }
    if listen:
        tls["listen_private_key"] = str(key)
        tls["listen_certificate"] = str(cert)
    return tls


def daemon_config(
    listen: Sequence[str],
    *,
    ca: Path,
    cert: Path,
    key: Path,
    readers: Sequence[str],
    arm: str = "*",
) -> dict[str, Any]:
    """The daemon's Zenoh file: ``tls/`` endpoints only, mutual TLS, read-only ACL."""
    plain = [e for e in listen if not e.startswith("tls/")]
    if not listen or plain:
        raise ValueError(f"listen: give tls/HOST:PORT endpoints only, got {list(listen)}")
    return {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": _tls(ca, cert, key, listen=True)}},
        "access_control": read_only_acl(readers, arm),
    }


def client_config(
    connect: Sequence[str], *, ca: Path, cert: Path, key: Path, mode: str = "client"
) -> dict[str, Any]:
    """A viewer's Zenoh file: connect to the daemon over ``tls/``, present its certificate.

    The endpoint's host must be a name in the daemon certificate's subject
    alternative names (``verify_name_on_connect``), e.g. ``tls/localhost:7447``.
    """
    if not connect or any(not e.startswith("tls/") for e in connect):
        raise ValueError(f"connect: give tls/HOST:PORT endpoints, got {list(connect)}")
    return {
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": _tls(ca, cert, key, listen=False)}},
    }


def write_config(path: Path, document: dict[str, Any]) -> Path:
    """Write a Zenoh configuration (JSON is valid JSON5), readable by its owner only."""
    path = Path(path)
    path.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    path.chmod(0o600)
    return path


__all__ = ["READ_ONLY_MESSAGES", "client_config", "daemon_config", "read_only_acl", "write_config"]
