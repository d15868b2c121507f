/* seg_wire: the tentacle deploy protocol, wire format v3 (docs/protocol.md), for segment MCUs.
 *
 * C99, freestanding-friendly: no heap, no OS calls, no global mutable state (one const 16-entry
 * CRC table), every multi-byte field (de)serialized byte by byte in little-endian order, so it runs
 * on big-endian cores and on cores that fault on unaligned access; buffers are never cast to
 * structs. Assumes `float` is IEEE 754 binary32 with the byte order of uint32_t (every MCU with an
 * FPU or a soft-float ABI does). No floating-point arithmetic: finiteness and range checks work on
 * the bit patterns, so verdicts do not depend on an FPU's flush-to-zero mode and a core without an
 * FPU links no soft-float routine. The reference is transport/_wire.py: seg_decode() applies the
 * same checks in the same order, so both give the same verdict for any byte string.
 *
 * Reason codes: SEG_OK = 0, then 1 + the index in transport.REJECT_REASONS (short, magic, version,
 * type, length, crc, non_finite, out_of_range, stale, segment, mode). seg_counters_t.rejected[r - 1]
 * counts reason r, so that array is, as is, the R = 11 counters of a diagnostics frame.
 *
 * Encoders write a whole frame (header, payload, CRC) and return its length, or 0 when the buffer is
 * too small or a field is one a receiver would reject (non-finite, out of range, unknown mode, op,
 * flag or state): senders never emit what a receiver drops. They check by running the decoder's own
 * payload checks on the bytes they wrote.
 */
#ifndef SEG_WIRE_H
#define SEG_WIRE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SEG_MAGIC0 0x54u /* 'T' */
#define SEG_MAGIC1 0x4Eu /* 'N' */
#define SEG_VERSION 3u
#define SEG_HEADER_SIZE 20u
#define SEG_CRC_SIZE 4u
#define SEG_FRAME_OVERHEAD 24u /* header + CRC; a frame is SEG_FRAME_OVERHEAD + L bytes */

/* Message types (header byte 3). */
#define SEG_SETPOINT 1u
#define SEG_TELEMETRY 2u
#define SEG_CONFIG 3u
#define SEG_DIAGNOSTICS 4u

/* Setpoint modes, config ops, diagnostics states. */
#define SEG_MODE_UC 1u
#define SEG_MODE_XD 2u
#define SEG_CONFIG_READ 1u
#define SEG_CONFIG_WRITE 2u
#define SEG_CONFIG_APPLIED 3u
#define SEG_STATE_WAITING 0u
#define SEG_STATE_RUNNING 1u
#define SEG_STATE_SAFE 2u

/* Telemetry flags (u16). */
#define SEG_FLAG_SAFE 1u
#define SEG_FLAG_WATCHDOG_TRIPPED 2u
#define SEG_FLAG_SENSOR_FAULT 4u
#define SEG_FLAG_SETPOINT_REJECTED 8u
#define SEG_TELEMETRY_FLAGS 15u

#define SEG_MAX_TELEMETRY_SAMPLES 1000u
#define SEG_MAX_HORIZON_TICKS 1000u

/* Payload sizes L and whole-frame sizes. */
#define SEG_SETPOINT_PAYLOAD 12u
#define SEG_TELEMETRY_HEAD 16u
#define SEG_TELEMETRY_SAMPLE 24u
#define SEG_CONFIG_PAYLOAD 68u
#define SEG_DIAGNOSTICS_HEAD 40u
#define SEG_SETPOINT_FRAME_SIZE 36u
#define SEG_CONFIG_FRAME_SIZE 92u
#define SEG_TELEMETRY_FRAME_SIZE(n) (40u + 24u * (n))  /* n = 1..1000 samples */
#define SEG_DIAGNOSTICS_FRAME_SIZE(r) (64u + 4u * (r)) /* r counters (108 B with r = 11) */
#define SEG_MAX_DIAGNOSTICS_COUNTERS 16373u            /* L = 40 + 4 r fits its u16 */

