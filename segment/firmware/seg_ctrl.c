/*
 * seg_ctrl.c - the C99 core of one segment's 1 kHz loop; see seg_ctrl.h for the equations.
 *
 * Every law is written with the operations, in the order, of segment/_laws.py and
 * segment/_adaptive.py (float32 NumPy),
 * so that the host build agrees with the Python node bit for bit: keep the expressions as they
 * are (no algebraic rewrites, no reciprocal for a division or the reverse).
 */
#include "seg_ctrl.h"

#include <math.h>

#if defined(__FAST_MATH__) || (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
#error "seg_ctrl.c needs IEEE non-finite semantics: build it without -ffast-math / -ffinite-math-only"
#endif

/* minimum(maximum(a, low), high), as segment._laws clips (a NaN stays NaN). */
static float clip(float a, float low, float high)
{
    if (a < low) {
        a = low;
    }
    if (a > high) {
        a = high;
    }
    return a;
}

static uint32_t saturating_increment(uint32_t a)
{
    return a == UINT32_MAX ? a : a + 1u;
}

/* saturate_uc: clip(u_c, -uc_limit, uc_limit), a non-finite u_c becomes 0. */
static float saturate_uc(float u_c, float uc_limit)
{
    if (!isfinite(u_c)) {
        u_c = 0.0f;
    }
    return clip(u_c, -uc_limit, uc_limit);
}

/* inverse_dynamics_uc, eq. (9)-(10). */
static float inverse_dynamics_uc(const seg_params_t *p, float x_desired, float x_m, float v_m, float x_m_past,
                                 float horizon_s)
{
    const float accel_required = (x_desired - 2.0f * x_m + x_m_past) * (1.0f / (horizon_s * horizon_s));
    const float u_c = (accel_required + p->a1m * x_m + p->a2m * v_m) / p->bm;
    return saturate_uc(u_c, p->uc_limit);
}

/* The law family's state across ticks (segment.AdaptiveState, with theta: the u_c >= 0 gain). */
typedef struct {
    float theta;
    float theta_neg;
    float theta_bias;
    float x_prev;
    float x_rate;
} adaptive_t;

/* adaptive_update (segment/_adaptive.py): one tick of the law family from the state at n - 1. */
static adaptive_t adaptive_update(const seg_params_t *p, adaptive_t s, float x_measured, float x_m, float v_m,
                                  float u_c)
{
    const float dt = p->dt_s;
    const int finite = isfinite(x_measured);
    const float x = finite ? x_measured : s.x_prev;
    const float error = x_m - x;
    const float rate = s.x_rate + (dt / (SEG_ERROR_RATE_FILTER_S + dt)) * ((x - s.x_prev) / dt - s.x_rate);
    const int shared = p->split == 0.0f;
    const int positive = u_c >= 0.0f;
    const float bias_increment = finite ? p->gamma_bias * error * dt : 0.0f;
    float increment = p->gamma * error * x_m * dt / (1.0f + p->normalization * x_m * x_m);
    adaptive_t next;
    increment = increment + p->gamma_lyapunov * (error + (v_m - rate) / p->a2m) * u_c * dt;
    if (!(isfinite(increment) && finite)) {
        increment = 0.0f;
    }
    next.theta = clip(s.theta + ((shared || positive) ? increment : 0.0f) - p->sigma * (s.theta - p->theta_init) * dt,
                      p->theta_min, p->theta_max);
    next.theta_neg = clip(s.theta_neg + ((shared || !positive) ? increment : 0.0f)
                              - p->sigma * (s.theta_neg - p->theta_init) * dt,
                          p->theta_min, p->theta_max);
    next.theta_bias = clip(s.theta_bias + bias_increment - p->sigma * s.theta_bias * dt, -p->bias_limit, p->bias_limit);
    next.x_prev = x;
    next.x_rate = finite ? rate : s.x_rate;
    return next;
}

/* adaptive_duty: eq. (4) with the bias theta0 and the coordinator's u_ff. */
static float adaptive_duty(const seg_params_t *p, float u_c, const adaptive_t *g, float u_ff)
{
    const float gain = u_c >= 0.0f ? g->theta : g->theta_neg;
    float duty = (u_c * gain + p->duty_center) + (g->theta_bias + u_ff);
    if (!isfinite(duty)) {
        duty = p->duty_center;
    }
    return clip(duty, p->duty_min, p->duty_max);
}

