/* Framing of PROTOCOL.md: CRC-16/CCITT (versions 2, 3) or XOR (version 1), both ways. */
#ifndef TA_PROTO_H
#define TA_PROTO_H

#include <stdint.h>

uint16_t crc16(const char *s, uint16_t n);

/* Version 3 signs HELLO and its answer inside (they travel in version 1's framing): the
 * body's last word is " crc=XXXX", the CRC-16 of what precedes it. */
#define SIGNATURE " crc="
/* Checks a body's signature and strips it in place: 1 it matched, 0 there is none, -1 it
 * is wrong. */
int8_t unsign(char *body);
/* Appends the signature of buf's len bytes (room for 9 more). Returns the new length. */
uint16_t sign(char *buf, uint16_t len);

/* Checks and strips the frame of a line (no newline) in place. Returns the body's length,
 * or -1 when the check is absent or wrong for that version. */
int16_t unframe(char *line, uint8_t len, uint8_t version);

/* Appends "*check\n" to the body at buf (len bytes, room for 7 more). Returns the new length. */
uint16_t frame(char *buf, uint16_t len, uint8_t version);

/* Fixed point: "-12.345678" -> micro-units; returns 0 when not a finite number of that form. */
uint8_t parse_micro(const char *s, int32_t *out);
/* micro-units -> "-12.345678"; returns the characters written (at most 12). */
uint8_t format_micro(char *out, int32_t v);
uint8_t parse_u32(const char *s, uint32_t *out);
uint8_t format_u32(char *out, uint32_t v);

#endif
