"""docs/protocol.md stands alone and cannot drift from the code: its tables and vectors, read from the markdown,
checked against transport's public API (the codec, the receiver, the constants, the ACL).

Every failure names the document line and table row that disagrees with the code.
"""

import itertools
import math
import re
import struct
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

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
        transport.encode_setpoint(0x0102, 0x03040506, 0x0708090A0B0C0D0E, transport.MODE_XD, 777, -1.25),
        transport.encode_telemetry(0x0201, 7, 99, 123456, transport.FLAG_SAFE | transport.FLAG_SETPOINT_REJECTED, 4242,
                                   4000, rows),
        transport.encode_config(0x0301, 5, 6, transport.Config(transport.CONFIG_WRITE, 1234, 1.5, 4000.0, 460.0, 100.0,
                                                               0.25, 30.0, 20.0, 80.0, -2.0, 10.0)),
        transport.encode_diagnostics(0x0401, 8, 9, transport.Diagnostics(1, 2, 3, 4, 5.5, 6.5, 7.5, 8.5, 9.5,
                                                                         transport.STATE_SAFE, (11, 22, 33))),
    ]


# -- section 3: the header -------------------------------------------------------------------------------------------

def test_header_table_is_the_codecs_header():
    t = table("3. Frame format", "offset")
    fixed = [r for r in t.rows if t.col(r, "offset").isdigit() and t.col(r, "size").isdigit()]
    fmt, at = "<", 0
    for r in fixed:
        kind, size = t.col(r, "type"), int(t.col(r, "size"))
        assert int(t.col(r, "offset")) == at, f"{r.where(t)}: fields must follow each other, expected offset {at}"
        part = f"{size}s" if kind == "bytes" else INT_TYPES[kind]
        assert struct.calcsize("<" + part) == size, f"{r.where(t)}: a {kind} is not {size} bytes"
        fmt, at = fmt + part, at + size
    raws = distinctive_frames() + [v[2] for v in read_vectors() if v[1] == "ok"]
    for raw in raws:
        frame = transport.decode(raw)
        for r in t.rows:
            name, offset = code(t.col(r, "field")), t.col(r, "offset")
            if name == "payload":
                continue
            offset = offset_of(offset, L=len(raw) - 24)
            kind, size = t.col(r, "type"), int(t.col(r, "size"))
            got = raw[offset:offset + size] if kind == "bytes" else struct.unpack_from("<" + INT_TYPES[kind], raw, offset)[0]
            assert same(field_value(frame, raw, name), got), f"{r.where(t)}: frame {raw.hex()} has {got!r} there"
    magic = next(r for r in t.rows if code(t.col(r, "field")) == "magic")
    stated = re.fullmatch(r'`"(\w\w)"` = `0x(\w\w) 0x(\w\w)`', t.col(magic, "meaning, units"))
    assert stated and stated[1].encode() == bytes.fromhex(stated[2] + stated[3]) == raws[0][:2], magic.where(t)
    version = next(r for r in t.rows if code(t.col(r, "field")) == "version")
    assert t.col(version, "meaning, units") == str(transport.VERSION), version.where(t)
    stated = re.search(r"Python struct of the header: `([^`]+)`", TEXT)[1]
    assert fmt == stated and struct.calcsize(fmt) == 20, f"section 3: the header table gives {fmt}, the prose {stated}"


def test_message_types_and_payload_headings():
    t = table("3. Frame format", "offset")
    row = next(r for r in t.rows if code(t.col(r, "field")) == "type")
    listed = {int(n): name for n, name in re.findall(r"(\d+) (setpoint|telemetry|config|diagnostics)", row.cells[-1])}
    assert listed == transport.MESSAGE_TYPES, f"{row.where(t)}: the codec's types are {transport.MESSAGE_TYPES}"
    headings = re.findall(r"^### 4\.\d (\w+) \(type (\d+), L = ([^,]+), (?:head )?struct `([^`]+)`(?:, sample `([^`]+)`)?\)",
                          TEXT, re.M)
    assert {int(k): name.lower() for name, k, *_ in headings} == transport.MESSAGE_TYPES, f"section 4 headings {headings}"
    for name, _, length, fmt, sample in headings:
        size = struct.calcsize(fmt)
        if length.isdigit():
            assert size == int(length), f"### {name}: struct {fmt} is {size} bytes, not L = {length}"
        else:
            head, per, _ = re.fullmatch(r"(\d+) \+ (\d+) (\w)", length).groups()
            assert size == int(head), f"### {name}: head struct {fmt} is {size} bytes, not {head}"
            if sample:
                assert struct.calcsize(sample) == int(per) == transport.TELEMETRY_DTYPE.itemsize, f"### {name}: sample"