/* A law family gain: finite and >= 0. */
static int nonnegative(float value)
{
    return isfinite(value) && value >= 0.0f;
}

int seg_params_check(const seg_params_t *p)
{
    if (p == NULL) {
        return SEG_ERR_NULL;
    }
    {
        const float values[] = {p->a1m, p->a2m, p->bm, p->hold_s, p->uc_limit, p->gamma, p->theta_init,
                                p->theta_min, p->theta_max, p->duty_center, p->duty_min, p->duty_max, p->dt_s};
        size_t i;
        for (i = 0u; i < sizeof values / sizeof values[0]; ++i) {
            if (!isfinite(values[i])) {
                return SEG_ERR_NOT_FINITE;
            }
        }
    }
    if (!(p->a1m > 0.0f)) {
        return SEG_ERR_A1M;
    }
    if (!(p->a2m > 0.0f)) {
        return SEG_ERR_A2M;
    }
    if (!(p->bm > 0.0f)) {
        return SEG_ERR_BM;
    }
    if (!(p->hold_s >= 0.0f)) {
        return SEG_ERR_HOLD;
    }
    if (!(p->uc_limit > 0.0f)) {
        return SEG_ERR_UC_LIMIT;
    }
    if (!(p->gamma >= 0.0f)) {
        return SEG_ERR_GAMMA;
    }
    if (!(p->theta_min <= p->theta_init && p->theta_init <= p->theta_max)) {
        return SEG_ERR_THETA_BOUNDS;
    }
    if (!(p->duty_min >= 0.0f && p->duty_min <= 100.0f && p->duty_max >= 0.0f && p->duty_max <= 100.0f)) {
        return SEG_ERR_DUTY_RANGE;
    }
    if (!(p->duty_min < p->duty_center && p->duty_center < p->duty_max)) {
        return SEG_ERR_DUTY_ORDER;
    }
    if (!(p->dt_s > 0.0f)) {
        return SEG_ERR_DT;
    }
    if (p->horizon_ticks > SEG_MAX_HORIZON) {
        return SEG_ERR_HORIZON;
    }
    if (p->watchdog_ticks < 1u) {
        return SEG_ERR_WATCHDOG;
    }
    if (!nonnegative(p->gamma_bias)) {
        return SEG_ERR_GAMMA_BIAS;
    }
    if (!nonnegative(p->gamma_lyapunov)) {
        return SEG_ERR_GAMMA_LYAPUNOV;
    }
    if (!nonnegative(p->normalization)) {
        return SEG_ERR_NORMALIZATION;
    }
    if (!nonnegative(p->sigma)) {
        return SEG_ERR_SIGMA;
    }
    if (!(p->split == 0.0f || p->split == 1.0f)) {
        return SEG_ERR_SPLIT;
    }
    if (!nonnegative(p->bias_limit)) {
        return SEG_ERR_BIAS_LIMIT;
    }
    return SEG_CTRL_OK;
}

static void start(seg_ctrl_t *ctrl, const seg_params_t *params)
{
    uint32_t i;
    ctrl->params = *params;
    ctrl->x_m = 0.0f;
    ctrl->v_m = 0.0f;
    ctrl->theta = params->theta_init;
    ctrl->reference = 0.0f;
    ctrl->pending_value = 0.0f;
    ctrl->feedforward = 0.0f;
    ctrl->pending_feedforward = 0.0f;
    ctrl->theta_neg = params->theta_init;
    ctrl->theta_bias = 0.0f;
    ctrl->x_prev = 0.0f;
    ctrl->x_rate = 0.0f;
    for (i = 0u; i < SEG_MAX_HORIZON + 1u; ++i) {
        ctrl->xm_history[i] = 0.0f;
    }
    ctrl->ring_pos = 0u;
    ctrl->tick = 0u;
    ctrl->age_ticks = 0u;
    ctrl->since_applied = 0u;
    ctrl->pending_seq = 0u;
    ctrl->has_pending = 0u;
    ctrl->ever_set = 0u;
    ctrl->safe = 1u;
    ctrl->last_seq = 0u;
    ctrl->applied_tick = 0u;
    ctrl->applied = 0u;
    ctrl->trips = 0u;
}

