/* The pin map of the AVR build: Arduino Mega 2560 with a RAMPS 1.4 shield (the same table
 * is in docs/firmware.md). The gonio4 positioner's axes a, b, y, z on the X, Y, Z and E0
 * drivers; each axis' reference switch on an end-stop input (to ground, pull-up: pressed
 * reads low); the hardware stop on D19 (a normally-closed loop to ground: open reads high
 * and stops, in its interrupt); the projectors on the shield's MOSFET outputs; the camera
 * trigger on D4. */
#ifndef TA_PINS_RAMPS_H
#define TA_PINS_RAMPS_H

#include <avr/io.h>

/*                     a: X        b: Y        y: Z        z: E0 */
#define STEP_PORTS   { &PORTF,     &PORTF,     &PORTL,     &PORTA }
#define STEP_DDRS    { &DDRF,      &DDRF,      &DDRL,      &DDRA }
#define STEP_BITS    { PF0,        PF6,        PL3,        PA4 }    /* A0, A6, D46, D26 */
#define DIR_PORTS    { &PORTF,     &PORTF,     &PORTL,     &PORTA }
#define DIR_DDRS     { &DDRF,      &DDRF,      &DDRL,      &DDRA }
#define DIR_BITS     { PF1,        PF7,        PL1,        PA6 }    /* A1, A7, D48, D28 */
#define EN_PORTS     { &PORTD,     &PORTF,     &PORTK,     &PORTA }
#define EN_DDRS      { &DDRD,      &DDRF,      &DDRK,      &DDRA }
#define EN_BITS      { PD7,        PF2,        PK0,        PA2 }    /* D38, A2, A8, D24 (active low) */
#define SW_PINS      { &PINE,      &PINJ,      &PIND,      &PINE }
#define SW_PORTS     { &PORTE,     &PORTJ,     &PORTD,     &PORTE }
#define SW_BITS      { PE5,        PJ1,        PD3,        PE4 }    /* D3 X-min, D14 Y-min, D18 Z-min, D2 X-max */

#define HARDSTOP_PIN  PIND  /* D19 */
#define HARDSTOP_PORT PORTD
#define HARDSTOP_BIT  PD2

/* Projectors: D10, D9, D8 (the shield's MOSFETs), D7. */
#define PROJ_PORTS   { &PORTB,     &PORTH,     &PORTH,     &PORTH }
#define PROJ_DDRS    { &DDRB,      &DDRH,      &DDRH,      &DDRH }
#define PROJ_BITS    { PB4,        PH6,        PH5,        PH4 }

#define TRIGGER_PORT PORTG  /* D4 */
#define TRIGGER_DDR  DDRG
#define TRIGGER_BIT  PG5

#endif