def test_crc_and_frame_sizes_as_stated():
    assert "`0xCBF43926`" in TEXT and zlib.crc32(b"123456789") == 0xCBF43926
    m = re.search(r"Frame sizes: setpoint (\d+) B; telemetry (\d+) \+ (\d+) n B \(n = 1\.\.(\d+)\); config (\d+) B; "
                  r"diagnostics (\d+) \+ (\d+) R B \((\d+) B with\s+R = (\d+)\)", TEXT)
    assert m, "section 3: the frame sizes sentence changed shape"
    sp, t0, tn, tmax, cfg, d0, dr, d11, r11 = map(int, m.groups())
    frames = distinctive_frames()
    assert len(frames[0]) == sp and len(frames[2]) == cfg
    assert len(frames[1]) == t0 + 3 * tn and tmax == transport.MAX_TELEMETRY_SAMPLES
    assert len(frames[3]) == d0 + 3 * dr and d0 + r11 * dr == d11 and r11 == len(transport.REJECT_REASONS)


# -- section 4: payload layouts, ranges, flags, reasons ---------------------------------------------------------------

@pytest.mark.parametrize("section, msg_type", [("4.1", transport.SETPOINT), ("4.2", transport.TELEMETRY),
                                               ("4.3", transport.CONFIG), ("4.4", transport.DIAGNOSTICS)])
def test_payload_layout_tables_are_the_codecs(section, msg_type):
    t = table(section, "frame")
    raws = [f for f in distinctive_frames() if f[3] == msg_type] + [v[2] for v in read_vectors()
                                                                     if v[1] == "ok" and v[2][3] == msg_type]
    at = 20
    for r in t.rows:  # the head and one sample / counter tile the payload
        frame_off, payload_off, size = t.col(r, "frame"), t.col(r, "payload"), t.col(r, "size")
        if payload_off:
            fixed = int(frame_off.split(" + ")[0])
            assert fixed == at and int(payload_off.split(" + ")[0]) == fixed - 20, f"{r.where(t)}: expected {at}"
            assert struct.calcsize("<" + INT_TYPES[t.col(r, "type")]) == int(size), f"{r.where(t)}: size"
            at += int(size)
    for raw in raws:
        frame = transport.decode(raw)
        n = frame.body.samples.size if msg_type == transport.TELEMETRY else (
            len(frame.body.rejected) if msg_type == transport.DIAGNOSTICS else 0)
        assert code(t.rows[-1].cells[t.header.index("field")]) == "crc"
        for r in t.rows:
            name, kind = code(t.col(r, "field")), t.col(r, "type")
            for index in range(max(n, 1)) if re.search(r"\b[jr]\b", t.col(r, "frame")) else [None]:
                offset = offset_of(t.col(r, "frame"), j=index, r=index, n=n, R=n)
                got = struct.unpack_from("<" + INT_TYPES[kind], raw, offset)[0]
                key = name if index is None else re.sub(r"\[[jr]\]$", "", name) + f"[{index}]"
                want = field_value(frame, raw, key)
                assert same(want, got), f"{r.where(t)}: frame {raw.hex()} has {got!r} at {offset}, decoded {want!r}"


