"""The build rules of the firmware's C99 loop core (segment/firmware/seg_ctrl.c): float only, no
mutable globals and no library calls (strict warnings, the source and the object's symbols), and
100k ticks of random and non-finite inputs per controller under AddressSanitizer and
UndefinedBehaviorSanitizer. Its parity with the Python loop: tests/test_firmware_ctrl.py.
"""

import re
import shutil
import subprocess

import pytest

import segment.firmware as _firmware


def _code_only(path):
    code = re.sub(r"/\*.*?\*/", " ", path.read_text(), flags=re.S)
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', code)


def test_float_only_no_globals_no_library_calls():
    """-Wdouble-promotion and friends compile clean; the object has no writable data and calls nothing."""
    strict = ("-Wdouble-promotion", "-Wfloat-conversion", "-Wshadow", "-Wstrict-prototypes", "-Wmissing-prototypes",
              "-Wcast-qual", "-Wundef", "-Wsign-conversion", "-Wvla", "-Wswitch-default")
    obj = _firmware.build(["seg_ctrl.c"], "seg_ctrl_object", shared=False, extra_flags=(*strict, "-c"))
    for name in ("seg_ctrl.c", "seg_ctrl.h"):
        code = _code_only(_firmware.FIRMWARE_DIR / name)
        assert not re.search(r"\bdouble\b", code), name
        assert not re.search(r"\b(malloc|calloc|realloc|free|printf|abort|exit)\s*\(", code), name
        literals = re.findall(r"(?<![\w.])(\d+\.\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?)([fF]?)", code)
        assert all(suffix for _, suffix in literals) and (literals or name.endswith(".h")), name  # float literals only
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm not found")
    symbols = [line.split() for line in subprocess.run([nm, str(obj)], capture_output=True, text=True,
                                                       check=True).stdout.splitlines()]
    kinds = {s[-1]: s[-2] for s in symbols}
    undefined = {name for name, kind in kinds.items() if kind == "U"}
    assert undefined <= {"memcpy", "memset"}, undefined  # what a freestanding compiler may call
    writable = {name for name, kind in kinds.items() if kind in "BbDdCGgSs"}
    assert not writable, writable
    assert {n for n, k in kinds.items() if k == "T"} >= {"seg_params_check", "seg_init", "seg_set_params", "seg_reset",
                                                         "seg_offer_setpoint", "seg_update"}