/* Verdicts: 0 ok, else 1 + index in transport.REJECT_REASONS. */
typedef enum {
    SEG_OK = 0,
    SEG_E_SHORT = 1,         /* fewer than 24 bytes */
    SEG_E_MAGIC = 2,         /* bytes 0-1 are not "TN" */
    SEG_E_VERSION = 3,       /* byte 2 is not 3 ("version") */
    SEG_E_TYPE = 4,          /* unknown message type, or not the one the receiver wants */
    SEG_E_LENGTH = 5,        /* frame length != 24 + L, or L inconsistent with the payload's counts */
    SEG_E_CRC = 6,           /* CRC-32 mismatch */
    SEG_E_NON_FINITE = 7,    /* a float that must be finite is NaN or +/-inf */
    SEG_E_OUT_OF_RANGE = 8,  /* reserved/flag bits set, unknown mode/op/state, a count or value out of range */
    SEG_E_STALE = 9,         /* sequenced receiver: seq does not come after the last accepted one */
    SEG_E_SEGMENT = 10,      /* frame for another segment */
    SEG_E_MODE = 11          /* setpoint of the other mode than the segment's */
} seg_reason_t;

#define SEG_N_REASONS 11u

/* Per-reason counters, owned by the caller (zero-initialise). Counts wrap modulo 2^32. */
typedef struct {
    uint32_t accepted;
    uint32_t rejected[SEG_N_REASONS]; /* rejected[r - 1]: reason r; transport.REJECT_REASONS order */
} seg_counters_t;

typedef struct {
    uint8_t type;        /* SEG_SETPOINT .. SEG_DIAGNOSTICS */
    uint16_t segment_id;
    uint16_t length;     /* payload length L [bytes]; set by the decoder, ignored by encoders */
    uint32_t seq;
    uint64_t stamp_ns;
} seg_header_t;

typedef struct {
    uint8_t mode;     /* SEG_MODE_UC or SEG_MODE_XD (flags are always 0 on the wire) */
    uint16_t horizon; /* ticks, 1..1000 */
    float value;      /* u_c [duty units], |.| <= 100; or x_d [rad], |.| <= pi */
    float u_ff;       /* the second channel [duty units], |.| <= 100, added to the duty past the model (v3) */
} seg_setpoint_t;

typedef struct {
    float x, x_m, v_m, theta, u_c, duty; /* rad, rad, rad/s, -, duty units, % (0..100) */
} seg_sample_t;

typedef struct {
    uint32_t first_tick;
    uint16_t count; /* n, 1..1000 (encoders send this many samples) */
    uint16_t flags; /* SEG_FLAG_* */
    uint32_t last_setpoint_seq;
    uint32_t applied_tick;
} seg_telemetry_t;

typedef struct {
    uint8_t op;           /* SEG_CONFIG_READ / WRITE / APPLIED */
    uint16_t watchdog_ms; /* 1..60000 (ops 2, 3) */
    float gamma, a1m, a2m, bm, hold_s, uc_limit, duty_min, duty_max, theta_min, theta_max;
    /* the adaptive law's gains (v3), segment.AdaptiveGains order; split is 0 or 1 */
    float gamma_bias, gamma_lyapunov, normalization, sigma, split, bias_limit;
} seg_config_t;

typedef struct {
    uint32_t ticks, missed_ticks, watchdog_trips, applied_setpoints;
    float lateness_p50_us, lateness_p99_us, lateness_max_us, setpoint_latency_p50_us, setpoint_latency_p99_us;
    uint8_t state;       /* SEG_STATE_* */
    uint16_t n_rejected; /* R (encoders send this many counters) */
} seg_diagnostics_t;