def test_value_ranges_are_the_codecs():
    t = table("4.1", "frame")
    value = next(r for r in t.rows if code(t.col(r, "field")) == "value")
    uc = re.search(r"mode 1: [^;]*abs <= ([\d.]+);", value.cells[-1])
    xd = re.search(r"mode 2: [^;]*abs <= (pi)\b", value.cells[-1])
    assert uc and float(uc[1]) == transport.UC_BOUND, f"{value.where(t)}: UC_BOUND is {transport.UC_BOUND}"
    assert xd and transport.ANGLE_BOUND == math.pi, f"{value.where(t)}: ANGLE_BOUND is {transport.ANGLE_BOUND}"
    assert float(np.float32(math.pi)) > math.pi  # "float32(pi) lies above pi and is rejected"
    with pytest.raises(WireError):
        transport.encode_setpoint(0, 1, 0, transport.MODE_XD, 10, math.pi)
    horizon = next(r for r in t.rows if code(t.col(r, "field")) == "horizon_ticks")
    low, high = map(int, re.search(r"(\d+)\.\.(\d+)", horizon.cells[-1]).groups())
    transport.encode_setpoint(0, 1, 0, transport.MODE_UC, high, 0.0)
    for bad in (low - 1, high + 1):
        with pytest.raises(WireError):
            transport.encode_setpoint(0, 1, 0, transport.MODE_UC, bad, 0.0)

    t = table("4.2", "frame")
    count = next(r for r in t.rows if code(t.col(r, "field")) == "count")
    assert re.search(r"n, 1\.\.(\d+)", count.cells[-1])[1] == str(transport.MAX_TELEMETRY_SAMPLES), count.where(t)

    t = table("4.3", "frame")
    floats = [r for r in t.rows if t.col(r, "type") == "f32"]
    assert tuple(code(t.col(r, "field")) for r in floats) == transport.CONFIG_FIELDS, \
        f"section 4.3: the f32 rows must be CONFIG_FIELDS in order, {transport.CONFIG_FIELDS}"
    for r in floats:
        name = code(t.col(r, "field"))
        m = re.search(r"([\[(])(-?[\d.e]+), (-?[\d.e]+)\]", r.cells[-1])
        assert m, f"{r.where(t)}: no [low, high] or (low, high] range"
        stated = (float(m[2]), float(m[3]), m[1] == "[")
        assert stated == transport.CONFIG_BOUNDS[name], f"{r.where(t)}: CONFIG_BOUNDS[{name!r}] is " \
                                                        f"{transport.CONFIG_BOUNDS[name]}"
    watchdog = next(r for r in t.rows if code(t.col(r, "field")) == "watchdog_ms")
    low, high = map(int, re.search(r"(\d+)\.\.(\d+)", watchdog.cells[-1]).groups())
    base = transport.Config(transport.CONFIG_WRITE, high, 1.0, 4000.0, 460.0, 100.0, 0.0, 30.0, 20.0, 80.0, 0.0, 10.0)
    transport.encode_config(0, 0, 0, base)
    for bad in (low - 1, high + 1):
        with pytest.raises(WireError):
            transport.encode_config(0, 0, 0, base._replace(watchdog_ms=bad))


def test_telemetry_flags_table_is_the_codecs():
    t = table("4.2", "bit")
    mask = 0
    for r in t.rows:
        name = t.col(r, "name")
        if not name:
            assert "reserved" in r.cells[-1], r.where(t)
            continue
        value, bit = int(t.col(r, "value")), int(t.col(r, "bit"))
        assert getattr(transport, f"FLAG_{name}", None) == value == 1 << bit, f"{r.where(t)}: transport.FLAG_{name}"
        mask |= value
    rows = np.zeros(1, transport.TELEMETRY_DTYPE)
    transport.encode_telemetry(0, 1, 0, 0, mask, 0, 0, rows)
    with pytest.raises(WireError):
        transport.encode_telemetry(0, 1, 0, 0, (mask << 1) & ~mask, 0, 0, rows)


def test_reject_reasons_in_order():
    t = table("4.4", "r")
    listed = tuple(code(t.col(r, "reason")) for r in t.rows)
    for i, r in enumerate(t.rows):
        assert int(t.col(r, "r")) == i, f"{r.where(t)}: r must count 0, 1, ..."
    assert listed == transport.REJECT_REASONS, f"section 4.4: REJECT_REASONS is {transport.REJECT_REASONS}"
    steps = table("5. Receiver rules", "step")
    for r in steps.rows:
        for reason in re.findall(r"`(\w+)`", steps.col(r, "reason")):
            assert reason in transport.REJECT_REASONS, f"{r.where(steps)}: {reason!r} is no reason"
    order = [code(steps.col(r, "reason")) for r in steps.rows]
    checks = table("9.", "#")
    header = list(dict.fromkeys(checks.col(r, "reason") for r in checks.rows if checks.col(r, "message") == "any"))
    assert order[:6] == header, f"section 5 steps 1-6 {order[:6]} and section 9's header rows {header} disagree"
    receiver = table("9.", "#", 1)
    assert order[8:] == [receiver.col(r, "reason") for r in receiver.rows], "section 5 steps 9-12 and section 9's R rows"


# -- section 8: the vectors -------------------------------------------------------------------------------------------

