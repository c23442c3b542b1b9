"""rmw_zenoh's formats, checked against the documented forms (ros2/rmw_zenoh's design
and liveliness code), the type hashes against rosbags', the attachment against Zenoh's
own serializer."""

from __future__ import annotations

import zenoh
import zenoh.ext as zext

from idcmm.daemon.bridges import rmw_zenoh as rmw

POSE = "geometry_msgs/msg/PoseStamped"
POINT = "geometry_msgs/msg/PointStamped"
#: as published for rosbags' Jazzy store (shared/interop/README.md)
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
POINT_HASH = "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897"
ZID = "9ca1cc1130ec7111f9cf33991442f11b"


def test_type_names_and_hashes():
    assert rmw.dds_type_name(POSE) == "geometry_msgs::msg::dds_::PoseStamped_"
    assert rmw.type_hash(POSE) == POSE_HASH == rmw.typestore().hash_rihs01(POSE)
    assert rmw.type_hash(POINT) == POINT_HASH


def test_the_pose_key_expression_of_domain_and_namespace():
    topic = rmw.topic_name("lab/arm1", "stylus")
    assert topic == "/lab/arm1/stylus"
    key = rmw.data_keyexpr(7, topic, POSE)
    assert key == f"7/lab/arm1/stylus/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
    zenoh.KeyExpr(key)  # a valid key expression
    assert rmw.topic_name("/", "points") == "/points"


def test_qos_field_leaves_rmw_zenohs_defaults_empty():
    assert rmw.Qos().keyexpr() == "::,10:,:,:,,"
    assert rmw.Qos(depth=42).keyexpr() == "::,:,:,:,,"
    assert rmw.Qos(reliability=rmw.BEST_EFFORT, depth=5).keyexpr() == "2::,5:,:,:,,"
    tl = rmw.Qos(durability=rmw.TRANSIENT_LOCAL, history=rmw.KEEP_ALL).keyexpr()
    assert tl == ":1:2,10:,:,:,,"
    # rmw_zenoh's parser: six ':' fields, history and durations split by ','
    parts = tl.split(":")
    assert len(parts) == 6 and [len(p.split(",")) for p in parts[2:]] == [2, 2, 2, 3]


def test_node_and_publisher_tokens():
    node = rmw.node_token(0, ZID, 0, "/", "/lab/arm1", "idcmm_bridge")
    assert node == f"@ros2_lv/0/{ZID}/0/0/NN/%/%lab%arm1/idcmm_bridge"
    pub = rmw.publisher_token(
        0, ZID, 0, 1, "/", "/lab/arm1", "idcmm_bridge", "/lab/arm1/stylus", POSE, rmw.Qos()
    )
    assert pub == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%lab%arm1/idcmm_bridge/%lab%arm1%stylus/"
        f"geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}/::,10:,:,:,,"
    )
    root = rmw.node_token(3, ZID, 0, "/", "/", "n")
    assert root == f"@ros2_lv/3/{ZID}/0/0/NN/%/%/n"
    for token in (node, pub, root):
        zenoh.KeyExpr(token)


def test_gid_is_xxh3_128_low_half_first():
    # XXH3-128 of the empty input is 0x99aa06d3014798d8_6001c324468d497f (xxHash's test
    # vectors); rmw_zenoh copies low64 then high64 in memory order (little-endian)
    assert rmw.gid_of("") == bytes.fromhex("7f498d4624c30160d8984701d306aa99")
    assert len(rmw.gid_of("@ros2_lv/0/x")) == 16 and rmw.gid_of("a") != rmw.gid_of("b")


def test_attachment_is_zenohs_serialization_of_seq_time_gid():
    gid = bytes(range(16))
    att = rmw.attachment(5, 1_797_000_000_123_456_789, gid)
    assert len(att) == 33
    ref = zext.z_serialize((zext.Int64(5), zext.Int64(1_797_000_000_123_456_789), gid)).to_bytes()
    assert att == ref
    seq, t_ns, back = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(att))
    assert (seq, t_ns, back) == (5, 1_797_000_000_123_456_789, gid)
