"""docs/protocol.md, sections 7-9, held to the code: the vectors (field by field, the rejected ones as
their documented patches), the checks in the documented order, the edge cases and the ACL table."""

import itertools
import re
import struct

import numpy as np

import transport
from tests.protocol_doc import (
    TABLES,
    TEXT,
    apply,
    code,
    doc_vectors,
    field_value,
    parse_patch,
    read_vectors,
    same,
    table,
    verdict,
)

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
    bounds = config[config.index("watchdog_ms") + 1:]
    assert bounds == [*transport.CONFIG_FLOATS, "split"], \
        "section 9: the config bounds rows must follow CONFIG_FLOATS, then split's 0 or 1"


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
    """The table is the list for users ``coordinator`` and ``segment-3`` (``<user>``, ``<id>``
    filled in); and a user of several ids gets one key expression per id for each ``<id>``."""
    t = table("7. Security", "rule")
    for users, ids in (([transport.COORDINATOR_USER, "segment-3"], [3]),
                       ([transport.COORDINATOR_USER, "segment-2-3"], [2, 3])):
        user = users[1]
        acl = transport.access_control(users)
        rules = {rule["id"]: rule for rule in acl["rules"]}
        named = [code(t.col(r, "rule")).replace("<user>", user) for r in t.rows]
        assert named == list(rules), f"section 7: the ACL's rules for {users} are {list(rules)}"
        policy = {s: set(p["rules"]) for p in acl["policies"] for s in p["subjects"]}
        split = lambda cell: [code(v) for v in cell.split(",")]  # noqa: E731
        for r, rule_id in zip(t.rows, named):
            rule = rules[rule_id]
            subject = {"<user>": user, "every segment user": user}.get(t.col(r, "subject"), t.col(r, "subject"))
            assert rule_id in policy[subject], f"{r.where(t)}: not in the {subject} policy"
            assert t.col(r, "permission") == rule["permission"], f"{r.where(t)}: permission {rule['permission']}"
            assert split(t.col(r, "flows")) == rule["flows"], f"{r.where(t)}: flows {rule['flows']}"
            assert split(t.col(r, "messages")) == rule["messages"], f"{r.where(t)}: messages {rule['messages']}"
            keys = [k.replace("<id>", str(i)) for k in split(t.col(r, "key expressions"))
                    for i in (ids if "<id>" in k else [None])]
            assert keys == rule["key_exprs"], f"{r.where(t)}: key_exprs {rule['key_exprs']} for {users}"
    assert acl["default_permission"] == "deny" and "default deny" in TEXT
