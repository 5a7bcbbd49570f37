/* A simavr harness for the AVR build (tests only: simavr is GPL-3 and stays out of the
 * product). It runs trussalign-fw.elf on a simulated ATmega2560 at 16 MHz, no faster than
 * real time, with USART0 bridged to a pseudo-terminal (its path on the first line of
 * stdout), and at the pins: counts each axis' step edges by its direction pin, keeps the
 * mechanism's position from them, presses each reference switch at position <= 0, drives
 * the hardware stop input, follows the projector and camera trigger outputs, and pulls
 * the reset line, all through the shared pins file the
 * host build also uses (hardware/firmware/board/pins.h). It can also lose received bytes
 * (--drop-rx P: a line loses one byte with probability P), between the pty and the
 * USART, as a noisy line does.
 *
 *   harness FIRMWARE.elf --pins FILE [--drop-rx P]
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>

#include "../../hardware/firmware/board/drop.h"
#include "../../hardware/firmware/board/pins.h"

static avr_t *avr;
static volatile pins_t *pins;
static int master;
static int xon = 1;
static volatile sig_atomic_t stop_asked;
static double drop_rx;

/* The RAMPS map (board/pins_ramps.h): step, direction and switch per axis. */
static const char step_port[4] = {'F', 'F', 'L', 'A'};
static const int step_bit[4] = {0, 6, 3, 4};
static const char dir_port[4] = {'F', 'F', 'L', 'A'};
static const int dir_bit[4] = {1, 7, 1, 6};
static const char sw_port[4] = {'E', 'J', 'D', 'E'};
static const int sw_bit[4] = {5, 1, 3, 4};
static int dir_state[4], step_state[4];
static int switch_state[4] = {-1, -1, -1, -1};
static avr_irq_t *switch_irq[4], *hardstop_irq, *uart_in;
static uint32_t hardstop_was;

/* What drives each input pin from outside, per port (the firmware's pull-ups do not
 * override it): the switches (pressed: to ground) and the stop loop (closed: low). */
static void drive_inputs(void) {
    const char ports[] = "EJD";
    for (int k = 0; k < 3; k++) {
        uint8_t mask = 0, value = 0;
        for (int i = 0; i < 4; i++)
            if (sw_port[i] == ports[k]) {
                mask |= (uint8_t)(1 << sw_bit[i]);
                if (switch_state[i] == 0) value |= (uint8_t)(1 << sw_bit[i]);
            }
        if (ports[k] == 'D') {
            mask |= 1 << 2;
            if (hardstop_was) value |= 1 << 2;
        }
        avr_ioport_external_t e = {.name = (unsigned long)ports[k], .mask = mask, .value = value};
        avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(ports[k]), &e);
    }
}

static void set_switches(void) {
    int changed = 0;
    for (int i = 0; i < 4; i++) {
        int pressed = pins->mechanism[i] <= 0;
        if (pressed != switch_state[i]) {
            switch_state[i] = pressed;
            avr_raise_irq(switch_irq[i], pressed ? 0 : 1); /* pressed: to ground */
            changed = 1;
        }
    }
    if (changed) drive_inputs();
}

static void on_step(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    int i = (int)(intptr_t)param;
    if (value && !step_state[i]) {
        if (dir_state[i]) { pins->mechanism[i]--; pins->edges_down[i]++; }
        else { pins->mechanism[i]++; pins->edges_up[i]++; }
        pins->last_edge_cycle_lo = (uint32_t)avr->cycle;
        pins->last_edge_cycle_hi = (uint32_t)(avr->cycle >> 32);
        set_switches();
    }
    step_state[i] = value != 0;
}

/* The projector outputs (D10, D9, D8, D7) and the camera trigger (D4). */
static const char proj_port[4] = {'B', 'H', 'H', 'H'};
static const int proj_bit[4] = {4, 6, 5, 4};

static void on_projector(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    uint32_t bit = 1u << (int)(intptr_t)param;
    pins->projectors = value ? pins->projectors | bit : pins->projectors & ~bit;
}

static int trigger_state;
static void on_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    if (value && !trigger_state) pins->triggers++;
    trigger_state = value != 0;
}

static void on_dir(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    dir_state[(int)(intptr_t)param] = value != 0;
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    uint8_t b = (uint8_t)value;
    if (write(master, &b, 1) < 0) { /* the host is not reading: the byte is lost, as on a line */ }
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 1; }
static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)value; (void)param;
    if (getenv("HARNESS_DEBUG")) fprintf(stderr, "xoff at %llu\n", (unsigned long long)avr->cycle);
    xon = 0;
}

static void on_signal(int sig) { (void)sig; stop_asked = 1; }