/* The checks seg_init and seg_set_params share: a controller, and valid parameters. */
static int check_args(const seg_ctrl_t *ctrl, const seg_params_t *params)
{
    return ctrl == NULL ? SEG_ERR_NULL : seg_params_check(params);
}

int seg_init(seg_ctrl_t *ctrl, const seg_params_t *params)
{
    int err = check_args(ctrl, params);
    if (err != SEG_CTRL_OK) {
        return err;
    }
    start(ctrl, params);
    return SEG_CTRL_OK;
}

int seg_set_params(seg_ctrl_t *ctrl, const seg_params_t *params)
{
    int err = check_args(ctrl, params);
    if (err != SEG_CTRL_OK) {
        return err;
    }
    if (params->horizon_ticks != ctrl->params.horizon_ticks) {
        return SEG_ERR_HORIZON_CHANGED;
    }
    ctrl->params = *params;
    return SEG_CTRL_OK;
}

void seg_reset(seg_ctrl_t *ctrl)
{
    if (ctrl != NULL) {
        const seg_params_t params = ctrl->params;
        start(ctrl, &params);
    }
}

int seg_offer_setpoint(seg_ctrl_t *ctrl, float value, float feedforward, uint32_t seq)
{
    if (ctrl == NULL) {
        return SEG_ERR_NULL;
    }
    if (!isfinite(value) || !isfinite(feedforward)) {
        return SEG_ERR_NOT_FINITE;
    }
    ctrl->pending_value = value;
    ctrl->pending_feedforward = feedforward;
    ctrl->pending_seq = seq;
    ctrl->has_pending = 1u;
    return SEG_CTRL_OK;
}

seg_output_t seg_update(seg_ctrl_t *ctrl, float x_measured)
{
    const seg_params_t *p = &ctrl->params;
    const uint32_t n = ctrl->tick;
    const float dt = p->dt_s;
    seg_output_t out;
    uint32_t flags = 0u;
    uint32_t expired;
    float reference, feedforward, x_m, v_m, u_c, duty, accel;
    adaptive_t gains;

    /* 1. the pending setpoint, at the tick boundary */
    if (ctrl->has_pending) {
        ctrl->reference = ctrl->pending_value;
        ctrl->feedforward = ctrl->pending_feedforward;
        ctrl->last_seq = ctrl->pending_seq;
        ctrl->applied_tick = n;
        ctrl->since_applied = 0u;
        ctrl->applied += 1u;
        ctrl->ever_set = 1u;
        ctrl->has_pending = 0u;
        flags |= SEG_OUT_APPLIED;
    } else {
        ctrl->since_applied = saturating_increment(ctrl->since_applied);
    }

    /* 2. the watchdog */
    expired = (ctrl->ever_set && ctrl->since_applied > p->watchdog_ticks) ? 1u : 0u;
    if (expired && !ctrl->safe) {
        ctrl->trips += 1u;
        flags |= SEG_OUT_TRIPPED;
    }
    ctrl->safe = (expired || !ctrl->ever_set) ? 1u : 0u;
    if (ctrl->safe) {
        flags |= SEG_OUT_SAFE;
    }
    if (!ctrl->ever_set) {
        flags |= SEG_OUT_WAITING;
    }

    /* 3. the reading */
    if (!isfinite(x_measured)) { /* the laws keep the last finite reading as x(n-1) */
        flags |= SEG_OUT_SENSOR_FAULT;
    }

    /* 4. the laws: u_c(n), the gains at n, duty(n), x_m(n+1) */
    reference = ctrl->safe ? 0.0f : ctrl->reference;
    feedforward = ctrl->safe ? 0.0f : ctrl->feedforward;
    x_m = ctrl->x_m;
    v_m = ctrl->v_m;
    if (p->horizon_ticks > 0u) {
        const uint32_t ring = p->horizon_ticks + 1u;
        const uint32_t next = ctrl->ring_pos + 1u == ring ? 0u : ctrl->ring_pos + 1u;
        ctrl->xm_history[ctrl->ring_pos] = x_m;
        u_c = inverse_dynamics_uc(p, reference, x_m, v_m, ctrl->xm_history[next], (float)p->horizon_ticks * dt);
        ctrl->ring_pos = next;
    } else {
        u_c = saturate_uc(reference, p->uc_limit);
    }
    {
        const adaptive_t before = {ctrl->theta, ctrl->theta_neg, ctrl->theta_bias, ctrl->x_prev, ctrl->x_rate};
        gains = adaptive_update(p, before, x_measured, x_m, v_m, u_c);
        if (ctrl->safe) { /* the gains keep their values; the rate filter runs on */
            gains.theta = before.theta;
            gains.theta_neg = before.theta_neg;
            gains.theta_bias = before.theta_bias;
        }
    }
    duty = ctrl->safe ? p->duty_center : adaptive_duty(p, u_c, &gains, feedforward);
    accel = -p->a1m * x_m - p->a2m * v_m + p->bm * u_c;
    if ((float)ctrl->age_ticks * dt < p->hold_s) {
        accel = 0.0f;
    }
    ctrl->x_m = x_m + v_m * dt + 0.5f * accel * dt * dt;
    ctrl->v_m = v_m + accel * dt;
    ctrl->theta = gains.theta;
    ctrl->theta_neg = gains.theta_neg;
    ctrl->theta_bias = gains.theta_bias;
    ctrl->x_prev = gains.x_prev;
    ctrl->x_rate = gains.x_rate;
    ctrl->tick = n + 1u;
    ctrl->age_ticks = saturating_increment(ctrl->age_ticks);

    out.tick = n;
    out.flags = flags;
    out.x = ctrl->x_prev; /* the reading, or the last finite one */
    out.x_m = x_m;
    out.v_m = v_m;
    out.theta = gains.theta;
    out.u_c = u_c;
    out.duty = duty;
    return out;
}

