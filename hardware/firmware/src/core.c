/* The controller's protocol: framing, sequence numbers and their outcomes (exactly once),
 * the commands of PROTOCOL.md version 3, the realtime stop, the dead-man heartbeat. */
#include <string.h>

#include "board.h"
#include "config.h"
#include "core.h"
#include "motion.h"
#include "proto.h"

enum { S_UNKNOWN = 0, S_QUEUED, S_MOVING, S_DONE, S_REFUSED, S_CANCELLED };
static const char *const state_names[] = {"unknown", "queued", "moving", "done", "refused", "cancelled"};

typedef struct {
    uint32_t seq;
    uint8_t state;
    uint8_t code; /* the err code of a refused one (its repeat), 0 for ok */
} outcome_t;

static outcome_t outcomes[OUTCOMES];
static uint8_t out_next;

static const char *const proj_names = PROJECTORS;

/* Received bytes: the UART interrupt writes, the main loop reads. */
static volatile uint8_t rx[RX_RING];
static volatile uint8_t rx_head, rx_tail;
static char line[LINE_MAX + 1];
static uint8_t line_len, line_overflow;
/* Replies: the main loop writes, the board's UART reads. */
static volatile uint8_t tx[TX_RING];
static volatile uint16_t tx_head, tx_tail;
static char reply[REPLY_MAX + 8];
static uint16_t reply_len;

static char boot_id[9];
static uint8_t session, protocol, homed;
static uint32_t home_seq;
static uint32_t last_seq, last_done;
static uint16_t heartbeat_ms;
static volatile uint32_t heard_tick;
static volatile uint8_t estop_pending, hardstop_pending;
static uint8_t alarm; /* 0 none, else the reason below */
enum { A_NONE = 0, A_ESTOP, A_HEARTBEAT, A_HARDSTOP, A_HOMING };
static const char *const alarm_names[] = {"-", "estop", "heartbeat", "hardstop", "homing"};
static uint8_t proj_on;
volatile uint32_t core_exposures;
static volatile uint32_t trigger_period_ticks, trigger_count;

/* ----- replies ------------------------------------------------------------------------ */
static void put(const char *s) {
    while (*s && reply_len < REPLY_MAX) reply[reply_len++] = *s++;
}
static void put_u32(uint32_t v) {
    if (reply_len + 10 < REPLY_MAX) reply_len = (uint16_t)(reply_len + format_u32(reply + reply_len, v));
}
static void put_micro(int32_t v) {
    if (reply_len + 12 < REPLY_MAX) reply_len = (uint16_t)(reply_len + format_micro(reply + reply_len, v));
}
static void begin_reply(const char *kind, uint32_t seq) {
    reply_len = 0;
    put(kind);
    put(" N");
    put_u32(seq);
}
static void send_reply(uint8_t version) {
    reply_len = frame(reply, reply_len, version);
    for (uint16_t i = 0; i < reply_len; i++) {
        uint16_t next = (uint16_t)((tx_head + 1) & (TX_RING - 1));
        if (next == tx_tail) break; /* full: the rest is lost, as on a line; the host asks again */
        tx[tx_head] = (uint8_t)reply[i];
        tx_head = next;
    }
    board_tx_kick();
}

int16_t core_tx_next(void) {
    if (tx_tail == tx_head) return -1;
    uint8_t b = tx[tx_tail];
    tx_tail = (uint16_t)((tx_tail + 1) & (TX_RING - 1));
    return b;
}
uint8_t core_tx_pending(void) { return tx_tail != tx_head; }

/* ----- outcomes --------------------------------------------------------------------------- */
static outcome_t *find(uint32_t seq) {
    for (uint8_t i = 0; i < OUTCOMES; i++)
        if (outcomes[i].seq == seq && seq) return &outcomes[i];
    return 0;
}
static outcome_t *remember(uint32_t seq, uint8_t state, uint8_t code) {
    outcome_t *o = find(seq);
    if (!o) {
        o = &outcomes[out_next];
        out_next = (uint8_t)((out_next + 1) % OUTCOMES);
    }
    o->seq = seq;
    o->state = state;
    o->code = code;
    return o;
}

