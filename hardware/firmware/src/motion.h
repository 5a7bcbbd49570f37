/* Joint-space motion: a bounded queue of segments, each a trapezoid in master steps
 * (Bresenham over the axes, every axis within its own speed and acceleration), run one
 * tick at a time from the stepping interrupt; homing; the halt, callable from any
 * interrupt. Positions in steps. */
#ifndef TA_MOTION_H
#define TA_MOTION_H

#include <stdint.h>
#include "config.h"

typedef struct {
    uint32_t seq;
    uint8_t home;            /* 1: drive each axis to its switch, then set it to 0 */
    int32_t target[AXES];    /* steps */
    /* Worked out when queued (the main loop), not in the stepping interrupt: */
    uint32_t n_steps[AXES];
    uint8_t negative;
    uint32_t m_total, v_max, a; /* master steps; its speed (Q16 per tick) and acceleration */
} segment_t;

/* The mechanism, per axis, in micro-units (config.h): per step, speed, acceleration, limits. */
extern const int32_t res_u[AXES], speed_u[AXES], accel_u[AXES], min_u[AXES], max_u[AXES];

extern volatile int32_t motion_pos[AXES];    /* where the counts say each axis is */
extern volatile uint8_t motion_halted;       /* set by motion_halt, cleared by motion_clear */
extern volatile uint32_t motion_ticks;       /* ticks since boot (the clock) */

void motion_init(void);
/* Queue a segment; 0 when the queue is full. */
uint8_t motion_push(const segment_t *s);
uint8_t motion_queued(void);   /* segments waiting, the current one included */
uint8_t motion_busy(void);
/* The sequence number of the segment in progress (0: none). */
uint32_t motion_current(void);
/* Where the axes will be after every segment queued (steps). */
void motion_planned(int32_t out[AXES]);
/* Stop every axis at once and drop the queue (any context, interrupts included). */
void motion_halt(void);
void motion_clear(void);
/* One tick of the stepping interrupt. */
void motion_tick(void);
/* Finished segments, oldest first, for the main loop: the seq, or 0 if none. A halted
 * segment is reported through motion_take_halted. */
uint32_t motion_take_done(void);
uint32_t motion_take_halted(void);
/* Homing failed (no switch within twice the axis' travel): which axis + 1, else 0. */
extern volatile uint8_t motion_home_failed;

#endif
