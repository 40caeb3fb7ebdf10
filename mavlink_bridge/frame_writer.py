"""MAVLink 2 frames packed with struct and fastcrc: the bytes of pymavlink's ``MAVLink_message.pack``,
without a message object per frame.

pymavlink builds a message object, its header object and two bytearrays for every frame it packs
(about 5.6 us a frame here); the monitoring stream packs three to four frames on the daemon's step
path 50 times a second of sim time, so this packs straight from the field values (about 1.5 us):

    writer = FrameWriter(mav)                      # mav: the pymavlink MAVLink of the sender
    ATTITUDE = writer.layout(mavlink.MAVLink_attitude_message)
    frame = writer.frame(ATTITUDE, time_boot_ms, roll, pitch, yaw, p, q, r)

The values come in the *wire* order of the message (the class's ``ordered_fieldnames``: fields
sorted by type size, extensions last), arrays spread out, as the class's ``unpacker`` packs them.
The frame is what pymavlink packs (MAVLink 2 wire format, mavlink.io/en/guide/serialization.html):
trailing zero bytes of the payload cut (at least one byte kept), the sequence number and sender of
``mav`` (``mav.seq`` is advanced), CRC-16/MCRF4XX over the header after the magic byte, the payload
and the message's CRC extra; when ``mav.signing.sign_outgoing`` is set, the signature of
mavlink.io/en/guide/message_signing.html: link id, 48-bit timestamp (then advanced) and the first
six bytes of SHA-256(secret key + frame so far). tests/test_monitor.py compares the bytes with
pymavlink's for every streamed message, signed and unsigned.
"""
from __future__ import annotations

import hashlib
import struct
from typing import NamedTuple

from fastcrc.crc16 import mcrf4xx

MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGNATURE_PREFIX = struct.Struct("<BQ")          # link id, timestamp: the first 7 bytes are sent


class FrameLayout(NamedTuple):
    """What packing one message needs: its id, payload struct (wire order) and CRC extra."""

    msg_id: int
    payload: struct.Struct
    crc_extra: bytes


class FrameWriter:
    """Packs frames of one sender (module docstring)."""

    def __init__(self, mav):
        self.mav = mav

    @staticmethod
    def layout(message_class) -> FrameLayout:
        return FrameLayout(message_class.id, message_class.unpacker, bytes((message_class.crc_extra,)))

    def frame(self, layout: FrameLayout, *wire_values) -> bytes:
        """One frame of the message (values in wire order, module docstring); advances ``mav.seq``."""
        mav = self.mav
        payload = layout.payload.pack(*wire_values).rstrip(b"\0") or b"\0"
        signing = mav.signing
        signed = signing.sign_outgoing
        msg_id = layout.msg_id
        body = _HEADER.pack(MAGIC_V2, len(payload), IFLAG_SIGNED if signed else 0, 0, mav.seq, mav.srcSystem,
                            mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16) + payload
        mav.seq = (mav.seq + 1) % 256
        frame = body + _CRC.pack(mcrf4xx(body[1:] + layout.crc_extra, 0xFFFF))
        if not signed:
            return frame
        frame += _SIGNATURE_PREFIX.pack(signing.link_id, signing.timestamp)[:7]
        signing.timestamp += 1
        return frame + hashlib.sha256(signing.secret_key + frame).digest()[:6]