static void ok(uint32_t seq) {
    begin_reply("ok", seq);
    send_reply(protocol);
}
static void err(uint32_t seq, uint8_t code, const char *text) {
    remember(seq, S_REFUSED, code);
    begin_reply("err", seq);
    put(" E");
    put_u32(code);
    put(" ");
    put(text);
    send_reply(protocol);
}
static void done_line(uint32_t seq) {
    begin_reply("done", seq);
    send_reply(protocol);
}
static void alarm_line(uint8_t reason) {
    reply_len = 0;
    put("alarm ");
    put(alarm_names[reason]);
    send_reply(protocol);
}

/* ----- start --------------------------------------------------------------------------- */
void core_boot(void) {
    static const char hex[] = "0123456789abcdef";
    uint32_t id = board_entropy();
    for (uint8_t i = 0; i < 8; i++) boot_id[i] = hex[(id >> (28 - 4 * i)) & 0xF];
    boot_id[8] = 0;
    memset(outcomes, 0, sizeof outcomes);
    out_next = 0;
    motion_init();
    session = 0;
    protocol = 1;
    homed = 0;
    last_seq = last_done = 0;
    heartbeat_ms = 0;
    alarm = A_NONE;
    estop_pending = hardstop_pending = 0;
    line_len = line_overflow = 0;
    proj_on = 0;
    for (uint8_t i = 0; i < N_PROJ_MAX; i++) board_projector(i, 0);
    trigger_period_ticks = 0;
    board_enable(1);
    reply_len = 0;
    put("boot ");
    put(boot_id);
    put(" build=" FW_BUILD);
    send_reply(1);
}

/* ----- realtime ----------------------------------------------------------------------------- */
void core_rx_isr(uint8_t byte) {
    if (byte == '!') { /* the emergency stop: acted on here, before any line */
        motion_halt();
        estop_pending = 1;
        return;
    }
    if (byte == '&') { heard_tick = motion_ticks; return; }
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_RING - 1));
    if (next != rx_tail) { rx[rx_head] = byte; rx_head = next; }
}

void core_hardstop_isr(void) {
    motion_halt();
    hardstop_pending = 1;
}

void core_tick(void) {
    if (trigger_period_ticks && ++trigger_count >= trigger_period_ticks) {
        trigger_count = 0;
        board_trigger();
        core_exposures++;
    }
}

/* ----- commands ------------------------------------------------------------------------- */
#define MAX_ARGS 8
static char *argv_[MAX_ARGS];
static uint8_t argc_;

static uint8_t is_arm(const char *s) { return strcmp(s, ARM_LABEL) == 0; }

static int8_t projector_index(const char *name) {
    const char *p = proj_names;
    int8_t k = 0;
    while (*p) {
        const char *q = p;
        while (*q && *q != ',') q++;
        if ((size_t)(q - p) == strlen(name) && strncmp(p, name, (size_t)(q - p)) == 0) return k;
        k++;
        p = *q ? q + 1 : q;
    }
    return -1;
}

static uint32_t ticks_now(void) {
    board_lock();
    uint32_t t = motion_ticks;
    board_unlock();
    return t;
}

static void put_position(void) {
    int32_t pos[AXES];
    board_lock();
    for (uint8_t i = 0; i < AXES; i++) pos[i] = motion_pos[i];
    board_unlock();
    for (uint8_t i = 0; i < AXES; i++) {
        if (i) put(",");
        put_micro(pos[i] * res_u[i]);
    }
}

static void put_list(const int32_t *v, uint8_t per_step) {
    for (uint8_t i = 0; i < AXES; i++) {
        if (i) put(",");
        put_micro(per_step ? v[i] / res_u[i] : v[i]);
    }
}

