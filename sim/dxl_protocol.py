"""Dynamixel Protocol 2.0 packet codec for the servo side: CRC-16, byte stuffing, stream parser.

Written by hand because the official dynamixel-sdk implements only the master (it builds
instruction packets and parses status packets); an emulated servo needs the opposite direction:
parse instruction packets from an arbitrary byte stream and build status packets.

Packet layout: FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H, where LEN counts
INST + PARAMS + CRC (after stuffing) and the CRC (poly 0x8005, init 0, no reflection) covers
every byte before it, header included. Stuffing inserts an extra FD after any FF FF FD inside
INST/PARAMS so that the body never contains a header.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_LENGTH = 1024  # LEN above this is treated as an unreadable header (the SDK's own buffer limit)

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_FAST_SYNC_READ = 0x8A
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93

ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERR_ALERT = 0x80


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0) as Protocol 2.0 defines it."""
    for b in data:
        crc = ((crc << 8) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert FD after every FF FF FD in `body` (instruction + parameters)."""
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Inverse of `stuff`: FF FF FD FD -> FF FF FD."""
    return bytes(body).replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def encode(packet_id: int, instruction: int, params: bytes | bytearray = b"", *, corrupt_crc: bool = False) -> bytes:
    """A complete packet (header, stuffing, CRC). `corrupt_crc` flips the CRC (fault injection)."""
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    pkt = bytearray(HEADER)
    pkt += bytes([packet_id, length & 0xFF, length >> 8])
    pkt += body
    crc = crc16(pkt)
    if corrupt_crc:
        crc ^= 0xFFFF
    pkt += bytes([crc & 0xFF, crc >> 8])
    return bytes(pkt)


def status(packet_id: int, error: int, params: bytes | bytearray = b"", *, corrupt_crc: bool = False) -> bytes:
    """A status packet: INST 0x55, error byte, then parameters."""
    return encode(packet_id, INST_STATUS, bytes([error]) + bytes(params), corrupt_crc=corrupt_crc)


@dataclass(frozen=True)
class Packet:
    """A received packet with a valid CRC; `params` are unstuffed."""

    id: int
    instruction: int
    params: bytes


@dataclass(frozen=True)
class BadCrc:
    """A packet whose header, ID and length were readable but whose CRC did not match."""

    id: int


class StreamParser:
    """Incremental parser: feed bytes, get `Packet`s and `BadCrc`s; garbage is skipped.

    A partial packet that stalls longer than `stall_s` is dropped (the servos' own inter-byte
    timeout), so a corrupted length field cannot swallow the following packets for ever.
    """

    def __init__(self, stall_s: float = 0.02):
        self.buf = bytearray()
        self.stall_s = stall_s
        self._partial_since: float | None = None

    def feed(self, data: bytes, now: float = 0.0) -> list[Packet | BadCrc]:
        if self._partial_since is not None and data and now - self._partial_since > self.stall_s:
            self._drop_partial()
        self.buf += data
        out: list[Packet | BadCrc] = []
        while True:
            start = self._find_header()
            if start < 0:
                # keep a possible header prefix at the end
                keep = 0
                for k in (3, 2, 1):
                    if len(self.buf) >= k and HEADER.startswith(bytes(self.buf[-k:])):
                        keep = k
                        break
                del self.buf[: len(self.buf) - keep]
                break
            del self.buf[:start]
            if len(self.buf) < 7:
                break
            pid = self.buf[4]
            length = self.buf[5] | (self.buf[6] << 8)
            if length < 3 or length > MAX_LENGTH or pid == 0xFF or pid == 0xFD:
                del self.buf[:1]  # unreadable header: resynchronise on the next byte
                continue
            total = 7 + length
            if len(self.buf) < total:
                break
            pkt = bytes(self.buf[:total])
            del self.buf[:total]
            if crc16(pkt[:-2]) != (pkt[-2] | (pkt[-1] << 8)):
                out.append(BadCrc(pid))
                continue
            body = unstuff(pkt[7:-2])
            out.append(Packet(pid, body[0], body[1:]))
        self._partial_since = (now if self._partial_since is None else self._partial_since) if self.buf else None
        return out

    def _find_header(self) -> int:
        i = self.buf.find(HEADER)
        return i

    def _drop_partial(self) -> None:
        i = self.buf.find(HEADER)
        if i >= 0:
            del self.buf[: i + 1]
        else:
            self.buf.clear()
        self._partial_since = None
