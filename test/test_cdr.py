"""knee_contact.cdr against rosbags' own CDR serialiser and deserialiser: marker arrays made with
their arrays spliced in are the bytes rosbags makes of the whole messages, at every alignment;
stamps read from the front are the messages' stamps."""

from __future__ import annotations

import numpy as np
import pytest

from knee_contact.bag import BagError, typestore
from knee_contact.cdr import header_stamp_ns, splice_sequences
from knee_contact.scene import ADD, DELETE, FRAME, marker, marker_array_cdr

MARKERS = "visualization_msgs/msg/MarkerArray"


def _whole(markers) -> bytes:
    """rosbags' bytes of the MarkerArray with every point and colour a message object."""
    ty = typestore().types
    P, C = ty["geometry_msgs/msg/Point"], ty["std_msgs/msg/ColorRGBA"]
    msgs = []
    for i, m in enumerate(markers):
        msg = m.message(i)
        msg.points = [P(*p) for p in m.points.tolist()]
        msg.colors = [] if m.colors is None else [C(*c) for c in m.colors.tolist()]
        msgs.append(msg)
    return bytes(typestore().serialize_cdr(ty[MARKERS](markers=msgs), MARKERS))


@pytest.mark.parametrize("ns_len", range(1, 9))  # every alignment of the fields before the points
def test_spliced_marker_arrays_are_rosbags_bytes(ns_len):
    rng = np.random.default_rng(ns_len)
    k = 3 * (1 + ns_len)
    pts = rng.normal(size=(k, 3))
    cols = rng.uniform(size=(k, 4))
    markers = [marker(0.25, "femoral_component", "n" * ns_len, pts, (0.8, 0.8, 0.85, 1.0)),
               marker(0.5, FRAME, "p" * (9 - ns_len), pts[:3] * 2, colors=cols[:3]),
               marker(0.5, FRAME, "d", np.zeros((0, 3)), action=DELETE),
               marker(0.75, FRAME, "c" * ns_len, pts, colors=cols, action=ADD)]
    data = marker_array_cdr(markers)
    assert data == _whole(markers)
    back = typestore().deserialize_cdr(data, MARKERS)
    assert [len(m.points) for m in back.markers] == [k, 3, 0, k]
    got = np.array([(p.x, p.y, p.z) for p in back.markers[3].points])
    assert np.array_equal(got, pts)  # float64 as they were
    got = np.array([(c.r, c.g, c.b, c.a) for c in back.markers[3].colors])
    assert np.array_equal(got, cols.astype(np.float32))


@pytest.mark.parametrize("name_len", range(1, 9))
def test_splice_pads_as_rosbags_does(name_len):
    """A float64 sequence after a string: its count is followed by 4 bytes of padding or none."""
    ts, mtype = typestore(), "sensor_msgs/msg/JointState"
    ty = ts.types
    header = ty["std_msgs/msg/Header"](stamp=ty["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="t")
    values = np.random.default_rng(name_len).normal(size=7)
    sentinel = np.frombuffer(b"knee_pos", "<f8")

    def msg(position):
        return ty[mtype](header=header, name=["q" * name_len], position=position, velocity=np.ones(2),
                         effort=np.zeros(0))

    data = bytes(ts.serialize_cdr(msg(sentinel.copy()), mtype))
    spliced = splice_sequences(data, [(sentinel.tobytes(), values.tobytes(), len(values))])
    assert spliced == bytes(ts.serialize_cdr(msg(values), mtype))


def test_splice_refuses_what_it_cannot_place():
    m = marker(0.0, FRAME, "x", np.ones((3, 3)))
    data = bytes(typestore().serialize_cdr(typestore().types[MARKERS](markers=[m.message(0)]), MARKERS))
    ((sentinel, contents, count),) = m.arrays(0)
    with pytest.raises(BagError, match="occurs not"):
        splice_sequences(data, [(b"y" * 24, contents, count)])
    with pytest.raises(BagError, match="more than once"):
        splice_sequences(data + sentinel, [(sentinel, contents, count)])
    with pytest.raises(BagError, match="multiple of 8"):
        splice_sequences(data, [(sentinel, contents[:-4], count)])
    with pytest.raises(BagError, match="little-endian"):
        splice_sequences(b"\x00\x00\x00\x00" + data[4:], [(sentinel, contents, count)])


@pytest.mark.parametrize("little_endian", [True, False])
def test_stamps_read_from_the_front_are_the_messages(little_endian):
    ts = typestore()
    ty = ts.types
    stamp = ty["builtin_interfaces/msg/Time"](sec=12, nanosec=345_678_901)
    header = ty["std_msgs/msg/Header"](stamp=stamp, frame_id="tibia")
    want = 12 * 1_000_000_000 + 345_678_901
    js = ty["sensor_msgs/msg/JointState"](header=header, name=["x_t"], position=np.ones(1), velocity=np.ones(1),
                                          effort=np.ones(1))
    v = ty["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=3.0)
    ws = ty["geometry_msgs/msg/WrenchStamped"](header=header, wrench=ty["geometry_msgs/msg/Wrench"](force=v, torque=v))
    tf = ty["geometry_msgs/msg/TransformStamped"](
        header=header, child_frame_id="femoral_component",
        transform=ty["geometry_msgs/msg/Transform"](translation=v, rotation=ty["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=0.0, w=1.0)))
    for msg, mtype, seq in ((js, "sensor_msgs/msg/JointState", False), (ws, "geometry_msgs/msg/WrenchStamped", False),
                            (ty["tf2_msgs/msg/TFMessage"](transforms=[tf, tf]), "tf2_msgs/msg/TFMessage", True)):
        data = bytes(ts.serialize_cdr(msg, mtype, little_endian=little_endian))
        assert header_stamp_ns(data, sequence=seq) == want, mtype
    if little_endian:
        m = marker(12.345678901, FRAME, "x", np.ones((3, 3)))
        stamp_of = ts.deserialize_cdr(marker_array_cdr([m]), MARKERS).markers[0].header.stamp
        assert header_stamp_ns(marker_array_cdr([m]), sequence=True) == stamp_of.sec * 10**9 + stamp_of.nanosec
    empty = bytes(ts.serialize_cdr(ty[MARKERS](markers=[]), MARKERS, little_endian=little_endian))
    assert header_stamp_ns(empty, sequence=True) is None


def test_stamps_of_what_is_not_plain_cdr_are_refused():
    with pytest.raises(BagError, match="encapsulation '00070000'"):
        header_stamp_ns(b"\x00\x07\x00\x00" + bytes(8))
    with pytest.raises(BagError, match="too short"):
        header_stamp_ns(b"\x00\x01\x00\x00\x01\x00")