static void cmd_hello(uint32_t seq) {
    uint32_t asked = 1;
    if (argc_ >= 1 && !parse_u32(argv_[0], &asked)) asked = 1;
    uint8_t chosen = asked >= 3 ? 3 : asked == 2 ? 2 : 1;
    heartbeat_ms = 0;
    if (chosen >= 3) {
        heartbeat_ms = DEFAULT_HEARTBEAT_MS;
        for (uint8_t i = 1; i < argc_; i++)
            if (strncmp(argv_[i], "heartbeat_ms=", 13) == 0) {
                uint32_t hb;
                if (parse_u32(argv_[i] + 13, &hb) && hb <= 10000) heartbeat_ms = (uint16_t)hb;
            }
    }
    begin_reply("ok", seq);
    put(" trussalign-fw protocol=");
    put_u32(chosen);
    put(" next=");
    put_u32(last_seq + 1);
    put(" arms=" ARM_LABEL " projectors=" PROJECTORS);
    if (chosen >= 3) {
        put(" boot=");
        put(boot_id);
        put(" build=" FW_BUILD " heartbeat_ms=");
        put_u32(heartbeat_ms);
        if (reply_len + 9 <= REPLY_MAX) reply_len = sign(reply, reply_len); /* far within it */
    }
    send_reply(1);
    protocol = chosen;
    session = 1;
    board_lock();
    heard_tick = motion_ticks;
    board_unlock();
}

static void cmd_status(uint32_t seq) {
    begin_reply("ok", seq);
    put(alarm ? " state=alarm" : motion_busy() ? " state=moving" : " state=idle");
    put(" done=");
    put_u32(last_done);
    put(" queue=");
    put_u32(motion_queued());
    put(" alarm=");
    put(alarm_names[alarm]);
    put(" " ARM_LABEL "=");
    put_position();
    put(" proj=");
    const char *p = proj_names;
    uint8_t k = 0;
    while (*p) {
        const char *q = p;
        while (*q && *q != ',') q++;
        if (k) put(",");
        for (const char *c = p; c < q; c++) { char s[2] = {*c, 0}; put(s); }
        put((proj_on >> k) & 1 ? ":1" : ":0");
        k++;
        p = *q ? q + 1 : q;
    }
    if (protocol >= 3) {
        put(" boot=");
        put(boot_id);
        put(homed ? " homed=" ARM_LABEL ":1" : " homed=" ARM_LABEL ":0");
        put(" exposures=");
        put_u32(core_exposures);
    }
    send_reply(protocol);
}

static void cmd_query(uint32_t seq) {
    uint32_t q;
    if (argc_ != 1 || !parse_u32(argv_[0], &q)) { err(seq, 3, "QUERY takes one sequence number"); return; }
    outcome_t *o = find(q);
    begin_reply("ok", seq);
    put(" seq=");
    put_u32(q);
    put(" state=");
    put(state_names[o ? o->state : S_UNKNOWN]);
    if (protocol >= 3) { put(" boot="); put(boot_id); }
    send_reply(protocol);
}

static void cmd_caps(uint32_t seq) {
    static const int32_t zero_centre[3] = {0, 0, 0};
    if (argc_ != 1 || !is_arm(argv_[0])) { err(seq, 3, "CAPS takes an arm (" ARM_LABEL ")"); return; }
    begin_reply("ok", seq);
    put(" arm=" ARM_LABEL " kind=joint mechanism=gonio4 axes=a,b,y,z units=deg,deg,mm,mm dof=ry,rz,ty,tz resolution=");
    put_list(res_u, 0);
    put(" min=");
    put_list(min_u, 0);
    put(" max=");
    put_list(max_u, 0);
    put(" speed=");
    put_list(speed_u, 0);
    put(" accel=");
    put_list(accel_u, 0);
    put(" queue=");
    put_u32(QUEUE_MAX);
    put(homed ? " homing=1 homed=1 centre=" : " homing=1 homed=0 centre=");
    for (uint8_t i = 0; i < 3; i++) {
        if (i) put(",");
        put_micro(zero_centre[i]);
    }
    send_reply(protocol);
}

