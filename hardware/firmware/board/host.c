/* The host build: the portable core as a process, its serial on a pseudo-terminal, its
 * step "pins" counted into a file the tests read (board/pins.h), time from the monotonic
 * clock at TICK_HZ. SIGUSR1 restarts the controller (its state, not the process: the port
 * stays, as a board behind a USB-serial chip after a watchdog reset).
 *
 *   trussalign-fw-host --pins FILE [--drop-rx P]   (P: a line loses one byte, a fault for tests)
 * prints the pty's path on its first line. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/random.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../src/board.h"
#include "../src/config.h"
#include "../src/core.h"
#include "../src/motion.h"
#include "drop.h"
#include "pins.h"

static volatile pins_t *pins;
static int master = -1;
static volatile sig_atomic_t restart_asked, stop_asked;
static double drop_rx;

void board_init(void) {}
void board_tx_kick(void) {}
void board_enable(uint8_t on) { (void)on; }
void board_lock(void) {}
void board_unlock(void) {}

void board_step(uint8_t mask, uint8_t negative) {
    for (uint8_t i = 0; i < 4; i++) {
        if (!(mask & (1 << i))) continue;
        if (negative & (1 << i)) { pins->mechanism[i]--; pins->edges_down[i]++; }
        else { pins->mechanism[i]++; pins->edges_up[i]++; }
    }
}

uint8_t board_switch(uint8_t axis) { return pins->mechanism[axis] <= 0; }

void board_projector(uint8_t index, uint8_t on) {
    pins->projectors = on ? pins->projectors | (1u << index) : pins->projectors & ~(1u << index);
}

void board_trigger(void) { pins->triggers++; }

uint32_t board_entropy(void) {
    uint32_t v = 0;
    if (getrandom(&v, sizeof v, 0) != sizeof v) v = (uint32_t)time(NULL) ^ (uint32_t)getpid();
    return v;
}

static void on_signal(int sig) {
    if (sig == SIGUSR1) restart_asked = 1;
    else stop_asked = 1;
}

static uint64_t now_ticks(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * TICK_HZ + (uint64_t)ts.tv_nsec / (1000000000UL / TICK_HZ);
}

static volatile pins_t *map_pins(const char *path) {
    int fd = open(path, O_RDWR | O_CREAT, 0644);
    if (fd < 0 || ftruncate(fd, sizeof(pins_t)) != 0) { perror(path); exit(2); }
    void *p = mmap(NULL, sizeof(pins_t), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    if (p == MAP_FAILED) { perror("mmap"); exit(2); }
    close(fd);
    return (volatile pins_t *)p;
}

int main(int argc, char **argv) {
    const char *pins_path = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--pins") && i + 1 < argc) pins_path = argv[++i];
        else if (!strcmp(argv[i], "--drop-rx") && i + 1 < argc) drop_rx = atof(argv[++i]);
        else { fprintf(stderr, "usage: %s --pins FILE [--drop-rx P]\n", argv[0]); return 2; }
    }
    if (!pins_path) { fprintf(stderr, "%s: --pins FILE is needed\n", argv[0]); return 2; }
    pins = map_pins(pins_path);
    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master)) { perror("pty"); return 2; }
    struct termios t;
    tcgetattr(master, &t);
    cfmakeraw(&t);
    tcsetattr(master, TCSANOW, &t);
    fcntl(master, F_SETFL, O_NONBLOCK);
    /* Keep the slave open ourselves, so that a host closing it does not hang up the pty. */
    int keep = open(ptsname(master), O_RDWR | O_NOCTTY);
    if (keep >= 0) { tcgetattr(keep, &t); cfmakeraw(&t); tcsetattr(keep, TCSANOW, &t); }
    signal(SIGUSR1, on_signal);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    srand(board_entropy());
    board_init();
    core_boot();
    printf("%s\n", ptsname(master));
    fflush(stdout);
    uint64_t next = now_ticks();
    while (!stop_asked) {
        if (restart_asked) { restart_asked = 0; core_boot(); }
        uint8_t buf[256];
        ssize_t n = read(master, buf, sizeof buf);
        for (ssize_t i = 0; i < n; i++) {
            if (drop_rx > 0 && buf[i] != '!' && buf[i] != '&' && drop_byte(buf[i], drop_rx)) continue;
            core_rx_isr(buf[i]);
        }
        if (pins->hardstop) core_hardstop_isr(); /* while the loop is open, as the AVR reads it each tick */
        uint64_t due = now_ticks();
        if (due - next > TICK_HZ) next = due - TICK_HZ; /* a stalled process catches up a second at most */
        for (; next < due; next++) { motion_tick(); core_tick(); }
        core_poll();
        uint8_t out[256];
        size_t k = 0;
        int16_t b;
        while (k < sizeof out && (b = core_tx_next()) >= 0) out[k++] = (uint8_t)b;
        for (size_t off = 0; off < k;) {
            ssize_t w = write(master, out + off, k - off);
            if (w > 0) off += (size_t)w;
            else if (errno != EAGAIN) break;
        }
        if (n <= 0) { /* nothing received: a tenth of a millisecond's nap, a tick */
            struct timespec nap = {0, 100000};
            nanosleep(&nap, NULL);
        }
    }
    return 0;
}
