"""The firmware's COBS framing and UART splitter (``segment/firmware/seg_cobs.c``) against
``segment.embedded._serial``, and the whole codec (``seg_wire.c``, ``seg_cobs.c``) under ASan + UBSan
in a driver executable. The codec's vectors, fuzz and sequence rules: tests/test_firmware_wire.py.
"""

import struct
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import segment.firmware as _firmware
import transport
from segment.embedded import _serial  # the valve board's frames (encode_frame, MAX_ENCODED), beyond the face
from tests.helpers import fuzz_frames, mode_check, random_valid

fw = _firmware.wire

try:
    _firmware.compiler()
except _firmware.FirmwareBuildError as exc:  # pragma: no cover - every CI image has gcc
    pytest.skip(f"no C compiler: {exc}", allow_module_level=True)


# -- COBS and the UART splitter --

def _cobs_cases():
    rng = np.random.default_rng(3)
    nz = lambda n: bytes((rng.integers(1, 256, n)).astype(np.uint8))  # noqa: E731
    cases = [b"", b"\0", b"\0" * 2, b"\0" * 300, b"\x01", b"\xff", b"\x11\x22\x00\x33"]
    for n in (1, 253, 254, 255, 256, 507, 508, 509, 762, 1000):
        cases += [nz(n), nz(n) + b"\0", b"\0" + nz(n), nz(n) + b"\0" + nz(3), nz(n) + b"\0\0"]
    for p_zero in (0.0, 0.003, 0.05, 0.5, 1.0):
        for n in (10, 300, 2000):
            data = rng.integers(1, 256, n).astype(np.uint8)
            data[rng.random(n) < p_zero] = 0
            cases.append(data.tobytes())
    return cases


def test_cobs_matches_serial_and_round_trips():
    for data in _cobs_cases():
        encoded = fw.cobs_encode(data)
        assert encoded == _serial.cobs_encode(data)
        assert b"\0" not in encoded and len(encoded) <= len(data) + len(data) // 254 + 1
        assert fw.cobs_decode(encoded) == data
    # the non-canonical form of a final full run (a trailing empty block) decodes too
    assert fw.cobs_decode(b"\xff" + b"\x01" * 254 + b"\x01") == b"\x01" * 254
    with pytest.raises(ValueError, match="fit"):
        fw.cobs_decode(fw.cobs_encode(b"abcdef"), cap=5)
    assert fw.cobs_decode(fw.cobs_encode(b"abcdef"), cap=6) == b"abcdef"


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(st.binary(max_size=600))
def test_cobs_decoder_agrees_with_serial_on_arbitrary_bytes(data):
    try:
        expect = _serial.cobs_decode(data)
    except _serial.FrameError:
        expect = None
    try:
        got = fw.cobs_decode(data)
    except ValueError:
        got = None
    assert got == expect
    assert fw.cobs_decode(fw.cobs_encode(data)) == data


def test_splitter_overflow_and_empty_chunks():
    s = fw.Splitter(8)
    assert s.feed(b"\0\0abc") == []
    assert s.feed(b"\0") == [b"abc"]
    assert s.feed(b"12345678\0") == [b"12345678"]  # exactly cap bytes is a frame
    assert s.feed(b"123456789\0xy\0") == [b"xy"] and s.overflows == 1
    assert s.feed(b"0123456789" * 5) == [] and s.feed(b"0123456789" * 5) == [] and s.overflows == 2  # one run
    assert s.feed(b"tail\0ok\0") == [b"ok"] and s.overflows == 2 and s.frames == 4


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_splitter_matches_serial_frame_splitter_across_any_chunking(seed):
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(60):
        kind = rng.integers(5)
        if kind == 0:  # a frame as a node sends it
            parts.append(_serial.encode_frame(_serial.FRAME_SENSOR, int(rng.integers(0, 2**32)),
                                              rng.normal(size=int(rng.integers(1, 256)))))
        elif kind == 1:  # a wire v2 frame, COBS-framed
            parts.append(fw.cobs_encode(random_valid(rng)) + b"\0")
        elif kind == 2:  # junk, with or without delimiters
            parts.append(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8).tobytes())
        elif kind == 3:  # an overlong run
            parts.append(rng.integers(1, 256, int(rng.integers(_serial.MAX_ENCODED - 2, 3 * _serial.MAX_ENCODED)),
                                      dtype=np.uint8).tobytes())
        else:
            parts.append(b"\0" * int(rng.integers(1, 3)))
    stream = b"".join(parts)
    cuts = np.sort(rng.integers(0, len(stream), int(rng.integers(0, 80))))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    py, c, c_bytes = _serial.FrameSplitter(), fw.Splitter(_serial.MAX_ENCODED), fw.Splitter(_serial.MAX_ENCODED)
    expect = [f for chunk in chunks for f in py.feed(chunk)]
    assert [f for chunk in chunks for f in c.feed(chunk)] == expect
    assert [f for i in range(len(stream)) for f in c_bytes.feed(stream[i:i + 1])] == expect
    assert c.overflows == c_bytes.overflows == py.overflows
    assert c.frames == len(expect)


