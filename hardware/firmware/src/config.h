/* Bounds and the reference mechanism, in one place: every buffer is static and sized here. */
#ifndef TA_CONFIG_H
#define TA_CONFIG_H

#include <stdint.h>

#define FW_BUILD "trussalign-fw-1"

#ifndef ARM_LABEL
#define ARM_LABEL "L" /* the arm this board drives (make ARM=K for the other) */
#endif
#ifndef PROJECTORS
#define PROJECTORS "L1,L2,K1,K2" /* the projector outputs, in pin order (at most 4) */
#endif
#define N_PROJ_MAX 4

#define LINE_MAX 160      /* one received line, framing included; longer: rs */
#define RX_RING 128       /* bytes between the UART interrupt and the main loop (power of 2) */
#define TX_RING 512       /* replies waiting for the UART (power of 2) */
#define REPLY_MAX 440     /* one reply line (CAPS is the longest) */
#define OUTCOMES 64       /* outcomes remembered (sequence numbers) */
#define QUEUE_MAX 8       /* motions queued */
#define AXES 4            /* gonio4: a, b (deg), y, z (mm) */
#define TICK_HZ 10000UL   /* the stepping interrupt's rate */
#define DEFAULT_HEARTBEAT_MS 250

/* Positions travel in micro-units (1e-6 deg or mm) as int32; the mechanism in steps. */
#define MICRO 1000000L
/* Per axis: micro-units per step, soft limits, speed and acceleration (units/s, /s^2). */
#define AXIS_RES_U {1000L, 1000L, 2500L, 2500L}                       /* 0.001 deg, 0.0025 mm */
#define AXIS_MIN_U {-10000000L, -10000000L, -60000000L, -60000000L}
#define AXIS_MAX_U {10000000L, 10000000L, 60000000L, 60000000L}
#define AXIS_SPEED_U {5000000L, 5000000L, 20000000L, 20000000L}      /* 5 deg/s, 20 mm/s */
#define AXIS_ACCEL_U {100000000L, 100000000L, 400000000L, 400000000L} /* 100 deg/s^2, 400 mm/s^2 */
#define HOMING_STEPS_S 4000L  /* each axis creeps to its reference edge at this many steps/s */
#define MAX_STEP_U 10000000L  /* the largest change of one axis in one move: 10 deg or 10 mm */

#endif