static uint8_t parse_position(char *s, int32_t out[AXES]) {
    uint8_t n = 0;
    char *p = s;
    while (n < AXES) {
        char *q = p;
        while (*q && *q != ',') q++;
        char keep = *q;
        *q = 0;
        uint8_t good = parse_micro(p, &out[n]);
        *q = keep;
        if (!good) return 0;
        n++;
        if (!keep) break;
        p = q + 1;
    }
    return n == AXES;
}

static void cmd_moveto(uint32_t seq) {
    int32_t target[AXES], from[AXES], tol_deg, tol_mm, now[AXES];
    if (argc_ != 7 || !is_arm(argv_[0]) || strcmp(argv_[2], "FROM") != 0 || strcmp(argv_[4], "TOL") != 0 ||
        !parse_position(argv_[1], target) || !parse_position(argv_[3], from) || !parse_micro(argv_[5], &tol_deg) ||
        !parse_micro(argv_[6], &tol_mm) || tol_deg < 0 || tol_mm < 0) {
        err(seq, 3, "MOVETO takes an arm (" ARM_LABEL "), a position, FROM, a position, TOL and two numbers");
        return;
    }
    if (!homed) { err(seq, 9, "arm " ARM_LABEL " not homed: send HOME " ARM_LABEL); return; }
    motion_planned(now);
    uint8_t there = 1, at_from = 1;
    for (uint8_t i = 0; i < AXES; i++) {
        int32_t tol = i < 2 ? tol_deg : tol_mm;
        int32_t here = now[i] * res_u[i];
        int32_t dt = here - target[i], df = here - from[i];
        if (dt > tol || dt < -tol) there = 0;
        if (df > tol || df < -tol) at_from = 0;
    }
    if (there) { /* a repeat of a MOVETO already made: nothing moves */
        remember(seq, S_DONE, 0);
        ok(seq);
        done_line(seq);
        return;
    }
    if (!at_from) {
        remember(seq, S_REFUSED, 8);
        begin_reply("err", seq);
        put(" E8 arm " ARM_LABEL " not at FROM: at ");
        for (uint8_t i = 0; i < AXES; i++) { if (i) put(","); put_micro(now[i] * res_u[i]); }
        send_reply(protocol);
        return;
    }
    segment_t s;
    s.seq = seq;
    s.home = 0;
    for (uint8_t i = 0; i < AXES; i++) {
        if (target[i] < min_u[i] || target[i] > max_u[i]) {
            err(seq, 5, "beyond the soft limits of arm " ARM_LABEL);
            return;
        }
        int32_t d = target[i] - now[i] * res_u[i];
        if (d > MAX_STEP_U || d < -MAX_STEP_U) { err(seq, 4, "step exceeds 10 deg or 10 mm on an axis"); return; }
        /* To the nearest step. */
        s.target[i] = (target[i] + (target[i] >= 0 ? res_u[i] / 2 : -res_u[i] / 2)) / res_u[i];
    }
    if (!motion_push(&s)) { err(seq, 3, "queue full"); return; }
    remember(seq, S_QUEUED, 0);
    ok(seq);
}

static void cmd_home(uint32_t seq) {
    if (argc_ != 1 || !is_arm(argv_[0])) { err(seq, 3, "HOME takes an arm (" ARM_LABEL ")"); return; }
    segment_t s;
    memset(&s, 0, sizeof s);
    s.seq = seq;
    s.home = 1;
    if (!motion_push(&s)) { err(seq, 3, "queue full"); return; }
    remember(seq, S_QUEUED, 0);
    home_seq = seq;
    ok(seq);
}

