#include "motion.h"
#include "board.h"

volatile int32_t motion_pos[AXES];
volatile uint8_t motion_halted;
volatile uint32_t motion_ticks;
volatile uint8_t motion_home_failed;

const int32_t res_u[AXES] = AXIS_RES_U;
const int32_t speed_u[AXES] = AXIS_SPEED_U;
const int32_t accel_u[AXES] = AXIS_ACCEL_U;
const int32_t min_u[AXES] = AXIS_MIN_U;
const int32_t max_u[AXES] = AXIS_MAX_U;

static segment_t queue[QUEUE_MAX];
static volatile uint8_t q_head, q_len;   /* q_head: the segment in progress (when active) */
static volatile uint8_t active;

/* The segment in progress. Velocities in master steps per tick, Q16. */
static uint32_t m_total, m_done, accel_steps;
static uint32_t n_steps[AXES];
static int32_t err[AXES];
static uint8_t negative;
static uint32_t v, v_max, a, acc;
static uint8_t phase; /* 0 accelerate, 1 cruise, 2 decelerate */
static uint8_t home_axis, home_up;
static uint32_t home_travel;

#define DONE_RING 8
static volatile uint32_t done_ring[DONE_RING];
static volatile uint8_t done_head, done_len;
static volatile uint32_t halted_seq[QUEUE_MAX + 1];
static volatile uint8_t halted_len;

void motion_init(void) {
    for (uint8_t i = 0; i < AXES; i++) motion_pos[i] = 0; /* unknown until homed */
    q_head = q_len = active = 0;
    done_head = done_len = halted_len = 0;
    motion_halted = 0;
    motion_home_failed = 0;
}

/* steps/s -> master steps per tick in Q16, scaled by master/axis steps. */
static uint32_t per_tick_q16(uint64_t steps_s, uint32_t master, uint32_t axis) {
    return (uint32_t)((steps_s * master * 65536ULL) / ((uint64_t)axis * TICK_HZ));
}

/* The segment's steps from where the axes will be, and the master's speed and
 * acceleration that keep every axis within its own. */
static void plan(segment_t *s, const int32_t start[AXES]) {
    s->negative = 0;
    s->m_total = 0;
    for (uint8_t i = 0; i < AXES; i++) {
        int32_t d = s->target[i] - start[i];
        if (d < 0) { s->negative |= (uint8_t)(1 << i); d = -d; }
        s->n_steps[i] = (uint32_t)d;
        if ((uint32_t)d > s->m_total) s->m_total = (uint32_t)d;
    }
    s->v_max = 0xFFFFFFFFUL;
    s->a = 0xFFFFFFFFUL;
    for (uint8_t i = 0; i < AXES; i++) {
        if (!s->n_steps[i]) continue;
        uint32_t vi = per_tick_q16((uint64_t)(speed_u[i] / res_u[i]), s->m_total, s->n_steps[i]);
        uint32_t ai = (uint32_t)(((uint64_t)(accel_u[i] / res_u[i]) * s->m_total * 65536ULL) /
                                 ((uint64_t)s->n_steps[i] * TICK_HZ * TICK_HZ));
        if (vi < s->v_max) s->v_max = vi;
        if (ai < s->a) s->a = ai;
    }
    if (s->v_max > 65536UL) s->v_max = 65536UL; /* at most one master step a tick */
    if (s->a == 0) s->a = 1;
}

uint8_t motion_push(const segment_t *in) {
    segment_t s = *in;
    int32_t start[AXES];
    uint8_t ok = 0;
    motion_planned(start);
    if (!s.home) plan(&s, start);
    board_lock();
    if (q_len < QUEUE_MAX) {
        queue[(uint8_t)(q_head + q_len) % QUEUE_MAX] = s;
        q_len++;
        ok = 1;
    }
    board_unlock();
    return ok;
}

uint8_t motion_queued(void) { return q_len; }
uint8_t motion_busy(void) { return q_len != 0; }

uint32_t motion_current(void) {
    uint32_t s;
    board_lock();
    s = (active && q_len) ? queue[q_head].seq : 0;
    board_unlock();
    return s;
}

void motion_planned(int32_t out[AXES]) {
    board_lock();
    for (uint8_t i = 0; i < AXES; i++) out[i] = motion_pos[i];
    for (uint8_t k = 0; k < q_len; k++) {
        const segment_t *s = &queue[(uint8_t)(q_head + k) % QUEUE_MAX];
        for (uint8_t i = 0; i < AXES; i++) out[i] = s->home ? 0 : s->target[i];
    }
    board_unlock();
}

