/* The controller: PROTOCOL.md version 3 (versions 2 and 1 spoken) over a byte stream. */
#ifndef TA_CORE_H
#define TA_CORE_H

#include <stdint.h>

/* At each start: a new boot id, no session, every arm not homed; says "boot". */
void core_boot(void);
/* A byte from the host, in the UART's interrupt: "!" halts the motion there and then. */
void core_rx_isr(uint8_t byte);
/* The hardware stop input opened (its interrupt): halt, alarm hardstop. */
void core_hardstop_isr(void);
/* The main loop's work: lines received, replies due, heartbeat, motions finished. */
void core_poll(void);
/* The next byte for the host, or -1 (the board's UART drains these). */
int16_t core_tx_next(void);
uint8_t core_tx_pending(void);
/* The trigger's exposures so far (its pulses). */
extern volatile uint32_t core_exposures;
/* The tick that pulses the camera trigger (from the stepping interrupt). */
void core_tick(void);

#endif
