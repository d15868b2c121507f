"""SerialHardware against a board played by the test on the master side of a pty, and the frame codec."""

import errno
import os
import select
import struct
import threading
import time
import tty

import numpy as np
import pytest

from segment.embedded import HardwareAdapter
from segment.embedded._serial import (
    FRAME_DUTY,
    FRAME_SAFE,
    FRAME_SENSOR,
    MAX_ENCODED,
    FrameError,
    FrameSplitter,
    SerialHardware,
    cobs_decode,
    cobs_encode,
    crc16_ccitt,
    decode_frame,
    encode_frame,
)

DEADLINE_S = 1.0  # generous upper bound; the polls below return as soon as the condition holds


class Board:
    """The board side: the master fd of a pty, written and read directly."""

    def __init__(self, master: int):
        self.fd = master
        self.splitter = FrameSplitter()
        self.frames: list[bytes] = []

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def sensor(self, tick: int, angles) -> None:
        self.send(encode_frame(FRAME_SENSOR, tick, angles))

    def drain(self, timeout: float = 0.0) -> None:
        """Read what the host has written, waiting at most ``timeout`` [s] for the first byte."""
        while select.select([self.fd], [], [], timeout)[0]:
            self.frames += self.splitter.feed(os.read(self.fd, 65536))
            timeout = 0.0

    def receive(self, count: int = 1) -> list[tuple[int, int, np.ndarray]]:
        """The next ``count`` frames from the host, decoded."""
        deadline = time.monotonic() + DEADLINE_S
        while len(self.frames) < count and time.monotonic() < deadline:
            self.drain(timeout=deadline - time.monotonic())
        assert len(self.frames) >= count, f"board got {len(self.frames)} of {count} frames"
        taken, self.frames = self.frames[:count], self.frames[count:]
        return [decode_frame(f) for f in taken]


def poll(condition, what: str):
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.0005)


def read_fresh(hw: SerialHardware, tick: int, reading_tick: int | None = None) -> np.ndarray:
    """Poll read_sensor until the board's reply of ``reading_tick`` (default ``tick``) has arrived; its value at ``tick``."""
    expected = tick if reading_tick is None else reading_tick
    poll(lambda: (hw.read_sensor(tick), hw.reading_tick)[1] == expected, f"the reading of tick {expected}")
    return hw.read_sensor(tick)


def wait_errors(hw: SerialHardware, total: int) -> None:
    poll(lambda: (hw.read_sensor(0), sum(hw.errors.values()))[1] >= total, f"{total} counted errors")


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    fds = {"master": master, "slave": slave}
    # the slave fd stays open, so the master never reads EIO when the host closes its side
    yield fds, os.ttyname(slave)
    for fd in fds.values():
        if fd is not None:
            os.close(fd)


@pytest.fixture
def rig(pty_pair):
    fds, path = pty_pair
    hw = SerialHardware(path, 2)
    yield hw, Board(fds["master"])
    hw.close()


# --- codec -------------------------------------------------------------------------------------


COBS_CASES = [b"", b"\x00", b"\x00\x00", b"\x11\x22\x00\x33", b"\x11\x00\x00\x00", bytes(range(1, 255)),
              bytes(range(256)), b"\x01" * 253, b"\x01" * 254, b"\x01" * 255, b"\x01" * 508, b"\x01" * 509,
              b"\x01" * 254 + b"\x00", b"\x00" * 300, bytes(np.random.default_rng(0).integers(0, 4, 3000, dtype=np.uint8))]


@pytest.mark.parametrize("data", COBS_CASES, ids=range(len(COBS_CASES)))
def test_cobs_round_trip(data):
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(data) < len(encoded) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(encoded) == data


