"""rmw_zenoh's names on the wire: data keys, liveliness tokens, QoS strings, GIDs, attachments.

ROS 2 over rmw_zenoh (Jazzy ≥ 0.2.4, Kilted, Rolling) is plain Zenoh underneath,
so a process that writes the same key expressions and tokens *is* a ROS 2
publisher to every other node. The formats, from ros2/rmw_zenoh
(``docs/design.md``, ``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``qos.cpp``):

* data key ``<domain>/<topic without leading slash>/<DDS type name>/<type hash>``,
  e.g. ``0/idcmm/stylus/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3…``;
* node token ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>`` and
  publisher token ``@ros2_lv/<domain>/<zid>/<nid>/<id>/MP/<enclave>/<ns>/<node>``
  ``/<topic>/<type>/<hash>/<qos>``,
  with every ``/`` inside a name written ``%`` (so the root namespace is ``%``);
* the QoS field ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:lv,lv_s,lv_ns``, each
  value left empty where it equals rmw_zenoh's default (reliable, volatile,
  keep-last 42, infinite durations, automatic liveliness);
* an entity's GID is XXH3-128 of its token's key expression, the low then the high
  64-bit half, little-endian;
* every sample's attachment is Zenoh's serialization of (int64 sequence number
  from 1, int64 source timestamp in ns, 16-byte GID): 8 + 8 + one length byte
  (16) + 16 = 33 bytes. rmw_zenoh drops samples without it.

Type names and RIHS01 hashes come from ``rosbags``' Jazzy type store, not from here.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from functools import cache
from typing import Any

import xxhash

ADMIN_SPACE = "@ros2_lv"
#: rmw QoS enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
#: rmw_zenoh's defaults, which the QoS field leaves out
_DEFAULT = {"reliability": RELIABLE, "durability": VOLATILE, "history": KEEP_LAST, "depth": 42}

ATTACHMENT = struct.Struct("<qqB16s")
GID_SIZE = 16

_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Qos:
    """The QoS a publisher announces (the durations stay at their infinite defaults)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        def field(name: str) -> str:
            value = getattr(self, name)
            return "" if value == _DEFAULT[name] else str(value)

        hist = f"{field('history')},{field('depth')}"
        return f"{field('reliability')}:{field('durability')}:{hist}:,:,:,,"


def mangle(name: str) -> str:
    """A ROS name as one key-expression chunk: ``/`` becomes ``%``."""
    return name.replace("/", "%")


def check_ros_name(text: str, what: str, *, allow_slashes: bool = False) -> str:
    """``text`` if it is a valid ROS node name or namespace, else ``ValueError`` naming ``what``."""
    parts = [p for p in text.strip("/").split("/")] if allow_slashes else [text]
    if not all(_NAME_TOKEN.match(p) for p in parts) or "//" in text:
        raise ValueError(
            f"{what} {text!r}: expected letters, digits and underscores"
            f"{' separated by /' if allow_slashes else ''}, not starting with a digit"
        )
    return text


def ros_namespace(text: str) -> str:
    """``lab/arm1`` or ``/lab/arm1/`` → ``/lab/arm1``; empty → ``/``."""
    text = text.strip("/")
    if not text:
        return "/"
    check_ros_name(text, "namespace", allow_slashes=True)
    return "/" + text


def topic_name(namespace: str, leaf: str) -> str:
    ns = ros_namespace(namespace)
    return f"{ns.rstrip('/')}/{leaf}"


@cache
def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def typestore() -> Any:
    """rosbags' Jazzy type store (built once; it takes ~50 ms)."""
    return _typestore()


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` → ``geometry_msgs::msg::dds_::PoseStamped_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of ``msgtype`` (``RIHS01_<64 hex>``) from rosbags."""
    return typestore().hash_rihs01(msgtype)


def data_keyexpr(domain: int, topic: str, msgtype: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


def node_token(domain: int, zid: str, node_id: int, enclave: str, ns: str, node: str) -> str:
    nid = str(node_id)
    parts = (
        ADMIN_SPACE,
        str(domain),
        zid,
        nid,
        nid,
        "NN",
        mangle(enclave),
        mangle(ns),
        mangle(node),
    )
    return "/".join(parts)


def publisher_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    enclave: str,
    ns: str,
    node: str,
    topic: str,
    msgtype: str,
    qos: Qos,
) -> str:
    parts = (
        ADMIN_SPACE,
        str(domain),
        zid,
        str(node_id),
        str(entity_id),
        "MP",
        mangle(enclave),
        mangle(ns),
        mangle(node),
        mangle(topic),
        dds_type_name(msgtype),
        type_hash(msgtype),
        qos.keyexpr(),
    )
    return "/".join(parts)


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's liveliness key expression."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


def attachment(seq: int, source_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one sample."""
    return ATTACHMENT.pack(seq, source_ns, GID_SIZE, gid)