static double wall(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* simavr's own sleep (usleep for the cycles the AVR idles) would put the idle time on the
 * wall clock twice: the main loop below already holds the AVR to real time. */
static void no_wall_sleep(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }

int main(int argc, char **argv) {
    const char *elf = NULL, *pins_path = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--pins") && i + 1 < argc) pins_path = argv[++i];
        else if (!strcmp(argv[i], "--drop-rx") && i + 1 < argc) drop_rx = atof(argv[++i]);
        else elf = argv[i];
    }
    if (!elf || !pins_path) { fprintf(stderr, "usage: %s FIRMWARE.elf --pins FILE [--drop-rx P]\n", argv[0]); return 2; }
    int fd = open(pins_path, O_RDWR | O_CREAT, 0644);
    if (fd < 0 || ftruncate(fd, sizeof(pins_t))) { perror(pins_path); return 2; }
    pins = mmap(NULL, sizeof(pins_t), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    int out = dup(1);
    dup2(2, 1); /* simavr's loader talks on stdout; the pty's path is the first line there */
    if (elf_read_firmware(elf, &fw)) { fprintf(stderr, "%s: not an AVR ELF\n", elf); return 2; }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) return 2;
    avr_init(avr);
    fw.frequency = 16000000;
    avr_load_firmware(avr, &fw);
    avr->log = 0;
    avr->sleep = no_wall_sleep;
    fflush(stdout);
    dup2(out, 1);
    close(out);

    master = posix_openpt(O_RDWR | O_NOCTTY);
    grantpt(master);
    unlockpt(master);
    struct termios t;
    tcgetattr(master, &t);
    cfmakeraw(&t);
    tcsetattr(master, TCSANOW, &t);
    fcntl(master, F_SETFL, O_NONBLOCK);
    int keep = open(ptsname(master), O_RDWR | O_NOCTTY); /* the pty outlives each host */
    if (keep >= 0) { tcgetattr(keep, &t); cfmakeraw(&t); tcsetattr(keep, TCSANOW, &t); }

    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, NULL);
    for (int i = 0; i < 4; i++) {
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(step_port[i]), step_bit[i]), on_step,
                                (void *)(intptr_t)i);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(dir_port[i]), dir_bit[i]), on_dir,
                                (void *)(intptr_t)i);
        switch_irq[i] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(sw_port[i]), sw_bit[i]);
    }
    for (int i = 0; i < 4; i++)
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(proj_port[i]), proj_bit[i]), on_projector,
                                (void *)(intptr_t)i);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 5), on_trigger, NULL);
    hardstop_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    avr_raise_irq(hardstop_irq, 0); /* the stop loop closed */
    set_switches();
    drive_inputs();
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    srand((unsigned)time(NULL));
    printf("%s\n", ptsname(master));
    fflush(stdout);

    double t0 = wall();
    avr_cycle_count_t c0 = avr->cycle;
    avr_cycle_count_t next_byte = 0, next_check = 0;
    while (!stop_asked) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) { fprintf(stderr, "the AVR stopped (%d)\n", state); return 1; }
        /* One byte to the USART per byte time at 115200 baud (1389 cycles), when it can take it. */
        if (avr->cycle >= next_byte && xon) {
            uint8_t b;
            if (read(master, &b, 1) == 1) {
                next_byte = avr->cycle + 1389;
                if (drop_rx > 0 && b != '!' && b != '&' && drop_byte(b, drop_rx)) continue;
                if (b == '!') {
                    pins->estop_cycle_lo = (uint32_t)avr->cycle;
                    pins->estop_cycle_hi = (uint32_t)(avr->cycle >> 32);
                }
                avr_raise_irq(uart_in, b);
            } else {
                next_byte = avr->cycle + 1389;
            }
        }
        if (avr->cycle >= next_check) { /* every millisecond (a sleeping AVR skips cycles) */
            next_check = avr->cycle + 16000;
            if (pins->hardstop != hardstop_was) {
                hardstop_was = pins->hardstop;
                avr_raise_irq(hardstop_irq, pins->hardstop ? 1 : 0);
                drive_inputs();
            }
            if (pins->reset) { /* the reset line: a real restart, the mechanism where it was */
                pins->reset = 0;
                avr_reset(avr);
                t0 = wall(); /* its cycle count starts again from 0 */
                c0 = avr->cycle;
                next_byte = next_check = 0;
                /* Its pins read as at power-up: every input driven again, each through a
                 * change (simavr passes only changes on to the port). */
                for (int i = 0; i < 4; i++) {
                    int pressed = pins->mechanism[i] <= 0;
                    avr_raise_irq(switch_irq[i], pressed ? 1 : 0);
                    switch_state[i] = -1;
                }
                set_switches();
                avr_raise_irq(hardstop_irq, hardstop_was ? 0 : 1);
                avr_raise_irq(hardstop_irq, hardstop_was ? 1 : 0);
                drive_inputs();
                xon = 1;
            }
            /* No faster than real time: the firmware's clock is the host's too (heartbeat). */
            double ahead = (double)(avr->cycle - c0) / 16e6 - (wall() - t0);
            if (ahead > 0.002) {
                struct timespec nap = {0, (long)(ahead * 1e9)};
                nanosleep(&nap, NULL);
            }
        }
    }
    return 0;
}