def test_vector_table_is_vectors_txt_and_each_decodes_as_expected():
    t = table("8.1", "vector")
    listed = [(code(t.col(r, "vector")), t.col(r, "expect"), code(t.col(r, "hex"))) for r in t.rows]
    assert listed == [(n, e, f.hex()) for n, e, f, _ in read_vectors()], "section 8.1 is not transport/vectors.txt"
    for r in t.rows:
        raw = bytes.fromhex(code(t.col(r, "hex")))
        assert len(raw) == int(t.col(r, "bytes")), f"{r.where(t)}: {len(raw)} bytes"
        assert verdict(raw) == t.col(r, "expect"), f"{r.where(t)}: the codec says {verdict(raw)}"


def test_valid_vectors_field_by_field():
    vectors, listed = doc_vectors(), {n: fields for n, _, _, fields in read_vectors()}
    ok = [name for name, (expect, _, _) in vectors.items() if expect == "ok"]
    tables = {code(t.heading): t for t in TABLES if t.heading.startswith("`") and t.header[0] == "offset"}
    assert sorted(tables) == sorted(ok), f"section 8.2 must have one table per valid vector: {ok}"
    aliases = {"segment": "segment_id", "horizon": "horizon_ticks", "reasons": "n_rejected"}
    for name in ok:
        t, raw = tables[name], vectors[name][1]
        assert verdict(raw) == "ok", f"{vectors[name][2].where(table('8.1', 'vector'))}: the codec says {verdict(raw)}"
        frame, at, values = transport.decode(raw), 0, {}
        for r in t.rows:
            offset, data = int(t.col(r, "offset")), bytes.fromhex(code(t.col(r, "bytes (hex)")))
            field, text = code(t.col(r, "field")), t.col(r, "value")
            assert offset == at, f"{r.where(t)}: every byte of the frame is stated, expected offset {at}"
            there = raw[offset:offset + len(data)]
            assert there == data, f"{r.where(t)}: the frame has {there.hex()} there"
            at += len(data)
            want = field_value(frame, raw, field)
            if field == "magic":
                got = text.encode()
            elif text.startswith("0x"):
                got = int(text, 16)
            elif isinstance(want, float | np.floating):
                got = float(text)
                bits = re.search(r"0x([0-9a-f]{8})", t.col(r, "note"))
                assert bits and struct.pack("<I", int(bits[1], 16)) == data, f"{r.where(t)}: the note's bits"
            else:
                got = int(text)
            assert same(got, want), f"{r.where(t)}: the codec decodes {want!r}"
            values[field] = got
        assert at == len(raw), f"section 8.2 `{name}`: the rows end at {at}, the frame at {len(raw)}"
        for key, text in listed[name].items():  # what vectors.txt lists agrees
            key = aliases.get(key) or re.sub(r"^(\w+?)(\d+)$", r"\1[\2]", key)
            assert key in values, f"vectors.txt {name}: {key} is not in section 8.2's table"
            assert same(float(text) if "." in text else int(text), values[key]), f"vectors.txt {name}: {key}={text}"


def test_rejected_vectors_are_their_documented_patches():
    t, vectors = table("8.3", "vector"), doc_vectors()
    rejected = [n for n, (e, _, _) in vectors.items() if e != "ok"]
    names = [code(t.col(r, "vector")) for r in t.rows]
    assert sorted(names) == sorted(rejected), f"section 8.3 must state the patch of every rejected vector: {rejected}"
    for r in t.rows:
        name, base = code(t.col(r, "vector")), code(t.col(r, "base"))
        expect, raw, _ = vectors[name]
        assert vectors[base][0] == "ok", f"{r.where(t)}: the base must be a valid vector"
        patched = apply(vectors[base][1], parse_patch(t.col(r, "patch")))
        assert patched == raw, f"{r.where(t)}: the patch gives {patched.hex()}, the vector is {raw.hex()}"
        assert t.col(r, "expect") == expect == verdict(patched), f"{r.where(t)}: the codec says {verdict(patched)}"


# -- section 9: the checks in order -----------------------------------------------------------------------------------

