/* seg_cobs: COBS encoder, decoder and stream splitter; see seg_cobs.h. */
#include "seg_cobs.h"

size_t seg_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap) {
    size_t i, o, code_at;
    uint8_t code = 1u; /* the open block's code: its length + 1 */
    if (dst == NULL || cap == 0u || (src == NULL && n != 0u)) return 0;
    code_at = 0;
    o = 1;
    for (i = 0; i < n; i++) {
        if (src[i] != 0u) {
            if (o >= cap) return 0;
            dst[o++] = src[i];
            code++;
            if (code == 0xFFu) { /* 254 bytes: close the block, no implied zero */
                dst[code_at] = code;
                if (i + 1u == n) return o; /* canonical: no empty block after a final full run */
                if (o >= cap) return 0;
                code_at = o++;
                code = 1u;
            }
        } else { /* the zero closes the block */
            dst[code_at] = code;
            if (o >= cap) return 0;
            code_at = o++;
            code = 1u;
        }
    }
    dst[code_at] = code;
    return o;
}

seg_cobs_status_t seg_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_len) {
    size_t i = 0, o = 0;
    if (out_len != NULL) *out_len = 0;
    if (n != 0u && (src == NULL || (dst == NULL && cap != 0u))) return SEG_COBS_INVALID;
    while (i < n) {
        size_t code = src[i], k;
        if (code == 0u || code > n - i) return SEG_COBS_INVALID; /* a zero code, or past the end */
        if (code - 1u > cap - o) return SEG_COBS_NO_ROOM;
        for (k = 1; k < code; k++) { /* forward copy: in place is safe, dst never runs ahead of src */
            uint8_t b = src[i + k];
            if (b == 0u) return SEG_COBS_INVALID;
            dst[o++] = b;
        }
        i += code;
        if (code < 0xFFu && i < n) { /* the implied zero, except after the last block */
            if (o >= cap) return SEG_COBS_NO_ROOM;
            dst[o++] = 0u;
        }
    }
    if (out_len != NULL) *out_len = o;
    return SEG_COBS_OK;
}

void seg_splitter_init(seg_splitter_t *s, uint8_t *buf, size_t cap) {
    s->buf = buf;
    s->cap = buf != NULL ? cap : 0u;
    s->len = 0;
    s->discarding = 0u;
    s->complete = 0u;
    s->frames = 0u;
    s->overflows = 0u;
}

int seg_splitter_push(seg_splitter_t *s, uint8_t byte) {
    if (s->complete) { /* the caller had its frame */
        s->complete = 0u;
        s->len = 0;
    }
    if (byte == 0u) {
        if (s->discarding) { /* the tail of an overflowed run: no frame */
            s->discarding = 0u;
            return 0;
        }
        if (s->len == 0u) return 0; /* empty chunk */
        s->complete = 1u;
        s->frames++;
        return 1;
    }
    if (s->discarding) return 0;
    if (s->len >= s->cap) { /* too long to be a frame: drop it up to the next delimiter */
        s->overflows++;
        s->discarding = 1u;
        s->len = 0;
        return 0;
    }
    s->buf[s->len++] = byte;
    return 0;
}

size_t seg_splitter_feed(seg_splitter_t *s, const uint8_t *data, size_t n, const uint8_t **frame,
                         size_t *frame_len) {
    size_t i;
    if (frame != NULL) *frame = NULL;
    if (frame_len != NULL) *frame_len = 0;
    if (data == NULL) return 0;
    for (i = 0; i < n; i++) {
        if (seg_splitter_push(s, data[i])) {
            if (frame != NULL) *frame = s->buf;
            if (frame_len != NULL) *frame_len = s->len;
            return i + 1u;
        }
    }
    return n;
}