# -- the whole codec under ASan + UBSan --

DRIVER = r"""
/* Decodes a file of frames (u32 LE length, bytes) with every entry point of seg_wire and seg_cobs;
 * prints the verdict counts. Each frame is copied into a buffer of exactly its size, so ASan sees
 * any read past its end. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "seg_cobs.h"
#include "seg_wire.h"

static int fail(const char *what, unsigned long k) {
    fprintf(stderr, "frame %lu: %s\n", k, what);
    return 1;
}

static size_t reencode(const uint8_t *f, size_t n, const seg_msg_t *m, uint8_t *out, size_t cap) {
    switch (f[3]) {
    case SEG_SETPOINT:
        return seg_encode_setpoint(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.setpoint);
    case SEG_TELEMETRY:
        return seg_encode_telemetry(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.telemetry,
                                    m->samples);
    case SEG_CONFIG:
        return seg_encode_config(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns, &m->body.config);
    default:
        (void)n;
        return seg_encode_diagnostics(out, cap, m->hdr.segment_id, m->hdr.seq, m->hdr.stamp_ns,
                                      &m->body.diagnostics, m->rejected);
    }
}

int main(int argc, char **argv) {
    FILE *fp;
    long size;
    uint8_t *all, *split_buf;
    size_t pos = 0, total;
    unsigned long k = 0;
    unsigned r;
    seg_counters_t counters;
    seg_rx_t rx;
    seg_splitter_t splitter;
    seg_sample_t *samples = malloc(sizeof(seg_sample_t) * SEG_MAX_TELEMETRY_SAMPLES);
    uint32_t *rejected = malloc(sizeof(uint32_t) * SEG_MAX_DIAGNOSTICS_COUNTERS);
    seg_sample_t few[3];
    uint32_t few_rejected[2];
    const size_t split_cap = SEG_COBS_MAX_ENCODED(65559u);
    if (argc != 2 || (fp = fopen(argv[1], "rb")) == NULL) return 2;
    fseek(fp, 0, SEEK_END);
    size = ftell(fp);
    fseek(fp, 0, SEEK_SET);
    total = (size_t)size;
    all = malloc(total);
    split_buf = malloc(split_cap);
    if (all == NULL || split_buf == NULL || samples == NULL || rejected == NULL) return 2;
    if (fread(all, 1, total, fp) != total) return 2;
    fclose(fp);
    memset(&counters, 0, sizeof counters);
    seg_rx_init(&rx, SEG_SETPOINT, 3, SEG_MODE_UC, 1);
    seg_splitter_init(&splitter, split_buf, split_cap);
    while (pos + 4u <= total) {
        size_t n = (size_t)all[pos] | ((size_t)all[pos + 1] << 8) | ((size_t)all[pos + 2] << 16) |
                   ((size_t)all[pos + 3] << 24);
        uint8_t *f, *enc, *dec, *again;
        size_t m, got = 0, used, done;
        seg_msg_t msg, small;
        seg_reason_t verdict;
        const uint8_t *piece;
        size_t piece_len;
        int seen = 0;
        pos += 4u;
        if (n > total - pos) return fail("truncated file", k);
        f = n ? malloc(n) : NULL;
        if (n) memcpy(f, all + pos, n);
        pos += n;
        memset(&msg, 0, sizeof msg);
        msg.samples = samples;
        msg.samples_cap = SEG_MAX_TELEMETRY_SAMPLES;
        msg.rejected = rejected;
        msg.rejected_cap = SEG_MAX_DIAGNOSTICS_COUNTERS;
        memset(&small, 0, sizeof small);
        small.samples = few;
        small.samples_cap = 3;
        small.rejected = few_rejected;
        small.rejected_cap = 2;
        verdict = seg_decode(f, n, &msg, &counters);
        if (seg_decode(f, n, &small, NULL) != verdict || seg_decode(f, n, NULL, NULL) != verdict)
            return fail("verdict depends on the storage", k);
        (void)seg_rx_feed(&rx, f, n, (k & 1u) ? NULL : &small);
        if (verdict == SEG_OK) {
            again = malloc(n);
            if (reencode(f, n, &msg, again, n) != n || memcmp(again, f, n) != 0) return fail("re-encoding differs", k);
            if (reencode(f, n, &msg, again, n - 1u) != 0) return fail("encoded into a buffer too small", k);
            free(again);
        }
        /* COBS round trip, exact-size buffers, and in place */
        enc = malloc(SEG_COBS_MAX_ENCODED(n));
        m = seg_cobs_encode(f, n, enc, SEG_COBS_MAX_ENCODED(n));
        if (m == 0 || memchr(enc, 0, m) != NULL) return fail("COBS encode", k);
        if (seg_cobs_encode(f, n, enc, m - 1u) != 0) return fail("COBS encoded into a buffer too small", k);
        m = seg_cobs_encode(f, n, enc, m);
        dec = n ? malloc(n) : NULL;
        if (seg_cobs_decode(enc, m, dec, n, &got) != SEG_COBS_OK || got != n || (n && memcmp(dec, f, n) != 0))
            return fail("COBS decode", k);
        if (seg_cobs_decode(enc, m, enc, m, &got) != SEG_COBS_OK || got != n || (n && memcmp(enc, f, n) != 0))
            return fail("COBS decode in place", k);
        if (n) (void)seg_cobs_decode(f, n, dec, n - 1u, &got); /* the raw bytes as COBS: any status */
        (void)seg_cobs_decode(f, n, NULL, 0, &got);
        /* the splitter, fed the encoded frame and a delimiter in 7-byte pieces */
        m = seg_cobs_encode(f, n, enc, SEG_COBS_MAX_ENCODED(n));
        enc = realloc(enc, m + 1u);
        enc[m] = 0u;
        for (done = 0; done < m + 1u; done += used) {
            size_t len = (m + 1u - done) < 7u ? (m + 1u - done) : 7u;
            used = seg_splitter_feed(&splitter, enc + done, len, &piece, &piece_len);
            if (piece != NULL) {
                seen++;
                if (piece_len != m || memcmp(piece, enc, m) != 0) return fail("splitter frame", k);
            }
        }
        if (seen != 1) return fail("splitter count", k);
        free(f);
        free(enc);
        free(dec);
        k++;
    }
    printf("ok %lu\n", (unsigned long)counters.accepted);
    for (r = 0; r < SEG_N_REASONS; r++) printf("%s %lu\n", seg_reason_name((int)r + 1), (unsigned long)counters.rejected[r]);
    printf("rx_ok %lu\n", (unsigned long)rx.counters.accepted);
    for (r = 0; r < SEG_N_REASONS; r++) {
        printf("rx_%s %lu\n", seg_reason_name((int)r + 1), (unsigned long)rx.counters.rejected[r]);
    }
    free(all);
    free(split_buf);
    free(samples);
    free(rejected);
    return 0;
}
"""


