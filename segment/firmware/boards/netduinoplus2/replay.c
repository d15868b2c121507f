/*
 * replay.c - the replay image: recorded sensor readings and setpoint offers through the loop core
 * (seg_ctrl.c) as built for the board, every output written back, to compare tick by tick with
 * the host build and the Python loop (segment.firmware.replay_on_arm, tests/test_firmware_qemu.py).
 *
 * Command line (semihosting): the image's path, `in=PATH out=PATH`. Files, little-endian:
 *   in:  u32 magic "SEGR", u32 version 1, u32 cases, u32 ticks; per case a seg_params_t (84 B),
 *        then per tick a record {f32 x, u32 offers (0..2), f32 value0, u32 seq0, f32 value1, u32 seq1}:
 *        the reading x(n), and the setpoints offered before tick n, in order;
 *   out: per case, per tick, the seg_output_t (u32 tick, u32 flags, f32 x, x_m, v_m, theta, u_c, duty).
 * The files go through the semihosting channel (the 17 cases' 12 MB do not fit the F405's flash);
 * the arithmetic is the board's: Cortex-M4F, FPv4-SP, the image's flags.
 */
#include <stdint.h>

#include "semihost.h"
#include "seg_ctrl.h"

#define MAGIC 0x52474553u /* "SEGR" */
#define CHUNK 512u
#define RECORD_WORDS 6u

typedef char seg_params_is_84_bytes[(sizeof(seg_params_t) == 84u) ? 1 : -1];
typedef char seg_output_is_32_bytes[(sizeof(seg_output_t) == 32u) ? 1 : -1];

static uint32_t records[CHUNK * RECORD_WORDS];
static seg_output_t outputs[CHUNK];

typedef union {
    uint32_t u;
    float f;
} word_t;

static float as_float(uint32_t bits)
{
    word_t w;
    w.u = bits;
    return w.f;
}

static int fail(const char *why)
{
    sh_write0("seg_replay: ");
    sh_write0(why);
    sh_write0("\n");
    return 1;
}

static int read_all(int fd, void *buf, uint32_t n)
{
    return sh_read(fd, buf, n) == (int)n;
}

/* The value of the word `key`=... of a command line whose words are NUL-separated, or NULL. */
static char *argument(char *line, int len, const char *key)
{
    int i = 0;
    while (i < len) {
        int k = 0;
        while (key[k] != '\0' && line[i + k] == key[k]) {
            ++k;
        }
        if (key[k] == '\0') {
            return line + i + k;
        }
        while (i < len && line[i] != '\0') {
            ++i;
        }
        ++i;
    }
    return NULL;
}

int main(void)
{
    static char line[1024];
    uint32_t header[4], c;
    char *in_path, *out_path;
    int in, out, len = sh_cmdline(line, sizeof line - 1u);
    if (len < 0) {
        return fail("no command line");
    }
    line[len] = '\0';
    for (c = 0u; c < (uint32_t)len; ++c) {
        line[c] = line[c] == ' ' ? '\0' : line[c];
    }
    in_path = argument(line, len + 1, "in=");
    out_path = argument(line, len + 1, "out=");
    if (in_path == NULL || out_path == NULL) {
        return fail("usage: in=PATH out=PATH");
    }
    in = sh_open(in_path, 1);
    out = sh_open(out_path, 5);
    if (in < 0 || out < 0) {
        return fail("cannot open the files");
    }
    if (!read_all(in, header, sizeof header) || header[0] != MAGIC || header[1] != 1u) {
        return fail("not a replay file");
    }
    for (c = 0u; c < header[2]; ++c) {
        seg_params_t params;
        seg_ctrl_t ctrl;
        uint32_t done = 0u;
        if (!read_all(in, &params, sizeof params)) {
            return fail("short file");
        }
        if (seg_init(&ctrl, &params) != SEG_CTRL_OK) {
            return fail("parameters refused");
        }
        while (done < header[3]) {
            const uint32_t n = header[3] - done < CHUNK ? header[3] - done : CHUNK;
            uint32_t k;
            if (!read_all(in, records, n * RECORD_WORDS * 4u)) {
                return fail("short file");
            }
            for (k = 0u; k < n; ++k) {
                const uint32_t *r = records + k * RECORD_WORDS;
                uint32_t o;
                for (o = 0u; o < r[1] && o < 2u; ++o) {
                    (void)seg_offer_setpoint(&ctrl, as_float(r[2u + 2u * o]), 0.0f, r[3u + 2u * o]);
                }
                outputs[k] = seg_update(&ctrl, as_float(r[0]));
            }
            if (sh_write(out, outputs, n * sizeof outputs[0]) != 0) {
                return fail("cannot write");
            }
            done += n;
        }
    }
    sh_close(in);
    sh_close(out);
    return 0;
}