SANITIZER_DRIVER = r"""
#include <math.h>
#include <stdio.h>

#include "seg_ctrl.h"

#define TICKS 100000u

typedef struct {
    uint32_t s;
} rng_t;

static uint32_t rng_next(rng_t *r)
{
    uint32_t x = r->s;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    r->s = x;
    return x;
}

static float uniform(rng_t *r, float lo, float hi)
{
    return lo + (hi - lo) * ((float)(rng_next(r) >> 8) * (1.0f / 16777216.0f));
}

static float reading(rng_t *r)
{
    const uint32_t k = rng_next(r) % 100u;
    if (k < 5u) return NAN;
    if (k < 8u) return INFINITY;
    if (k < 10u) return -INFINITY;
    if (k < 12u) return uniform(r, -1e30f, 1e30f);
    if (k < 14u) return 1e-40f;
    if (k < 20u) return uniform(r, -10.0f, 10.0f);
    return uniform(r, -1.0f, 1.0f);
}

static float clip(float a, float lo, float hi)
{
    return a < lo ? lo : (a > hi ? hi : a);
}

static int fail(const char *what, uint32_t tick, int which)
{
    printf("FAIL %s at tick %u (controller %d)\n", what, (unsigned)tick, which);
    return 1;
}

static seg_params_t paper(uint32_t horizon)
{
    seg_params_t p;
    p.a1m = 4000.0f;
    p.a2m = 460.0f;
    p.bm = 100.0f;
    p.hold_s = 0.05f;
    p.uc_limit = 30.0f;
    p.gamma = 65.66f;
    p.theta_init = 1.0f;
    p.theta_min = 0.0f;
    p.theta_max = 10.0f;
    p.duty_center = 50.0f;
    p.duty_min = 20.0f;
    p.duty_max = 80.0f;
    p.dt_s = 0.001f;
    p.horizon_ticks = horizon;
    p.watchdog_ticks = 100u;
    p.gamma_bias = p.gamma_lyapunov = p.normalization = p.sigma = p.split = 0.0f;
    p.bias_limit = 6.0f;
    return p;
}

int main(void)
{
    const uint32_t horizons[4] = {0u, 1u, 10u, SEG_MAX_HORIZON};
    unsigned long trips = 0ul, faults = 0ul, applied = 0ul, writes = 0ul;
    int c;
    for (c = 0; c < 4; ++c) {
        rng_t rng;
        seg_ctrl_t ctrl;
        seg_params_t p = paper(horizons[c]);
        float prev_theta, prev_x = 0.0f;
        uint32_t i, expect_tick = 0u, my_trips = 0u;
        rng.s = 2463534242u + (uint32_t)c;
        if (seg_init(&ctrl, &p) != SEG_CTRL_OK) return fail("init", 0u, c);
        prev_theta = ctrl.theta;
        for (i = 0u; i < TICKS; ++i) {
            seg_output_t o;
            float x;
            if (i % 5000u < 4700u && rng_next(&rng) % 10u == 0u) {
                const float v = horizons[c] ? uniform(&rng, -1.0f, 1.0f) : uniform(&rng, -50.0f, 50.0f);
                if (seg_offer_setpoint(&ctrl, v, 0.0f, i) != SEG_CTRL_OK) return fail("offer", i, c);
            }
            if (rng_next(&rng) % 97u == 0u && seg_offer_setpoint(&ctrl, NAN, 0.0f, i) != SEG_ERR_NOT_FINITE)
                return fail("a NaN setpoint was accepted", i, c);
            if (i % 20000u == 19999u) {
                seg_params_t bad;
                p.gamma = uniform(&rng, 0.0f, 100.0f);
                p.theta_min = uniform(&rng, 0.0f, 1.0f);
                p.theta_max = uniform(&rng, 1.0f, 5.0f);
                p.a1m = uniform(&rng, 2000.0f, 6000.0f);
                p.a2m = uniform(&rng, 200.0f, 600.0f);
                p.duty_min = uniform(&rng, 10.0f, 40.0f);
                p.watchdog_ticks = 1u + rng_next(&rng) % 200u;
                if (seg_set_params(&ctrl, &p) != SEG_CTRL_OK) return fail("set_params", i, c);
                bad = p;
                bad.bm = -1.0f;
                if (seg_set_params(&ctrl, &bad) != SEG_ERR_BM || ctrl.params.bm != p.bm)
                    return fail("a bad config write", i, c);
                writes += 1ul;
            }
            if (i == 77777u) {
                if (my_trips != ctrl.trips) return fail("trip count", i, c);
                seg_reset(&ctrl);
                trips += my_trips;
                prev_theta = ctrl.theta;
                prev_x = 0.0f;
                expect_tick = 0u;
                my_trips = 0u;
            }
            x = reading(&rng);
            o = seg_update(&ctrl, x);
            if (o.tick != expect_tick) return fail("tick", i, c);
            expect_tick += 1u;
            if (!isfinite(o.duty) || o.duty < p.duty_min || o.duty > p.duty_max) return fail("duty", i, c);
            if (!isfinite(o.u_c) || o.u_c < -p.uc_limit || o.u_c > p.uc_limit) return fail("u_c", i, c);
            if (!isfinite(o.x_m) || !isfinite(o.v_m) || !isfinite(o.theta) || !isfinite(o.x)) return fail("finite", i, c);
            if (o.flags & SEG_OUT_SAFE) {
                if (o.theta != prev_theta || o.duty != p.duty_center) return fail("safe state", i, c);
            } else if (o.theta < p.theta_min || o.theta > p.theta_max) {
                return fail("theta guard", i, c);
            }
            if (!isfinite(x) != !!(o.flags & SEG_OUT_SENSOR_FAULT)) return fail("fault flag", i, c);
            if (!isfinite(x)) {
                faults += 1ul;
                if (o.x != prev_x) return fail("reported x", i, c);
                if (!(o.flags & SEG_OUT_SAFE) && o.theta != clip(prev_theta, p.theta_min, p.theta_max))
                    return fail("theta kept", i, c);
            } else if (o.x != x) {
                return fail("reported x", i, c);
            }
            if (o.flags & SEG_OUT_TRIPPED) my_trips += 1u;
            if (o.flags & SEG_OUT_APPLIED) applied += 1ul;
            prev_theta = o.theta;
            prev_x = o.x;
        }
        if (my_trips != ctrl.trips) return fail("trip count", i, c);
        trips += my_trips;
    }
    if (trips < 4ul * 19ul || faults < 4ul * 5000ul) return fail("too few trips or faults", 0u, 0);
    printf("ok trips=%lu faults=%lu applied=%lu writes=%lu\n", trips, faults, applied, writes);
    return 0;
}
"""


def test_a_sanitized_run_of_random_and_non_finite_inputs(tmp_path):
    """100k ticks per controller (u_c mode and horizons 1, 10, 32) under ASan and UBSan."""
    driver = tmp_path / "seg_ctrl_driver.c"
    driver.write_text(SANITIZER_DRIVER)
    try:
        exe = _firmware.build([_firmware.FIRMWARE_DIR / "seg_ctrl.c", driver], "seg_ctrl_sanitized", shared=False,
                              sanitize=True, extra_flags=("-fsanitize=float-divide-by-zero,float-cast-overflow",))
    except _firmware.FirmwareBuildError as exc:
        if "sanitize" in str(exc) or "asan" in str(exc).lower():
            pytest.skip(f"no sanitizer runtime: {exc}")
        raise
    env = {"ASAN_OPTIONS": "halt_on_error=1:detect_leaks=1", "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
           "PATH": "/usr/bin:/bin"}
    result = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stderr == ""
    assert result.stdout.startswith("ok trips=")