const char *seg_strerror(int code)
{
    switch (code) {
    case SEG_CTRL_OK: return "ok";
    case SEG_ERR_NULL: return "NULL pointer";
    case SEG_ERR_NOT_FINITE: return "a parameter is NaN or infinite";
    case SEG_ERR_A1M: return "a1m must be > 0";
    case SEG_ERR_A2M: return "a2m must be > 0";
    case SEG_ERR_BM: return "bm must be > 0";
    case SEG_ERR_HOLD: return "hold_s must be >= 0";
    case SEG_ERR_UC_LIMIT: return "uc_limit must be > 0";
    case SEG_ERR_GAMMA: return "gamma must be >= 0";
    case SEG_ERR_THETA_BOUNDS: return "theta bounds must satisfy theta_min <= theta_init <= theta_max";
    case SEG_ERR_DUTY_RANGE: return "duty_min and duty_max must be within 0..100 %";
    case SEG_ERR_DUTY_ORDER: return "duty bounds must satisfy duty_min < duty_center < duty_max";
    case SEG_ERR_DT: return "dt_s must be > 0";
    case SEG_ERR_HORIZON: return "horizon_ticks must be <= SEG_MAX_HORIZON";
    case SEG_ERR_WATCHDOG: return "watchdog_ticks must be >= 1";
    case SEG_ERR_HORIZON_CHANGED: return "the horizon cannot change on a running controller";
    case SEG_ERR_GAMMA_BIAS: return "gamma_bias must be finite and >= 0";
    case SEG_ERR_GAMMA_LYAPUNOV: return "gamma_lyapunov must be finite and >= 0";
    case SEG_ERR_NORMALIZATION: return "normalization must be finite and >= 0";
    case SEG_ERR_SIGMA: return "sigma must be finite and >= 0";
    case SEG_ERR_SPLIT: return "split must be 0 or 1";
    case SEG_ERR_BIAS_LIMIT: return "bias_limit must be finite and >= 0";
    default: return "unknown error";
    }
}

size_t seg_struct_size(int which)
{
    switch (which) {
    case 0: return sizeof(seg_params_t);
    case 1: return sizeof(seg_ctrl_t);
    case 2: return sizeof(seg_output_t);
    default: return 0u;
    }
}
