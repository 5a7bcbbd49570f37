/* The host build's "pins": a small file, shared with the tests, that holds the mechanism
 * (each axis' real position in steps, which a controller's restart does not change), the
 * step edges counted per axis and direction, and the inputs a test drives. The simavr
 * harness (tests/firmware/harness.c) keeps the same layout for the AVR build. */
#ifndef TA_PINS_H
#define TA_PINS_H

#include <stdint.h>

typedef struct {
    int32_t mechanism[4];    /* steps; each reference switch is pressed at <= 0 */
    uint32_t edges_up[4];    /* step edges with the direction pin positive */
    uint32_t edges_down[4];
    uint32_t hardstop;       /* written by the test: 1 opens the hardware stop input */
    uint32_t projectors;     /* the outputs, a bit each */
    uint32_t triggers;       /* camera trigger pulses */
    uint32_t last_edge_cycle_lo, last_edge_cycle_hi; /* AVR: the cycle of the last step edge */
    uint32_t estop_cycle_lo, estop_cycle_hi;         /* AVR: the cycle the "!" byte reached the UART */
    uint32_t reset;          /* written by the test: 1 pulls the reset line (a restart) */
} pins_t;

#endif