def test_codec_under_address_and_undefined_behaviour_sanitizers(tmp_path):
    driver = tmp_path / "seg_wire_driver.c"
    driver.write_text(DRIVER)
    exe = _firmware.build(["seg_wire.c", "seg_cobs.c", str(driver)], "seg_wire_driver", shared=False, sanitize=True)
    frames = fuzz_frames(11, 15_000) + [b"", b"T", b"TN\x02", bytes(24), transport.encode_telemetry(
        3, 1, 1, 0, 0, 0, 0, np.zeros(1000, transport.TELEMETRY_DTYPE))]
    data = tmp_path / "frames.bin"
    data.write_bytes(b"".join(struct.pack("<I", len(f)) + f for f in frames))
    run = subprocess.run([str(exe), str(data)], capture_output=True, text=True, timeout=120,
                         env={"ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert run.returncode == 0, run.stderr
    assert "runtime error" not in run.stderr and "Sanitizer" not in run.stderr, run.stderr
    counts = {name: int(n) for name, n in (line.split() for line in run.stdout.splitlines())}
    decoder = transport.Decoder(sequenced=False)
    rx = transport.Decoder(transport.SETPOINT, 3, check=mode_check(transport.MODE_UC))
    for f in frames:
        decoder.feed(f)
        rx.feed(f)
    assert counts == {"ok": decoder.accepted, **decoder.counts, "rx_ok": rx.accepted,
                      **{f"rx_{k}": v for k, v in rx.counts.items()}}
