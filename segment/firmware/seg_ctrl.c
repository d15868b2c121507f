/*
 * seg_ctrl.c - the C99 core of one segment's 1 kHz loop; see seg_ctrl.h for the equations.
 *
 * Every law is written with the operations, in the order, of segment/_laws.py (float32 NumPy),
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

/* mit_rule_update, eq. (5) with the errata's sign. */
static float mit_rule_update(const seg_params_t *p, float theta, float x_measured, float x_m)
{
    float increment = p->gamma * (x_m - x_measured) * x_m * p->dt_s;
    if (!isfinite(increment)) {
        increment = 0.0f;
    }
    return clip(theta + increment, p->theta_min, p->theta_max);
}

/* mrac_duty, eq. (4). */
static float mrac_duty(const seg_params_t *p, float u_c, float theta)
{
    float duty = u_c * theta + p->duty_center;
    if (!isfinite(duty)) {
        duty = p->duty_center;
    }
    return clip(duty, p->duty_min, p->duty_max);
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
    ctrl->last_x = 0.0f;
    ctrl->pending_value = 0.0f;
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

int seg_offer_setpoint(seg_ctrl_t *ctrl, float value, uint32_t seq)
{
    if (ctrl == NULL) {
        return SEG_ERR_NULL;
    }
    if (!isfinite(value)) {
        return SEG_ERR_NOT_FINITE;
    }
    ctrl->pending_value = value;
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
    float reference, x_m, v_m, u_c, theta, duty, accel;

    /* 1. the pending setpoint, at the tick boundary */
    if (ctrl->has_pending) {
        ctrl->reference = ctrl->pending_value;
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
    if (isfinite(x_measured)) {
        ctrl->last_x = x_measured;
    } else {
        flags |= SEG_OUT_SENSOR_FAULT;
    }

    /* 4. the laws: u_c(n), theta(n), duty(n), x_m(n+1) */
    reference = ctrl->safe ? 0.0f : ctrl->reference;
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
    theta = ctrl->safe ? ctrl->theta : mit_rule_update(p, ctrl->theta, x_measured, x_m);
    duty = ctrl->safe ? p->duty_center : mrac_duty(p, u_c, theta);
    accel = -p->a1m * x_m - p->a2m * v_m + p->bm * u_c;
    if ((float)ctrl->age_ticks * dt < p->hold_s) {
        accel = 0.0f;
    }
    ctrl->x_m = x_m + v_m * dt + 0.5f * accel * dt * dt;
    ctrl->v_m = v_m + accel * dt;
    ctrl->theta = theta;
    ctrl->tick = n + 1u;
    ctrl->age_ticks = saturating_increment(ctrl->age_ticks);

    out.tick = n;
    out.flags = flags;
    out.x = ctrl->last_x;
    out.x_m = x_m;
    out.v_m = v_m;
    out.theta = theta;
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