static void cmd_proj(uint32_t seq) {
    int8_t k = argc_ == 2 ? projector_index(argv_[0]) : -1;
    if (k < 0 || (strcmp(argv_[1], "0") != 0 && strcmp(argv_[1], "1") != 0)) {
        err(seq, 3, "PROJ takes a projector (" PROJECTORS ") and 0 or 1");
        return;
    }
    uint8_t on = argv_[1][0] == '1';
    board_projector((uint8_t)k, on);
    proj_on = (uint8_t)(on ? proj_on | (1 << k) : proj_on & ~(1 << k));
    remember(seq, S_DONE, 0);
    begin_reply("ok", seq);
    if (protocol >= 3) {
        put(" exposures=");
        put_u32(core_exposures);
        put(" t_us=");
        put_u32(ticks_now() * (1000000UL / TICK_HZ));
    }
    send_reply(protocol);
}

static void cmd_trig(uint32_t seq) {
    uint32_t period_ms;
    if (argc_ != 1 || !parse_u32(argv_[0], &period_ms) || period_ms > 60000UL) {
        err(seq, 3, "TRIG takes a period in ms (0: off)");
        return;
    }
    board_lock();
    trigger_period_ticks = period_ms * (TICK_HZ / 1000UL);
    trigger_count = 0;
    board_unlock();
    remember(seq, S_DONE, 0);
    ok(seq);
}

static void halt_reported(const char *why) {
    uint32_t s;
    while ((s = motion_take_halted()) != 0) {
        remember(s, S_CANCELLED, 7);
        begin_reply("err", s);
        put(" E7 ");
        put(why);
        send_reply(protocol);
    }
}

static void enter_alarm(uint8_t reason, const char *why) {
    board_lock();
    motion_halt();
    board_unlock();
    alarm = reason;
    halt_reported(why);
    alarm_line(reason);
}

static void cmd_stop(uint32_t seq) {
    board_lock();
    motion_halt();
    board_unlock();
    halt_reported("stopped");
    motion_clear();
    remember(seq, S_DONE, 0);
    ok(seq);
}

static void cmd_reset(uint32_t seq) {
    alarm = A_NONE;
    motion_clear();
    remember(seq, S_DONE, 0);
    ok(seq);
}

static void handle(char *body) {
    /* "N<seq> CMD args..." */
    if (body[0] != 'N') return;
    if (strncmp(body, "N0 HELLO", 8) == 0 && unsign(body) < 0) { /* signed, and wrong: resend */
        begin_reply("rs", 0);
        send_reply(protocol);
        return;
    }
    char *p = body + 1;
    char *sp = strchr(p, ' ');
    if (!sp) return;
    *sp = 0;
    uint32_t seq;
    if (!parse_u32(p, &seq)) return;
    char *name = sp + 1;
    argc_ = 0;
    char *a = strchr(name, ' ');
    if (a) {
        *a++ = 0;
        while (*a && argc_ < MAX_ARGS) {
            argv_[argc_++] = a;
            char *e = strchr(a, ' ');
            if (!e) break;
            *e = 0;
            a = e + 1;
        }
    }
    board_lock();
    heard_tick = motion_ticks;
    board_unlock();
    if (strcmp(name, "HELLO") == 0) { cmd_hello(seq); return; }
    if (!session) {
        reply_len = 0;
        begin_reply("err", seq);
        put(" E10 no session boot=");
        put(boot_id);
        send_reply(1);
        return;
    }
    outcome_t *o = find(seq);
    if (o && o->state != S_UNKNOWN) { /* seen before: never executed twice, the answer repeated */
        if (o->state == S_REFUSED || o->state == S_CANCELLED) {
            begin_reply("err", seq);
            put(" E");
            put_u32(o->code);
            put(" (repeated)");
            send_reply(protocol);
        } else {
            ok(seq);
            if (o->state == S_DONE) done_line(seq);
        }
        return;
    }
    if (seq == 0) { err(0, 1, "sequence number 0 is for HELLO only"); return; }
    if (seq > last_seq) last_seq = seq;
    if (strcmp(name, "STATUS") == 0) cmd_status(seq);
    else if (strcmp(name, "QUERY") == 0) cmd_query(seq);
    else if (strcmp(name, "PROJ") == 0) cmd_proj(seq);
    else if (strcmp(name, "STOP") == 0) cmd_stop(seq);
    else if (strcmp(name, "RESET") == 0) cmd_reset(seq);
    else if (protocol >= 3 && strcmp(name, "CAPS") == 0) cmd_caps(seq);
    else if (strcmp(name, "MOVE") == 0) err(seq, 3, "MOVE: arm " ARM_LABEL " is a joint arm; send MOVETO");
    else if (protocol >= 3 && (strcmp(name, "MOVETO") == 0 || strcmp(name, "HOME") == 0)) {
        if (alarm) {
            begin_reply("err", seq);
            remember(seq, S_REFUSED, 6);
            put(" E6 alarm ");
            put(alarm_names[alarm]);
            put(": send RESET");
            send_reply(protocol);
        } else if (name[0] == 'M') cmd_moveto(seq);
        else cmd_home(seq);
    } else if (protocol >= 3 && strcmp(name, "TRIG") == 0) cmd_trig(seq);
    else err(seq, 2, "unknown command");
}