@pytest.mark.parametrize("data, encoded", [  # the examples of the COBS article (Wikipedia)
    ("00", "01 01"), ("00 00", "01 01 01"), ("00 11 00", "01 02 11 01"), ("11 22 00 33", "03 11 22 02 33"),
    ("11 22 33 44", "05 11 22 33 44"), ("11 00 00 00", "02 11 01 01 01"),
    (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
    (bytes(range(0, 255)).hex(), "01 ff" + bytes(range(1, 255)).hex()),
    (bytes(range(1, 256)).hex(), "ff" + bytes(range(1, 255)).hex() + "02 ff"),
    (bytes(range(2, 256)).hex() + "00", "ff" + bytes(range(2, 256)).hex() + "01 01"),
    (bytes(range(3, 256)).hex() + "00 01", "fe" + bytes(range(3, 256)).hex() + "02 01"),
])
def test_cobs_known_vectors(data, encoded):
    data, encoded = bytes.fromhex(data), bytes.fromhex(encoded)
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


def test_cobs_decoder_accepts_the_trailing_empty_block_after_a_full_run():
    assert cobs_decode(b"\xff" + b"\x01" * 254 + b"\x01") == b"\x01" * 254


@pytest.mark.parametrize("encoded", [b"\x00", b"\x03\x11", b"\x03\x11\x00", b"\x02\x11\x05\x22"])
def test_cobs_decode_rejects_invalid_input(encoded):
    with pytest.raises(FrameError, match="cobs") as info:
        cobs_decode(encoded)
    assert info.value.reason == "cobs"


def test_crc_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_frame_bytes_match_the_documented_example():
    frame = encode_frame(FRAME_DUTY, 0x01020304, [50, 12.34])
    assert frame == bytes.fromhex("0d 01 04 03 02 01 02 88 13 d2 04 2f ca 00")
    assert cobs_decode(frame[:-1]) == bytes.fromhex("01 04 03 02 01 02 88 13 d2 04 2f ca")


@pytest.mark.parametrize("kind, values", [(FRAME_DUTY, [0.0, 12.34, 50.0, 100.0]), (FRAME_DUTY, [33.0] * 255),
                                          (FRAME_SENSOR, [0.0, -1.25, 3.5e-3]), (FRAME_SAFE, [])])
def test_frame_round_trip(kind, values):
    for tick in (0, 1, 2**32 - 1):
        got_kind, got_tick, got = decode_frame(encode_frame(kind, tick, values))
        assert (got_kind, got_tick) == (kind, tick)
        np.testing.assert_allclose(got, np.asarray(values, np.float32), rtol=1e-6)


def test_decode_frame_accepts_the_frame_without_its_delimiter():
    assert decode_frame(encode_frame(FRAME_SAFE, 9)[:-1])[1] == 9


def frame_from_body(body: bytes, crc_offset: int = 0) -> bytes:
    """A frame with an arbitrary body, so the decoder's checks past the CRC can be reached."""
    return cobs_encode(body + struct.pack("<H", (crc16_ccitt(body) + crc_offset) & 0xFFFF)) + b"\x00"


def sensor_body(tick: int, angles, n: int | None = None) -> bytes:
    angles = np.asarray(angles, "<f4")
    return struct.pack("<BIB", FRAME_SENSOR, tick, len(angles) if n is None else n) + angles.tobytes()


BAD_FRAMES = {
    "cobs": b"\x05\x01\x02\x00",
    "short": frame_from_body(b"\x02\x00\x00"),
    "crc": frame_from_body(sensor_body(3, [0.1, 0.2]), crc_offset=1),
    "type": frame_from_body(b"\x07" + sensor_body(3, [0.1, 0.2])[1:]),
    "count": frame_from_body(struct.pack("<BIB", FRAME_SAFE, 3, 1)),
    "length": frame_from_body(sensor_body(3, [0.1, 0.2], n=3)),
    "range": frame_from_body(struct.pack("<BIBHH", FRAME_DUTY, 3, 2, 5000, 10001)),
    "nonfinite": frame_from_body(sensor_body(3, [0.1, np.nan])),
}


@pytest.mark.parametrize("reason", BAD_FRAMES)
def test_decode_frame_names_the_failed_check(reason):
    with pytest.raises(ValueError, match=reason) as info:
        decode_frame(BAD_FRAMES[reason])
    assert isinstance(info.value, FrameError) and info.value.reason == reason


@pytest.mark.parametrize("kind, tick, values", [
    (9, 0, [1.0]), (FRAME_DUTY, -1, [1.0]), (FRAME_DUTY, 2**32, [1.0]), (FRAME_DUTY, 0, [100.01]),
    (FRAME_DUTY, 0, [-0.1]), (FRAME_DUTY, 0, []), (FRAME_DUTY, 0, [1.0] * 256), (FRAME_DUTY, 0, [[1.0]]),
    (FRAME_SENSOR, 0, [np.nan]), (FRAME_SENSOR, 0, [1e39]), (FRAME_SAFE, 0, [50.0]),
])
def test_encode_frame_rejects_what_the_wire_cannot_carry(kind, tick, values):
    with pytest.raises(ValueError):
        encode_frame(kind, tick, values)


def test_splitter_reassembles_a_stream_cut_anywhere():
    frames = [encode_frame(FRAME_SENSOR, t, [0.5 * t, -t]) for t in range(3)]
    stream = b"\x00" + b"".join(frames)
    for cut in range(len(stream) + 1):
        splitter = FrameSplitter()
        chunks = splitter.feed(stream[:cut]) + splitter.feed(stream[cut:])
        assert [decode_frame(c)[1] for c in chunks] == [0, 1, 2]


def test_splitter_drops_an_overlong_run_once_and_resyncs():
    splitter = FrameSplitter()
    assert splitter.feed(b"\x01" * (MAX_ENCODED + 1)) == []
    assert splitter.feed(b"\x01" * (3 * MAX_ENCODED)) == []  # still the same run of junk
    good = encode_frame(FRAME_SAFE, 4)
    assert splitter.feed(b"\x01\x02\x00" + good) == [good[:-1]]
    assert splitter.overflows == 1


# --- SerialHardware over a pty --------------------------------------------------------------------


def test_is_a_hardware_adapter(rig):
    hw, _ = rig
    assert isinstance(hw, HardwareAdapter)
    assert hw.n_segments == 2


def test_duty_reaches_the_board_clamped(rig):
    hw, board = rig
    hw.write_duty(7, np.array([0.0, 50.0]))
    hw.write_duty(8, np.array([-5.0, 250.0]))
    hw.write_duty(9, np.array([33.333, np.nan]))
    (k1, t1, d1), (k2, t2, d2), (k3, t3, d3) = board.receive(3)
    assert (k1, t1, k2, t2, k3, t3) == (FRAME_DUTY, 7, FRAME_DUTY, 8, FRAME_DUTY, 9)
    np.testing.assert_array_equal(d1, [0.0, 50.0])
    np.testing.assert_array_equal(d2, [0.0, 100.0])
    np.testing.assert_array_equal(d3, [33.33, 50.0])  # 0.01 % resolution; NaN goes to the safe 50 %
    assert hw.errors == {}


def test_duty_of_the_wrong_shape_is_rejected(rig):
    hw, _ = rig
    for duty in (np.zeros(3), np.zeros((2, 1)), 50.0):
        with pytest.raises(ValueError, match=r"shape \(2,\)"):
            hw.write_duty(0, duty)


def test_board_reply_is_read(rig):
    hw, board = rig
    assert np.isnan(hw.read_sensor(0)).all()  # nothing received yet
    assert hw.reading_tick is None
    board.sensor(7, [0.1, -0.2])
    x = read_fresh(hw, 8, 7)
    assert hw.reading_tick == 7
    assert x.shape == (2,) and x.dtype == np.float64
    np.testing.assert_array_equal(x, np.float32([0.1, -0.2]))
    board.send(encode_frame(FRAME_SENSOR, 8, [0.3, 0.4]) + encode_frame(FRAME_SENSOR, 9, [0.5, 0.6]))
    np.testing.assert_array_equal(read_fresh(hw, 10, 9), np.float32([0.5, 0.6]))  # both in one read: the newest wins


def test_stale_reading_reads_nan(rig):
    hw, board = rig
    board.sensor(100, [0.1, 0.2])
    read_fresh(hw, 100)
    stale = hw.stale_reads
    assert np.isfinite(hw.read_sensor(105)).all()  # max_age_ticks = 5
    assert np.isnan(hw.read_sensor(106)).all()
    assert np.isnan(hw.read_sensor(99)).all()  # a reading from the future is not trusted either
    assert hw.stale_reads == stale + 2 and hw.errors == {}


def test_tick_wraps_at_32_bits(rig):
    hw, board = rig
    hw.write_duty(2**32 + 3, np.array([10.0, 20.0]))
    assert board.receive()[0][1] == 3
    board.sensor(2**32 - 1, [0.1, 0.2])
    assert np.isfinite(read_fresh(hw, 2**32 + 1, 2**32 - 1)).all()  # age 2 across the wrap


def test_bad_frames_are_counted_and_keep_the_last_good_reading(rig):
    hw, board = rig
    board.sensor(10, [0.1, 0.2])
    good = read_fresh(hw, 10)
    truncated = encode_frame(FRAME_SENSOR, 11, [0.3, 0.4])[:-4] + b"\x00"
    board.send(b"\x17\x42garbage\xff\x00" + BAD_FRAMES["crc"] + truncated + BAD_FRAMES["nonfinite"]
               + encode_frame(FRAME_SENSOR, 11, [0.3, 0.4, 0.5])  # three segments, the host has two
               + encode_frame(FRAME_DUTY, 11, [50.0, 50.0]))  # the host's own kind, e.g. an echo
    wait_errors(hw, 6)
    assert hw.errors == {"cobs": 2, "crc": 1, "nonfinite": 1, "count": 1, "unexpected": 1}
    np.testing.assert_array_equal(hw.read_sensor(11), good)
    board.sensor(12, [0.7, 0.8])  # and the line resynchronises
    np.testing.assert_array_equal(read_fresh(hw, 12), np.float32([0.7, 0.8]))


def test_overlong_junk_is_one_overflow(rig):
    hw, board = rig
    board.send(b"\x01" * (2 * MAX_ENCODED) + b"\x00" + encode_frame(FRAME_SENSOR, 5, [0.1, 0.2]))
    np.testing.assert_array_equal(read_fresh(hw, 5), np.float32([0.1, 0.2]))
    assert hw.errors == {"overflow": 1}


def test_frame_split_across_reads(rig):
    hw, board = rig
    frame = encode_frame(FRAME_SENSOR, 20, [1.5, -1.5])
    board.send(frame[:5])
    poll(lambda: np.isnan(hw.read_sensor(20)).all() and hw.bytes_received == 5, "the first half to be read")
    board.send(frame[5:])
    np.testing.assert_array_equal(read_fresh(hw, 20), [1.5, -1.5])
    assert hw.errors == {}


def test_safe_state_sends_safe(rig):
    hw, board = rig
    hw.write_duty(41, np.array([80.0, 20.0]))
    hw.safe_state()
    (_, _, _), (kind, tick, values) = board.receive(2)
    assert (kind, tick, values.size) == (FRAME_SAFE, 41, 0)


def test_close_sends_safe_once_and_is_idempotent(pty_pair):
    fds, path = pty_pair
    board = Board(fds["master"])
    with SerialHardware(path, 3) as hw:
        hw.write_duty(5, np.full(3, 70.0))
    hw.close()
    hw.close()
    frames = board.receive(2)
    assert [(k, t) for k, t, _ in frames] == [(FRAME_DUTY, 5), (FRAME_SAFE, 5)]
    board.drain(timeout=0.02)
    assert board.frames == []  # the second and third close sent nothing
    assert np.isnan(hw.read_sensor(5)).all()  # and a closed adapter neither raises nor reads
    hw.write_duty(6, np.full(3, 50.0))
    assert hw.errors == {"closed": 1}


def test_port_is_opened_exclusively(rig, pty_pair):
    _, path = pty_pair
    with pytest.raises(OSError, match=path):
        SerialHardware(path, 2)


def test_missing_port_names_the_port(tmp_path):
    port = str(tmp_path / "ttyNOPE0")
    with pytest.raises(OSError, match=f"cannot open serial port '{port}'") as info:
        SerialHardware(port, 2)
    assert info.value.errno == errno.ENOENT


@pytest.mark.parametrize("kwargs, name", [
    ({"port": ""}, "port"), ({"port": None}, "port"), ({"n_segments": 0}, "n_segments"),
    ({"n_segments": 256}, "n_segments"), ({"n_segments": 2.0}, "n_segments"), ({"n_segments": True}, "n_segments"),
    ({"baudrate": 0}, "baudrate"), ({"max_age_ticks": -1}, "max_age_ticks"),
])
def test_bad_arguments_raise_before_opening(tmp_path, kwargs, name):
    args = {"port": str(tmp_path / "ttyNOPE0"), "n_segments": 2} | kwargs  # an OSError would mean the check came late
    with pytest.raises(ValueError, match=name):
        SerialHardware(**args)


def test_stalled_line_is_counted_then_resynchronised(rig):
    hw, board = rig
    for tick in range(100_000):  # nobody reads the master: the pty's buffer fills
        hw.write_duty(tick, np.array([10.0, 20.0]))
        if hw.errors:
            break
    assert hw.errors == {"write": 1}
    board.drain()  # the board catches up, left holding the part of the frame that did get out
    board.frames.clear()
    hw.write_duty(tick + 1, np.array([30.0, 40.0]))
    poll(lambda: board.drain() or board.frames, "the next frame")
    *junk, last = board.frames
    assert len(junk) <= 1  # the truncated frame, cut off by the delimiter sent ahead of the next one
    for chunk in junk:
        with pytest.raises(FrameError):
            decode_frame(chunk)
    kind, last_tick, duty = decode_frame(last)
    assert (kind, last_tick) == (FRAME_DUTY, tick + 1)
    np.testing.assert_array_equal(duty, [30.0, 40.0])


def test_lost_board_reads_nan_and_counts(pty_pair):
    fds, path = pty_pair
    hw = SerialHardware(path, 2)
    os.close(fds.pop("slave"))
    os.close(fds.pop("master"))  # the board is gone: the host's side now reads EIO
    x = hw.read_sensor(0)
    hw.write_duty(0, np.array([50.0, 50.0]))
    hw.close()
    assert np.isnan(x).all()
    assert hw.errors.get("read", 0) >= 1 and hw.errors.get("write", 0) >= 1


def test_closed_loop_with_a_board_thread(pty_pair):
    """The board echoes each DUTY as a SENSOR reply (angle = duty / 100 rad), as firmware would."""
    fds, path = pty_pair
    board, stop = Board(fds["master"]), threading.Event()

    def firmware():
        while not stop.is_set():
            board.drain(timeout=0.01)
            for chunk in board.frames:
                kind, tick, values = decode_frame(chunk)
                if kind == FRAME_DUTY:
                    board.sensor(tick, values / 100.0)
            board.frames.clear()

    thread = threading.Thread(target=firmware, daemon=True)
    thread.start()
    try:
        with SerialHardware(path, 4) as hw:
            assert np.isnan(hw.read_sensor(0)).all()
            for tick in range(50):
                duty = np.array([tick, 2 * tick, 100 - tick, 50.0])
                hw.write_duty(tick, duty)
                np.testing.assert_allclose(read_fresh(hw, tick + 1, tick), duty / 100.0, rtol=1e-6)
            assert hw.errors == {}
    finally:
        stop.set()
        thread.join(timeout=DEADLINE_S)
    assert not thread.is_alive()
