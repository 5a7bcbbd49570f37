/* The board layer: what the portable core needs of a board. One file per board
 * (board/host.c: a process on a pseudo-terminal; board/avr.c: ATmega2560 + RAMPS). */
#ifndef TA_BOARD_H
#define TA_BOARD_H

#include <stdint.h>

void board_init(void);
/* A byte for the host (queued by the core; the board drains its ring). */
void board_tx_kick(void);
/* Step pulses on the axes in mask, after setting each axis' direction (bit set: negative). */
void board_step(uint8_t mask, uint8_t negative);
void board_enable(uint8_t on);
/* The axis' reference switch (1: pressed). */
uint8_t board_switch(uint8_t axis);
void board_projector(uint8_t index, uint8_t on);
/* One pulse on the camera trigger output. */
void board_trigger(void);
/* Noise for the boot id (a counter kept in EEPROM, unset RAM, timer jitter...). */
uint32_t board_entropy(void);
/* Interrupts off/on around what the stepping interrupt also touches. */
void board_lock(void);
void board_unlock(void);

#endif
