"""docs/protocol.md stands alone and cannot drift from the code: its tables and vectors, read from the markdown,
checked against transport's public API (the codec, the receiver, the constants, the ACL).

Every failure names the document line and table row that disagrees with the code.
"""

import math
import re
import struct
import zlib

import numpy as np
import pytest

import transport
from tests.protocol_doc import (
    INT_TYPES,
    TEXT,
    code,
    distinctive_frames,
    field_value,
    offset_of,
    read_vectors,
    same,
    table,
)
from transport import WireError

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
    assert tuple(code(t.col(r, "field")) for r in floats) == transport.CONFIG_FLOATS, \
        f"section 4.3: the f32 rows must be CONFIG_FLOATS in order, {transport.CONFIG_FLOATS}"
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