static void push_done(uint32_t seq) {
    if (done_len < DONE_RING) {
        done_ring[(uint8_t)(done_head + done_len) % DONE_RING] = seq;
        done_len++;
    }
}

void motion_halt(void) {
    /* Any context: the next tick steps nothing. */
    for (uint8_t k = 0; k < q_len && halted_len < QUEUE_MAX + 1; k++)
        halted_seq[halted_len++] = queue[(uint8_t)(q_head + k) % QUEUE_MAX].seq;
    q_len = 0;
    active = 0;
    motion_halted = 1;
}

void motion_clear(void) {
    board_lock();
    motion_halted = 0;
    board_unlock();
}

uint32_t motion_take_done(void) {
    uint32_t s = 0;
    board_lock();
    if (done_len) {
        s = done_ring[done_head];
        done_head = (uint8_t)((done_head + 1) % DONE_RING);
        done_len--;
    }
    board_unlock();
    return s;
}

uint32_t motion_take_halted(void) {
    uint32_t s = 0;
    board_lock();
    if (halted_len) s = halted_seq[--halted_len];
    board_unlock();
    return s;
}

static void begin(void) {
    const segment_t *s = &queue[q_head];
    m_done = 0;
    acc = 0;
    phase = 0;
    accel_steps = 0;
    if (s->home) {
        home_axis = 0;
        home_travel = 0;
        m_total = 0;
        v = (uint32_t)((HOMING_STEPS_S * 65536ULL) / TICK_HZ);
        active = 1;
        return;
    }
    negative = s->negative;
    m_total = s->m_total;
    v_max = s->v_max;
    a = s->a;
    for (uint8_t i = 0; i < AXES; i++) {
        n_steps[i] = s->n_steps[i];
        err[i] = (int32_t)(m_total / 2);
    }
    v = a;
    active = 1;
}

static void finish(void) {
    push_done(queue[q_head].seq);
    q_head = (uint8_t)((q_head + 1) % QUEUE_MAX);
    q_len--;
    active = 0;
}

/* Homing, one axis after the other, at HOMING_STEPS_S: each axis' reference is the edge
 * of a flag that covers the negative half of its travel (pressed at and below 0), so its
 * side is known wherever the axis is: off the flag upward if on it, then down onto the
 * edge, always approached from above. */
static void home_tick(void) {
    acc += v;
    if (acc < 65536UL) return;
    acc -= 65536UL;
    if (home_axis >= AXES) { finish(); return; }
    uint8_t bit = (uint8_t)(1 << home_axis);
    uint8_t pressed = board_switch(home_axis);
    if (home_travel == 0) home_up = pressed; /* on the flag: off it first */
    if (home_up && !pressed) home_up = 0;
    if (!home_up && pressed) {
        motion_pos[home_axis] = 0; /* the reference */
        home_axis++;
        home_travel = 0;
        return;
    }
    uint32_t travel = (uint32_t)((max_u[home_axis] - min_u[home_axis]) / res_u[home_axis]) * 2;
    if (++home_travel > travel) {
        motion_home_failed = (uint8_t)(home_axis + 1);
        motion_halt();
        return;
    }
    board_step(bit, home_up ? 0 : bit);
    motion_pos[home_axis] += home_up ? 1 : -1;
}

void motion_tick(void) {
    motion_ticks++;
    if (motion_halted) return;
    if (!active) {
        if (!q_len) return;
        begin();
    }
    if (queue[q_head].home) { home_tick(); return; }
    if (m_done >= m_total) { finish(); return; }
    acc += v;
    if (acc >= 65536UL) {
        acc -= 65536UL;
        uint8_t mask = 0;
        for (uint8_t i = 0; i < AXES; i++) {
            err[i] += (int32_t)n_steps[i];
            if (err[i] >= (int32_t)m_total) {
                err[i] -= (int32_t)m_total;
                mask |= (uint8_t)(1 << i);
                motion_pos[i] += (negative & (1 << i)) ? -1 : 1;
            }
        }
        if (mask) board_step(mask, negative);
        m_done++;
        if (phase == 0 && m_done >= m_total / 2) phase = 2; /* a triangle: never reached v_max */
        if (phase == 1 && m_total - m_done <= accel_steps) phase = 2;
    }
    if (phase == 0) {
        v += a;
        if (v >= v_max) { v = v_max; phase = 1; accel_steps = m_done; }
    } else if (phase == 2) {
        v = v > 2 * a ? v - a : a;
    }
}
