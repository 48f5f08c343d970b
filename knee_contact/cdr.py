"""Two shortcuts through CDR, the encoding ROS 2 messages travel in and bags store.

rosbags serialises and deserialises a message one Python object per element. For a run's
mesh markers (two TRIANGLE_LIST markers of ~370 000 points on the default implant) that is
~2 s to make the points and write them, and as long again for a recorder to read them back
to learn the stamp: most of a surrogate run's time over ROS. So, written here because no
library offers them (rosbags has no array path for sequences of messages):

- :func:`splice_sequences`: a message serialised by rosbags with one sentinel element in
  each long sequence, and the sequences' real contents put in place of those elements;
- :func:`header_stamp_ns`: the stamp of a message that starts with a ``std_msgs/Header`` (or
  with a sequence of such messages, as TFMessage and MarkerArray), read from its first bytes.

Both follow the CDR rules ROS 2 uses (XCDR1, as rosbags writes): a 4-byte encapsulation
header (``00 01``: little-endian), then the fields in order, each aligned to its own size
counted from the end of that header; a sequence is a uint32 count and its elements.
test_cdr.py checks both against rosbags' own serialiser and deserialiser.
"""

from __future__ import annotations

import struct

from .bag import BagError

_ENDIAN = {b"\x00\x01": "<", b"\x00\x00": ">"}  # CDR_LE, CDR_BE


def _byte_order(data: bytes | memoryview) -> str:
    order = _ENDIAN.get(bytes(data[:2]))
    if order is None or len(data) < 4:
        raise BagError(f"CDR encapsulation {bytes(data[:4]).hex()!r}: expected plain CDR (00 01 or 00 00)")
    return order


def header_stamp_ns(data: bytes | memoryview, sequence: bool = False) -> int | None:
    """The header stamp (ns) of serialised message ``data``; with ``sequence``, that of its
    first element (a message whose first field is a sequence of stamped messages), or None
    if that sequence is empty."""
    order = _byte_order(data)
    at = 4
    if sequence:
        (count,) = struct.unpack_from(order + "I", data, at)
        if count == 0:
            return None
        at += 4
    if len(data) < at + 8:
        raise BagError(f"CDR message of {len(data)} bytes: too short for a header stamp at byte {at}")
    sec, nanosec = struct.unpack_from(order + "iI", data, at)
    return sec * 1_000_000_000 + nanosec


def splice_sequences(data: bytes, parts: list[tuple[bytes, bytes, int]]) -> bytes:
    """``data`` (little-endian CDR) with each sequence of one sentinel element given its contents.

    ``parts``: (the sentinel element's bytes, the contents' bytes, their element count), one per
    sequence; each sentinel must occur once in ``data``, as the only element of its sequence
    (count 1), and each contents' length must differ from its sentinel's by a multiple of 8, so
    that every field after it keeps its alignment (and its padding stays right).
    """
    if _byte_order(data) != "<":
        raise BagError("splice_sequences: expected little-endian CDR")
    cuts = []
    for sentinel, contents, count in parts:
        at = data.find(sentinel)
        if at < 0 or data.find(sentinel, at + 1) >= 0:
            raise BagError(f"splice_sequences: the sentinel {sentinel[:8].hex()}... occurs "
                           f"{'not' if at < 0 else 'more than once'} in the message")
        if count < 1 or (len(contents) - len(sentinel)) % 8:
            raise BagError(f"splice_sequences: {count} elements in {len(contents)} bytes for a sentinel of "
                           f"{len(sentinel)}: expected at least one element, and a size off by a multiple of 8")
        # The count is just before the element, or before 4 bytes of padding to an 8-byte field.
        for n in (4, 8):
            if struct.unpack_from("<I", data, at - n)[0] == 1 and not any(data[at - n + 4:at]):
                cuts.append((at - n, at, at + len(sentinel), count, contents))
                break
        else:
            raise BagError("splice_sequences: no sequence count of 1 before the sentinel")
    out, end = [], 0
    for length_at, start, stop, count, contents in sorted(cuts):
        out += [data[end:length_at], struct.pack("<I", count), data[length_at + 4:start], contents]
        end = stop
    out.append(data[end:])
    return b"".join(out)
