#include "proto.h"

#include <string.h>

uint16_t crc16(const char *s, uint16_t n) {
    uint16_t crc = 0xFFFF;
    for (uint16_t i = 0; i < n; i++) {
        crc ^= (uint16_t)(uint8_t)s[i] << 8;
        for (uint8_t b = 0; b < 8; b++)
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

static int8_t hexval(char c) {
    if (c >= '0' && c <= '9') return (int8_t)(c - '0');
    if (c >= 'A' && c <= 'F') return (int8_t)(c - 'A' + 10);
    return -1;
}

static uint8_t hex4(const char *s, uint16_t *out) {
    uint16_t v = 0;
    for (uint8_t i = 0; i < 4; i++) {
        int8_t h = hexval(s[i]);
        if (h < 0) return 0;
        v = (uint16_t)((v << 4) | (uint16_t)h);
    }
    *out = v;
    return 1;
}

int8_t unsign(char *body) {
    char *sig = 0;
    for (char *p = strstr(body, SIGNATURE); p; p = strstr(p + 1, SIGNATURE)) sig = p;
    if (!sig) return 0;
    const char *hex = sig + sizeof SIGNATURE - 1;
    uint16_t want;
    if (strlen(hex) != 4 || !hex4(hex, &want)) return 0;
    if (crc16(body, (uint16_t)(sig - body)) != want) return -1;
    *sig = 0;
    return 1;
}

uint16_t sign(char *buf, uint16_t len) {
    static const char hex[] = "0123456789ABCDEF";
    uint16_t c = crc16(buf, len);
    for (const char *p = SIGNATURE; *p; p++) buf[len++] = *p;
    for (int8_t s = 12; s >= 0; s -= 4) buf[len++] = hex[(c >> s) & 0xF];
    return len;
}

int16_t unframe(char *line, uint8_t len, uint8_t version) {
    if (len && line[len - 1] == '\r') len--;
    int16_t star = -1;
    for (int16_t i = (int16_t)len - 1; i >= 0; i--)
        if (line[i] == '*') { star = i; break; }
    if (star < 0) return -1;
    const char *cs = line + star + 1;
    uint8_t ncs = (uint8_t)(len - star - 1);
    if (version >= 2) {
        uint16_t want;
        if (ncs != 4 || !hex4(cs, &want)) return -1;
        if (crc16(line, (uint16_t)star) != want) return -1;
    } else {
        if (ncs == 0 || ncs > 3) return -1;
        uint16_t want = 0;
        for (uint8_t i = 0; i < ncs; i++) {
            if (cs[i] < '0' || cs[i] > '9') return -1;
            want = (uint16_t)(want * 10 + (uint16_t)(cs[i] - '0'));
        }
        uint8_t x = 0;
        for (int16_t i = 0; i < star; i++) x ^= (uint8_t)line[i];
        if (x != want) return -1;
    }
    for (int16_t i = 0; i < star; i++)
        if ((uint8_t)line[i] < 0x20 || (uint8_t)line[i] > 0x7e) return -1;
    line[star] = 0;
    return star;
}

uint16_t frame(char *buf, uint16_t len, uint8_t version) {
    buf[len++] = '*';
    if (version >= 2) {
        static const char hex[] = "0123456789ABCDEF";
        uint16_t c = crc16(buf, (uint16_t)(len - 1));
        for (int8_t s = 12; s >= 0; s -= 4) buf[len++] = hex[(c >> s) & 0xF];
    } else {
        uint8_t x = 0;
        for (uint16_t i = 0; i + 1 < len; i++) x ^= (uint8_t)buf[i];
        len = (uint16_t)(len + format_u32(buf + len, x));
    }
    buf[len++] = '\n';
    return len;
}

uint8_t parse_micro(const char *s, int32_t *out) {
    uint8_t neg = 0, digits = 0, frac = 0, dot = 0;
    int64_t v = 0;
    if (*s == '-') { neg = 1; s++; }
    else if (*s == '+') s++;
    for (; *s; s++) {
        if (*s == '.') {
            if (dot) return 0;
            dot = 1;
            continue;
        }
        if (*s < '0' || *s > '9') return 0;
        if (dot) {
            if (frac == 6) continue; /* finer than a micro-unit: dropped */
            frac++;
        }
        v = v * 10 + (*s - '0');
        digits++;
        if (v > 2000000000000LL) return 0; /* beyond int32 micro-units once scaled */
    }
    if (!digits) return 0;
    while (frac < 6) { v *= 10; frac++; }
    if (v > 2147483647LL) return 0;
    *out = neg ? (int32_t)-v : (int32_t)v;
    return 1;
}

uint8_t format_u32(char *out, uint32_t v) {
    char tmp[10];
    uint8_t n = 0, k = 0;
    do { tmp[n++] = (char)('0' + v % 10); v /= 10; } while (v);
    while (n) out[k++] = tmp[--n];
    return k;
}

uint8_t format_micro(char *out, int32_t v) {
    uint8_t k = 0;
    uint32_t u = v < 0 ? (uint32_t)(-(int64_t)v) : (uint32_t)v;
    if (v < 0) out[k++] = '-';
    k = (uint8_t)(k + format_u32(out + k, u / 1000000UL));
    out[k++] = '.';
    uint32_t f = u % 1000000UL;
    for (uint32_t d = 100000UL; d; d /= 10) out[k++] = (char)('0' + (f / d) % 10);
    return k;
}

uint8_t parse_u32(const char *s, uint32_t *out) {
    uint32_t v = 0;
    if (!*s) return 0;
    for (; *s; s++) {
        if (*s < '0' || *s > '9') return 0;
        if (v > 429496728UL) return 0;
        v = v * 10 + (uint32_t)(*s - '0');
    }
    *out = v;
    return 1;
}
