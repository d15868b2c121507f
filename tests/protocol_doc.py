"""The protocol document (docs/protocol.md) read as data: its tables, vectors and patch grammar,
for the tests that hold it to the codec (tests/test_protocol_doc*.py)."""

import math
import re
import struct
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

import transport
from transport import WireError

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "protocol.md"
VECTORS = Path(transport.__file__).with_name("vectors.txt")
INT_TYPES = {"u8": "B", "u16": "H", "u32": "I", "u64": "Q", "f32": "f"}


class Row(NamedTuple):
    line: int
    cells: tuple

    def where(self, table: "Table") -> str:
        return f"docs/protocol.md:{self.line} ({table.heading}) row | {' | '.join(self.cells)} |"


class Table(NamedTuple):
    heading: str
    header: tuple
    rows: list

    def col(self, row: Row, name: str) -> str:
        return row.cells[self.header.index(name)]


def _cells(line: str) -> tuple:
    return tuple(c.strip() for c in line.strip().strip("|").split("|"))


def parse_tables(text: str) -> list:
    """Every pipe table of the document, with the heading it sits under."""
    tables, heading, lines, fenced = [], "", text.splitlines(), False
    i = 0
    while i < len(lines):
        line = lines[i]
        fenced ^= line.startswith("```")
        if line.startswith("#") and not fenced:
            heading = line.lstrip("#").strip()
        if line.startswith("|") and i + 1 < len(lines) and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[i + 1].strip()):
            header, rows = _cells(line), []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(Row(i + 1, _cells(lines[i])))
                i += 1
            tables.append(Table(heading, header, rows))
            continue
        i += 1
    return tables


TEXT = DOC.read_text()
TABLES = parse_tables(TEXT)


def table(heading_start: str, first_column: str, nth: int = 0) -> Table:
    found = [t for t in TABLES if t.heading.startswith(heading_start) and t.header[0] == first_column]
    assert len(found) > nth, f"docs/protocol.md: no table starting with column {first_column!r} under {heading_start!r}"
    return found[nth]


def code(cell: str) -> str:
    """A cell without its backticks."""
    return cell.replace("`", "").strip()


def offset_of(text: str, **names: int) -> int:
    """A layout table's offset: ``36``, ``20 + L``, ``36 + 24 j`` (terms ``N``, ``name`` or ``N name``)."""
    total = 0
    for term in text.split(" + "):
        m = re.fullmatch(r"(\d+)?\s*([A-Za-z])?", term.strip())
        assert m and (m[1] or m[2]), f"offset {text!r}: term {term!r}"
        total += int(m[1] or 1) * (names[m[2]] if m[2] else 1)
    return total


def read_vectors() -> list:
    out = []
    for line in VECTORS.read_text().splitlines():
        if line and not line.startswith("#"):
            name, expect, hexdata, *fields = line.split()
            out.append((name, expect, bytes.fromhex(hexdata), dict(f.split("=", 1) for f in fields)))
    return out


def verdict(data: bytes) -> str:
    try:
        transport.decode(data)
    except WireError as exc:
        return exc.reason
    return "ok"


# -- patches (section 8's grammar) ------------------------------------------------------------------------------------

class Patch(NamedTuple):
    sets: tuple  # (offset, bytes)
    length: int | None
    xor: int | None
    first: int | None

    def touched(self, base_len: int) -> list:
        """The byte ranges ``[start, end)`` this patch sets or cuts (a payload length: bytes 6-7 and what it cuts)."""
        out = [(offset, offset + len(data)) for offset, data in self.sets]
        if self.length is not None:
            out += [(6, 8), (20 + min(self.length, base_len - 24), math.inf)]
        return out

    def overlaps(self, other: "Patch", base_len: int) -> bool:
        return any(a < d and c < b for a, b in self.touched(base_len) for c, d in other.touched(base_len))


def parse_patch(text: str) -> Patch:
    sets, length, xor, first = [], None, None, None
    for op in (o.strip() for o in code(text).split(";")):
        if m := re.fullmatch(r"bytes? (\d+)(?:-(\d+))? = ((?:[0-9a-f]{2} ?)+)", op):
            low, high = int(m[1]), int(m[2] or m[1])
            data = bytes.fromhex(m[3])
            assert len(data) == high - low + 1, f"patch {text!r}: bytes {low}-{high} are {high - low + 1}, not {len(data)}"
            sets.append((low, data))
        elif m := re.fullmatch(r"payload length (\d+)", op):
            length = int(m[1])
        elif m := re.fullmatch(r"last byte xor ([0-9a-f]{2})", op):
            xor = int(m[1], 16)
        elif m := re.fullmatch(r"first (\d+) bytes", op):
            first = int(m[1])
        else:
            raise AssertionError(f"patch {text!r}: operation {op!r} is not in section 8's grammar")
    return Patch(tuple(sets), length, xor, first)


