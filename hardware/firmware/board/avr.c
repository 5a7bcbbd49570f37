/* The AVR build: ATmega2560 at 16 MHz (Arduino Mega 2560) with a RAMPS 1.4 shield
 * (board/pins_ramps.h). USART0 at 115200 baud: its receive interrupt hands each byte to
 * the core, which acts on "!" there and then; Timer1 ticks the stepping at TICK_HZ and
 * reads the hardware stop input first, every tick (100 us), in that interrupt: an open
 * stop loop halts the axes before the next step. Between interrupts with nothing to send,
 * the CPU idles (sleep mode idle). Static memory only. */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "../src/board.h"
#include "../src/config.h"
#include "../src/core.h"
#include "../src/motion.h"
#include "pins_ramps.h"

static volatile uint8_t *const step_port[AXES] = STEP_PORTS;
static volatile uint8_t *const step_ddr[AXES] = STEP_DDRS;
static const uint8_t step_bit[AXES] = STEP_BITS;
static volatile uint8_t *const dir_port[AXES] = DIR_PORTS;
static volatile uint8_t *const dir_ddr[AXES] = DIR_DDRS;
static const uint8_t dir_bit[AXES] = DIR_BITS;
static volatile uint8_t *const en_port[AXES] = EN_PORTS;
static volatile uint8_t *const en_ddr[AXES] = EN_DDRS;
static const uint8_t en_bit[AXES] = EN_BITS;
static volatile uint8_t *const sw_pin[AXES] = SW_PINS;
static volatile uint8_t *const sw_port[AXES] = SW_PORTS;
static const uint8_t sw_bit[AXES] = SW_BITS;
static volatile uint8_t *const proj_port[N_PROJ_MAX] = PROJ_PORTS;
static volatile uint8_t *const proj_ddr[N_PROJ_MAX] = PROJ_DDRS;
static const uint8_t proj_bit[N_PROJ_MAX] = PROJ_BITS;

static uint32_t EEMEM boot_count;
static uint32_t noise __attribute__((section(".noinit")));
static uint8_t sreg_saved;

void board_init(void) {
    for (uint8_t i = 0; i < AXES; i++) {
        *step_ddr[i] |= (uint8_t)(1 << step_bit[i]);
        *dir_ddr[i] |= (uint8_t)(1 << dir_bit[i]);
        *en_ddr[i] |= (uint8_t)(1 << en_bit[i]);
        *sw_port[i] |= (uint8_t)(1 << sw_bit[i]); /* pull-up: a switch to ground reads low when pressed */
    }
    for (uint8_t i = 0; i < N_PROJ_MAX; i++) *proj_ddr[i] |= (uint8_t)(1 << proj_bit[i]);
    TRIGGER_DDR |= (uint8_t)(1 << TRIGGER_BIT);
    HARDSTOP_PORT |= (uint8_t)(1 << HARDSTOP_BIT); /* pull-up: the closed loop holds it low */
    /* USART0, 115200 8N1, double speed (UBRR 16: 2.1 % as the Arduino core does). */
    UCSR0A = (uint8_t)(1 << U2X0);
    UBRR0 = 16;
    UCSR0B = (uint8_t)((1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0));
    UCSR0C = (uint8_t)((1 << UCSZ01) | (1 << UCSZ00));
    /* Timer1, CTC, prescaler 8: 16 MHz / 8 / 200 = 10 kHz. */
    TCCR1A = 0;
    TCCR1B = (uint8_t)((1 << WGM12) | (1 << CS11));
    OCR1A = (uint16_t)(F_CPU / 8 / TICK_HZ - 1);
    TIMSK1 = (uint8_t)(1 << OCIE1A);
    set_sleep_mode(SLEEP_MODE_IDLE); /* the UART and the timers run on */
}

void board_tx_kick(void) {}

void board_step(uint8_t mask, uint8_t negative) {
    for (uint8_t i = 0; i < AXES; i++) {
        if (!(mask & (1 << i))) continue;
        if (negative & (1 << i)) *dir_port[i] |= (uint8_t)(1 << dir_bit[i]);
        else *dir_port[i] &= (uint8_t)~(1 << dir_bit[i]);
    }
    for (uint8_t i = 0; i < AXES; i++)
        if (mask & (1 << i)) *step_port[i] |= (uint8_t)(1 << step_bit[i]);
    __builtin_avr_delay_cycles(16); /* >= 1 us high, as the A4988 and DRV8825 ask */
    for (uint8_t i = 0; i < AXES; i++)
        if (mask & (1 << i)) *step_port[i] &= (uint8_t)~(1 << step_bit[i]);
}

void board_enable(uint8_t on) {
    for (uint8_t i = 0; i < AXES; i++) {
        if (on) *en_port[i] &= (uint8_t)~(1 << en_bit[i]);
        else *en_port[i] |= (uint8_t)(1 << en_bit[i]);
    }
}

uint8_t board_switch(uint8_t axis) { return !(*sw_pin[axis] & (1 << sw_bit[axis])); }

void board_projector(uint8_t index, uint8_t on) {
    if (index >= N_PROJ_MAX) return;
    if (on) *proj_port[index] |= (uint8_t)(1 << proj_bit[index]);
    else *proj_port[index] &= (uint8_t)~(1 << proj_bit[index]);
}

void board_trigger(void) {
    TRIGGER_PORT |= (uint8_t)(1 << TRIGGER_BIT);
    __builtin_avr_delay_cycles(160); /* a 10 us pulse */
    TRIGGER_PORT &= (uint8_t)~(1 << TRIGGER_BIT);
}

uint32_t board_entropy(void) {
    /* A boot counter in EEPROM (never the same twice on one board) mixed with what the
     * RAM held at power-up and the timer's phase. */
    uint32_t n = eeprom_read_dword(&boot_count) + 1;
    eeprom_write_dword(&boot_count, n);
    uint32_t x = n * 2654435761UL ^ noise ^ ((uint32_t)TCNT1 << 16);
    x ^= x >> 15;
    x *= 0x2c1b3c6dUL;
    x ^= x >> 12;
    return x;
}

void board_lock(void) {
    sreg_saved = SREG;
    cli();
}

void board_unlock(void) { SREG = sreg_saved; }

ISR(USART0_RX_vect) { core_rx_isr(UDR0); }

ISR(TIMER1_COMPA_vect) {
    if (HARDSTOP_PIN & (1 << HARDSTOP_BIT)) core_hardstop_isr(); /* the stop loop is open */
    motion_tick();
    core_tick();
}

int main(void) {
    MCUSR = 0;
    wdt_disable();
    board_init();
    sei();
    core_boot();
    for (;;) {
        core_poll();
        while ((UCSR0A & (1 << UDRE0)) && core_tx_pending()) UDR0 = (uint8_t)core_tx_next();
        /* Nothing to send: idle until the next interrupt (a byte in, or the tick within
         * 100 us), whose work the next poll does. Every flag the poll reads is set by one. */
        if (!core_tx_pending()) sleep_mode();
    }
}
