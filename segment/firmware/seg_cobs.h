/* seg_cobs: COBS framing of a UART link (segment MCU <-> host bridge), C99, no heap, no globals.
 *
 * The rules are those of segment/_serial.py: the data is cut at each 0x00 into blocks, each sent as
 * a code byte (block length + 1) and the block's bytes, the 0x00 implied, except after code 0xFF,
 * which carries 254 non-zero bytes and no implied 0x00. The encoder is the canonical one (no empty
 * block after a final 254-byte run), the decoder accepts both forms. On the line every encoded frame
 * is followed by one 0x00 delimiter (the encoder does not write it); a receiver splits the stream at
 * 0x00 (seg_splitter_t), so it resynchronises at the next delimiter after any corruption, and an
 * empty chunk (two 0x00 in a row) is no frame. A wire frame (seg_wire.h) is carried decoded as is.
 */
#ifndef SEG_COBS_H
#define SEG_COBS_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Most bytes seg_cobs_encode writes for n input bytes (without the 0x00 delimiter). */
#define SEG_COBS_MAX_ENCODED(n) ((n) + (n) / 254u + 1u)

typedef enum {
    SEG_COBS_OK = 0,
    SEG_COBS_INVALID = 1, /* a code byte 0x00, a block running past the end, or a 0x00 inside a block */
    SEG_COBS_NO_ROOM = 2  /* the output buffer is too small */
} seg_cobs_status_t;

/* Encode src[0 .. n-1] into dst[0 .. cap-1] (no delimiter); returns the encoded length (>= 1), or 0
 * when cap is too small (SEG_COBS_MAX_ENCODED(n) always suffices). src and dst must not overlap. */
size_t seg_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap);

/* Decode src[0 .. n-1] (one encoded frame, without its delimiter; an empty input decodes to nothing)
 * into dst[0 .. cap-1], the length in *out_len. The decoded length is at most n - 1 (0 for n = 0), and
 * dst == src decodes in place. On an error *out_len is 0 and dst holds garbage. */
seg_cobs_status_t seg_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_len);

/* Splits a UART byte stream into encoded frames at the 0x00 delimiters, into a caller buffer of cap
 * bytes (the longest encoded frame accepted: SEG_COBS_MAX_ENCODED of the longest decoded frame). A
 * longer run without a delimiter cannot be a frame: it is dropped up to the next delimiter and counts
 * one overflow, however long it is. Initialise with seg_splitter_init. */
typedef struct {
    uint8_t *buf;
    size_t cap;
    size_t len;         /* bytes of the frame being received, or of the complete frame just returned */
    uint8_t discarding; /* within an overflowed run */
    uint8_t complete;   /* buf[0 .. len-1] is a complete frame, cleared by the next push */
    uint32_t frames;    /* complete non-empty frames returned */
    uint32_t overflows; /* runs longer than cap dropped */
} seg_splitter_t;

void seg_splitter_init(seg_splitter_t *s, uint8_t *buf, size_t cap);

/* One received byte (from a UART interrupt, say). Returns 1 when it completes a frame: the encoded
 * frame is s->buf[0 .. s->len-1] until the next push (seg_cobs_decode(s->buf, s->len, s->buf, ...)
 * decodes it in place); 0 otherwise. */
int seg_splitter_push(seg_splitter_t *s, uint8_t byte);

/* Feed a chunk of any size: consumes data up to and including the first delimiter that completes a
 * frame, sets *frame / *frame_len to it (valid until the next push or feed; *frame NULL when none)
 * and returns the number of bytes consumed. Call again with the rest until all is consumed. */
size_t seg_splitter_feed(seg_splitter_t *s, const uint8_t *data, size_t n, const uint8_t **frame,
                         size_t *frame_len);

#ifdef __cplusplus
}
#endif

#endif /* SEG_COBS_H */