/* A decoded frame. The caller sets the storage pointers (NULL / 0 for none) before decoding: the
 * decoder copies min(count, samples_cap) telemetry samples and min(R, rejected_cap) diagnostics
 * counters there and leaves the pointers alone. body.telemetry.count / body.diagnostics.n_rejected
 * give the frame's full counts, so count > samples_cap means the copy was cut short (the frame was
 * still checked whole). After a rejection the contents are unspecified. */
typedef struct {
    seg_header_t hdr;
    union {
        seg_setpoint_t setpoint;
        seg_telemetry_t telemetry;
        seg_config_t config;
        seg_diagnostics_t diagnostics;
    } body;
    seg_sample_t *samples;
    size_t samples_cap;
    uint32_t *rejected;
    size_t rejected_cap;
} seg_msg_t;

/* CRC-32 (IEEE 802.3, as zlib.crc32); seg_crc32_update(0, ...) starts, feed the result back to go on. */
uint32_t seg_crc32_update(uint32_t crc, const uint8_t *data, size_t n);
uint32_t seg_crc32(const uint8_t *data, size_t n);

/* "short", "magic", ... as in transport.REJECT_REASONS; "ok" for SEG_OK; "?" for anything else. */
const char *seg_reason_name(int reason);

/* Decode and check one frame (steps 1-8 of protocol section 5, no receiver context). `data` may be
 * NULL when `n` is 0; `out` may be NULL (check only); `counters`, when not NULL, gets one increment
 * (accepted or the reason). Never reads outside data[0 .. n-1]. */
seg_reason_t seg_decode(const uint8_t *data, size_t n, seg_msg_t *out, seg_counters_t *counters);

/* Encoders: a frame into buf[0 .. cap-1]; its length, or 0 (buffer too small, or a field a receiver
 * would reject). The telemetry encoder sends t->count samples, the diagnostics one d->n_rejected
 * counters; the header's type and length follow from the message. */
size_t seg_encode_setpoint(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                           const seg_setpoint_t *sp);
size_t seg_encode_telemetry(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                            const seg_telemetry_t *t, const seg_sample_t *samples);
size_t seg_encode_config(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                         const seg_config_t *c);
size_t seg_encode_diagnostics(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                              const seg_diagnostics_t *d, const uint32_t *rejected);

/* RFC 1982 serial arithmetic on u32: 1 iff 0 < (seq - last) mod 2^32 < 2^31. */
int seg_seq_newer(uint32_t seq, uint32_t last);

/* A receiver of one segment's frames, as transport.Decoder(type, segment_id, sequenced, check=mode):
 * after seg_decode, a frame is refused as `type` when type != 0 and it is of another type, as
 * `segment` when its segment id is not segment_id, as `mode` when mode != 0 and it is a setpoint of
 * the other mode, and (sequenced) as `stale` when its seq does not come after the last accepted one.
 * The mode check runs before the sequence check (as Decoder's `check`), so a refused frame never
 * makes a later valid one look stale. The first frame, and the first after seg_rx_resync() (call it
 * when the watchdog trips), is accepted whatever its seq. `lost` adds up the gaps
 * ((seq - last) mod 2^32 - 1) between accepted frames. */
typedef struct {
    uint8_t type;      /* expected message type, 0 = any */
    uint8_t mode;      /* the segment's setpoint mode, 0 = not checked */
    uint8_t sequenced; /* 1: stale check */
    uint8_t has_last;  /* last_seq is valid */
    uint16_t segment_id;
    uint32_t last_seq;
    uint32_t lost;
    seg_counters_t counters;
} seg_rx_t;

void seg_rx_init(seg_rx_t *rx, uint8_t type, uint16_t segment_id, uint8_t mode, uint8_t sequenced);
void seg_rx_resync(seg_rx_t *rx);
seg_reason_t seg_rx_feed(seg_rx_t *rx, const uint8_t *data, size_t n, seg_msg_t *out);

#ifdef __cplusplus
}
#endif

#endif /* SEG_WIRE_H */