def apply(base: bytes, *patches: Patch) -> bytes:
    """Byte settings, then a payload length, then the CRC (unless a xor or a cut), then the xor and the cut."""
    frame = bytearray(base)
    for patch in patches:
        for offset, data in patch.sets:
            assert offset + len(data) <= len(frame), f"patch writes past the {len(frame)}-byte frame"
            frame[offset:offset + len(data)] = data
    for patch in patches:
        if patch.length is not None:
            payload = bytes(frame[20:-4])[: patch.length].ljust(patch.length, b"\0")
            frame = bytearray(frame[:6] + struct.pack("<H", patch.length) + frame[8:20] + payload + frame[-4:])
    if all(p.xor is None and p.first is None for p in patches):
        frame[-4:] = struct.pack("<I", zlib.crc32(bytes(frame[:-4])))
    for patch in patches:
        if patch.xor is not None:
            frame[-1] ^= patch.xor
    for patch in patches:
        if patch.first is not None:
            frame = frame[: patch.first]
    return bytes(frame)


# -- the document's vectors ------------------------------------------------------------------------------------------

def doc_vectors() -> dict:
    t = table("8.1", "vector")
    return {code(t.col(r, "vector")): (t.col(r, "expect"), bytes.fromhex(code(t.col(r, "hex"))), r) for r in t.rows}


def field_value(frame: transport.Frame, raw: bytes, name: str):
    """What the decoded frame says field ``name`` (as the document spells it) is."""
    m = re.fullmatch(r"(\w+)\[(\d+|[jr])\]", name)
    base, index = (m[1], m[2]) if m else (name, None)
    body = frame.body
    if base == "magic":
        return raw[:2]
    if base == "version":
        return transport.VERSION
    if base in ("type", "segment_id", "seq", "stamp_ns"):
        return getattr(frame, base)
    if base == "length":
        return len(raw) - 24
    if base == "crc":
        return zlib.crc32(raw[:-4])
    if base == "reserved" or (base == "flags" and frame.type == transport.SETPOINT):
        return 0
    if base == "count":
        return body.samples.size
    if base == "n_rejected":
        return len(body.rejected)
    if base == "rejected":
        return body.rejected[int(index)]
    if frame.type == transport.TELEMETRY and base in transport.TELEMETRY_DTYPE.names:
        return body.samples[base][int(index)]
    return getattr(body, base)


def same(expected, got) -> bool:
    if isinstance(got, float | np.floating):
        return np.float32(expected) == np.float32(got)
    return expected == got


def distinctive_frames() -> list:
    """One frame per type whose fields all differ (byte order and offsets show)."""
    rows = np.array([(0.1, 0.2, -0.3, 1.5, 5.0, 55.0), (0.4, 0.5, -0.6, 1.25, -7.0, 20.0),
                     (-0.7, -0.8, 0.9, 0.75, 12.0, 99.5)], transport.TELEMETRY_DTYPE)
    return [
        transport.encode_setpoint(0x0102, 0x03040506, 0x0708090A0B0C0D0E, transport.MODE_XD, 777, -1.25, 3.5),
        transport.encode_telemetry(0x0201, 7, 99, 123456, transport.FLAG_SAFE | transport.FLAG_SETPOINT_REJECTED, 4242,
                                   4000, rows),
        transport.encode_config(0x0301, 5, 6, transport.Config(transport.CONFIG_WRITE, 1234, 1.5, 4000.0, 460.0, 100.0,
                                                               0.25, 30.0, 20.0, 80.0, -2.0, 10.0, 7.0, 2.5, 0.75,
                                                               0.125, 1.0, 12.0)),
        transport.encode_diagnostics(0x0401, 8, 9, transport.Diagnostics(1, 2, 3, 4, 5.5, 6.5, 7.5, 8.5, 9.5,
                                                                         transport.STATE_SAFE, (11, 22, 33))),
    ]