def test_decoder_checks_in_the_documented_order():
    """Each row's patch fails at that row; two rows' patches on one base fail at the earlier row."""
    t, vectors = table("9.", "#"), doc_vectors()
    ok = {n: raw for n, (e, raw, _) in vectors.items() if e == "ok"}
    rows = [(r, parse_patch(t.col(r, "failing patch"))) for r in t.rows]
    reasons = {t.col(r, "reason") for r, _ in rows}
    assert reasons <= set(transport.REJECT_REASONS) | {"ok"}
    assert set(transport.REJECT_REASONS[:8]) <= reasons, "section 9 lists a check for every reason of steps 1-8"
    for base, raw in ok.items():
        kind = transport.MESSAGE_TYPES[raw[3]]
        mine = [(r, p) for r, p in rows if t.col(r, "base") == "any" or code(t.col(r, "base")) == base]
        for r, _ in mine:
            assert t.col(r, "message") in ("any", kind), f"{r.where(t)}: base {base} is a {kind} frame"
        for r, p in mine:
            got = verdict(apply(raw, p))
            assert got == t.col(r, "reason"), f"{r.where(t)}: on {base} the codec says {got}"
        for (r1, p1), (r2, p2) in itertools.combinations(mine, 2):
            if p1.overlaps(p2, len(raw)):
                continue
            got = verdict(apply(raw, p1, p2))
            assert got == t.col(r1, "reason"), (f"{r1.where(t)} comes before {r2.cells[0]}, but with both patches on "
                                                f"{base} the codec says {got}")
    config = [code(t.col(r, "check")).split()[0] for r in t.rows if t.col(r, "message") == "config"]
    assert config[config.index("watchdog_ms") + 1:] == list(transport.CONFIG_FIELDS), \
        "section 9: the config bounds rows must follow CONFIG_FIELDS"


def test_receiver_checks_in_the_documented_order():
    t = table("9.", "#", 1)
    order = [t.col(r, "reason") for r in t.rows]
    assert sorted(order) == ["mode", "segment", "stale", "type"], f"section 9: the receiver's checks are {order}"

    def mode_check(frame):
        return ("mode", "x_d setpoint on a u_c segment") if frame.body.mode != transport.MODE_UC else None

    def setpoint(segment_id, seq, mode):
        return transport.encode_setpoint(segment_id, seq, 0, mode, 10, 0.5)

    cases = [  # (frame, the checks it fails)
        (transport.config_read_request(2), {"type", "segment", "stale"}),
        (setpoint(4, 41, transport.MODE_XD), {"segment", "mode", "stale"}),
        (setpoint(3, 41, transport.MODE_XD), {"mode", "stale"}),
        (setpoint(3, 42, transport.MODE_XD), {"mode"}),
        (setpoint(3, 41, transport.MODE_UC), {"stale"}),
        (setpoint(4, 42, transport.MODE_UC), {"segment"}),
    ]
    for frame, failing in cases:
        decoder = transport.Decoder(transport.SETPOINT, 3, check=mode_check)
        assert decoder.feed(setpoint(3, 41, transport.MODE_UC)) is not None
        decoder.feed(frame)
        got = [reason for reason, n in decoder.counts.items() if n]
        want = next(reason for reason in order if reason in failing)
        assert got == [want], f"section 9 receiver table ({order}): a frame failing {sorted(failing)} counts as {got}"
        # "a frame refused at R1-R3 does not update it": the next seq is still accepted
        assert decoder.feed(setpoint(3, 42, transport.MODE_UC)) is not None, f"after a {want} rejection"


def test_edge_cases():
    t, vectors = table("9.", "base"), doc_vectors()
    for r in t.rows:
        raw = apply(vectors[code(t.col(r, "base"))][1], parse_patch(t.col(r, "patch")))
        assert verdict(raw) == t.col(r, "verdict"), f"{r.where(t)}: the codec says {verdict(raw)}"


# -- section 7: the ACL -----------------------------------------------------------------------------------------------

def test_acl_table_is_access_control():
    t, acl = table("7. Security", "rule"), transport.access_control()
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert [t.col(r, "rule") for r in t.rows] == list(rules), f"section 7: the ACL's rules are {list(rules)}"
    policy = {s: set(p["rules"]) for p in acl["policies"] for s in p["subjects"]}
    split = lambda cell: [code(v) for v in cell.split(",")]  # noqa: E731
    for r in t.rows:
        rule = rules[t.col(r, "rule")]
        assert rule["id"] in policy[t.col(r, "subject")], f"{r.where(t)}: not in the {t.col(r, 'subject')} policy"
        assert t.col(r, "permission") == rule["permission"], f"{r.where(t)}: permission {rule['permission']}"
        assert split(t.col(r, "flows")) == rule["flows"], f"{r.where(t)}: flows {rule['flows']}"
        assert split(t.col(r, "messages")) == rule["messages"], f"{r.where(t)}: messages {rule['messages']}"
        assert split(t.col(r, "key expressions")) == rule["key_exprs"], f"{r.where(t)}: key_exprs {rule['key_exprs']}"
    assert acl["default_permission"] == "deny" and "default deny" in TEXT
