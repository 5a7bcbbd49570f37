/* A noisy line for tests (--drop-rx P): each received line loses one of its first 40
 * bytes with probability P, its newline never (the simulator's drop_rx). Shared by the
 * host build and the simavr harness. */
#ifndef TA_DROP_H
#define TA_DROP_H

#include <stdint.h>
#include <stdlib.h>

static int drop_at = -1, drop_pos;

/* Whether byte b of the stream is lost. */
static inline int drop_byte(uint8_t b, double p) {
    if (b == '\n') {
        drop_pos = 0;
        drop_at = (double)rand() / RAND_MAX < p ? rand() % 40 : -1;
        return 0;
    }
    return drop_pos++ == drop_at;
}

#endif
