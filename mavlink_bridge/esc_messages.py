"""ESC_INFO (290) and ESC_STATUS (291) of MAVLink's common.xml, for pymavlink copies that lack them.

pymavlink 2.4.50 ships a common.xml without these two messages although MAVLink's common.xml
defines them (and QGroundControl and PX4 use them). Importing this module registers them in the
message maps of pymavlink's v20 ``common``, ``ardupilotmega`` and ``all`` (mavutil's default) dialects and
of any other v20 dialect already imported, so parsers in this process decode them. Field order, wire layout and CRC extra are those of
common.xml (wire: fields sorted by type size; ESC_INFO 46 bytes, CRC extra 251; ESC_STATUS 57 bytes,
CRC extra 10); tests/test_monitor.py checks the layout byte by byte.
If the installed pymavlink already has them, nothing is changed.
"""
from __future__ import annotations

import importlib
import os
import struct
import sys

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common  # noqa: E402

ESC_INFO_ID = 290
ESC_STATUS_ID = 291
INT16_MAX = 32767
ESC_CONNECTION_TYPE_PPM = 0          # common.xml ESC_CONNECTION_TYPE
ESC_FAILURE_GENERIC = 64             # common.xml ESC_FAILURE_FLAGS


class MAVLink_esc_info_message(common.MAVLink_message):
    """ESC information for lower rate streaming (common.xml ESC_INFO)."""

    id = ESC_INFO_ID
    msgname = "ESC_INFO"
    fieldnames = ["index", "time_usec", "counter", "count", "connection_type", "info", "failure_flags",
                  "error_count", "temperature"]
    ordered_fieldnames = ["time_usec", "error_count", "counter", "failure_flags", "temperature", "index", "count",
                          "connection_type", "info"]
    fieldtypes = ["uint8_t", "uint64_t", "uint16_t", "uint8_t", "uint8_t", "uint8_t", "uint16_t", "uint32_t",
                  "int16_t"]
    fielddisplays_by_name = {"info": "bitmask", "failure_flags": "bitmask"}
    fieldenums_by_name = {"connection_type": "ESC_CONNECTION_TYPE", "failure_flags": "ESC_FAILURE_FLAGS"}
    fieldunits_by_name = {"time_usec": "us", "temperature": "cdegC"}
    native_format = bytearray(b"<QIHHhBBBB")
    orders = [5, 0, 2, 6, 7, 8, 3, 1, 4]
    lengths = [1, 4, 1, 4, 4, 1, 1, 1, 1]
    array_lengths = [0, 4, 0, 4, 4, 0, 0, 0, 0]
    crc_extra = 251
    unpacker = struct.Struct("<Q4IH4H4hBBBB")
    instance_field = "index"
    instance_offset = 42

    def __init__(self, index, time_usec, counter, count, connection_type, info, failure_flags, error_count,
                 temperature):
        common.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.index, self.time_usec, self.counter, self.count = index, time_usec, counter, count
        self.connection_type, self.info = connection_type, info
        self.failure_flags, self.error_count, self.temperature = failure_flags, error_count, temperature

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.error_count, self.counter, *self.failure_flags, *self.temperature, self.index,
            self.count, self.connection_type, self.info), force_mavlink1=force_mavlink1)


class MAVLink_esc_status_message(common.MAVLink_message):
    """ESC information for higher rate streaming (common.xml ESC_STATUS)."""

    id = ESC_STATUS_ID
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name = {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = "index"
    instance_offset = 56

    def __init__(self, index, time_usec, rpm, voltage, current):
        common.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.index, self.time_usec, self.rpm, self.voltage, self.current = index, time_usec, rpm, voltage, current

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.rpm, *self.voltage, *self.current, self.index), force_mavlink1=force_mavlink1)


_DIALECTS = {"pymavlink.dialects.v20." + d for d in ("common", "ardupilotmega", "all")} | {
    name for name in sys.modules if name.startswith("pymavlink.dialects.v20.")}
for _name in sorted(_DIALECTS):
    _map = getattr(importlib.import_module(_name), "mavlink_map", None)
    if _map is not None:
        for _cls in (MAVLink_esc_info_message, MAVLink_esc_status_message):
            _map.setdefault(_cls.id, _cls)
ESC_INFO = common.mavlink_map[ESC_INFO_ID]
ESC_STATUS = common.mavlink_map[ESC_STATUS_ID]