static void handle_line(void) {
    if (line_overflow || !line_len) {
        if (line_overflow) {
            begin_reply("rs", last_seq + 1);
            send_reply(protocol);
        }
        return;
    }
    line[line_len] = 0;
    int16_t n = unframe(line, line_len, protocol);
    if (n < 0) {
        /* HELLO always comes in version 1 framing; without a session, a line in any
         * framing is answered (E10). */
        for (uint8_t v = 1; v <= 3 && n < 0; v++)
            if (v != protocol) n = unframe(line, line_len, v);
        const char *sp = strchr(line, ' ');
        uint8_t hello = n >= 0 && sp && strncmp(sp + 1, "HELLO", 5) == 0;
        if (n < 0 || (session && !hello)) {
            begin_reply("rs", last_seq + 1);
            send_reply(protocol);
            return;
        }
    }
    handle(line);
}

void core_poll(void) {
    while (rx_tail != rx_head) {
        uint8_t b = rx[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1) & (RX_RING - 1));
        if (b == '\n') {
            handle_line();
            line_len = line_overflow = 0;
        } else if (line_len < LINE_MAX) {
            line[line_len++] = (char)b;
        } else {
            line_overflow = 1;
        }
    }
    if (estop_pending) {
        estop_pending = 0;
        enter_alarm(A_ESTOP, "emergency stop");
    }
    if (hardstop_pending) {
        hardstop_pending = 0;
        if (alarm != A_HARDSTOP) enter_alarm(A_HARDSTOP, "hardware stop");
    }
    if (motion_home_failed) {
        motion_home_failed = 0;
        enter_alarm(A_HOMING, "homing failed: no reference switch");
    }
    board_lock();
    uint32_t heard = heard_tick;
    board_unlock();
    if (heartbeat_ms && motion_busy() && !alarm && ticks_now() - heard > (uint32_t)heartbeat_ms * (TICK_HZ / 1000UL))
        enter_alarm(A_HEARTBEAT, "heartbeat missed");
    uint32_t s;
    while ((s = motion_take_done()) != 0) {
        outcome_t *o = find(s);
        if (o && o->state != S_CANCELLED) o->state = S_DONE;
        last_done = s;
        if (s == home_seq) homed = 1;
        if (!o || o->state == S_DONE) done_line(s);
    }
    uint32_t cur = motion_current();
    outcome_t *o = cur ? find(cur) : 0;
    if (o && o->state == S_QUEUED) o->state = S_MOVING;
}
