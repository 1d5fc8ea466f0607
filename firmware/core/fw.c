/* The robot's side of the serial protocol: see fw.h for the API, docs/protocol.md for
 * the rules. Each rule's number from that document stands beside the code that keeps it. */
#include "fw.h"

#include <string.h>

#define FW_TWO_PI 6.28318530717958647692f
#define FW_PID_U_MIN (-1.0f)
#define FW_PID_U_MAX 1.0f
#define FW_PID_DERIVATIVE_N 10.0f

/* payload lengths, by type (docs/protocol.md, "Messages") */
#define LEN_HELLO 8u
#define LEN_INFO 42u
#define LEN_COMMAND 9u
#define LEN_SET_GAINS 12u
#define LEN_PING 8u
#define LEN_TELEMETRY 46u
#define LEN_GAINS_ACK 15u
#define LEN_PONG 16u

/* -- little-endian fields, independent of the host's byte order --------------------- */

static void put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static void put_u64(uint8_t *p, uint64_t v) {
    put_u32(p, (uint32_t)v);
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static void put_f32(uint8_t *p, float f) {
    uint32_t v;
    memcpy(&v, &f, 4);
    put_u32(p, v);
}

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static float get_f32(const uint8_t *p) {
    uint32_t v = get_u32(p);
    float f;
    memcpy(&f, &v, 4);
    return f;
}

/* isfinite without <math.h>: an all-ones exponent is inf or NaN */
static int finite_f32(float f) {
    uint32_t v;
    memcpy(&v, &f, 4);
    return (v & 0x7f800000UL) != 0x7f800000UL;
}

/* -- framing --------------------------------------------------------------------------- */

uint16_t fw_crc16(const uint8_t *data, size_t n) {
    /* CRC-16/CCITT-FALSE bitwise: 256 bytes of table are an eighth of a 328P's RAM */
    uint16_t crc = 0xFFFFu;
    size_t i;
    for (i = 0; i < n; i++) {
        uint8_t b;
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t code_at = 0, w = 1, i;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = w++;
            code = 1;
        } else {
            out[w++] = in[i];
            code++;
            if (code == 0xFF) {
                out[code_at] = code;
                code_at = w++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return w;
}

int fw_cobs_decode(uint8_t *buf, size_t n) {
    /* the cobs package's rules exactly (its decode is what hil/protocol.py runs): a code
     * byte of 0, a zero inside a group, or a group running past the end is an error; a
     * group ends in an implied 0 unless it is the last or its code is 0xFF */
    size_t r = 0, w = 0;
    if (n == 0) return 0;
    for (;;) {
        uint8_t code = buf[r];
        size_t end, k;
        if (code == 0) return -1;
        r++;
        end = r + code - 1u;
        if (end > n) return -1;
        for (k = r; k < end; k++) {
            if (buf[k] == 0) return -1;
            buf[w++] = buf[k]; /* w < k always: in place is safe */
        }
        r = end;
        if (r < n) {
            if (code < 0xFF) buf[w++] = 0;
        } else {
            break;
        }
    }
    return (int)w;
}

/* -- transmit ---------------------------------------------------------------------- */

size_t fw_tx_pending(const fw_state_t *fw) { return fw->tx_count; }

/* One message: header | payload | crc, COBS, delimiters, into the ring whole or not at
 * all (a frame cut short would only cost the host a resync, but counts the same). */
static int send_frame(fw_state_t *fw, uint8_t type, const uint8_t *payload, uint8_t len) {
    uint8_t body[FW_MAX_BODY];
    uint8_t wire[FW_MAX_WIRE];
    size_t n, i, at;
    uint16_t crc;
    body[0] = FW_PROTOCOL_VERSION;
    body[1] = type;
    put_u16(body + 2, fw->tx_seq);
    memcpy(body + FW_HEADER_LEN, payload, len);
    crc = fw_crc16(body, FW_HEADER_LEN + len);
    put_u16(body + FW_HEADER_LEN + len, crc);
    wire[0] = 0;
    n = fw_cobs_encode(body, FW_HEADER_LEN + len + FW_CRC_LEN, wire + 1);
    wire[n + 1] = 0;
    n += 2;
    if (FW_TX_CAP - fw->tx_count < n) {
        fw->tx_overruns++;
        return -1; /* the seq is not spent: the host sees no gap for a frame never sent */
    }
    fw->tx_seq++;
    at = (size_t)fw->tx_head + fw->tx_count;
    for (i = 0; i < n; i++) {
        fw->tx[(at + i) % FW_TX_CAP] = wire[i];
    }
    fw->tx_count = (uint16_t)(fw->tx_count + n);
    return 0;
}

size_t fw_tx_take(fw_state_t *fw, uint8_t *buf, size_t cap) {
    size_t n = fw->tx_count < cap ? fw->tx_count : cap, i;
    for (i = 0; i < n; i++) {
        buf[i] = fw->tx[fw->tx_head];
        fw->tx_head = (uint16_t)((fw->tx_head + 1u) % FW_TX_CAP);
    }
    fw->tx_count = (uint16_t)(fw->tx_count - n);
    if (fw->tx_count == 0) fw->tx_head = 0;
    return n;
}

/* -- the wheels ---------------------------------------------------------------------- */

static void pid_clear(fw_state_t *fw) {
    memset(fw->pid, 0, sizeof fw->pid);
}

static void disarm(fw_state_t *fw) {
    fw->armed = 0;
    fw->duty[0] = fw->duty[1] = 0.0f;
    /* docs/protocol.md: SAT is "the duty is at its limit this tick", and a disarmed
     * duty is 0, so SAT is clear while disarmed */
    fw->saturated[0] = fw->saturated[1] = 0;
    pid_clear(fw);
}

void fw_reset(fw_state_t *fw) {
    fw->setpoint[0] = fw->setpoint[1] = 0.0f;
    fw->measured[0] = fw->measured[1] = 0.0f;
    fw->duty[0] = fw->duty[1] = 0.0f;
    fw->counts[0] = fw->counts[1] = 0;
    fw->prev_counts[0] = fw->prev_counts[1] = 0;
    pid_clear(fw);
    fw->last_command_us = 0;
    fw->ticks = 0;
    fw->have_prev_counts = 0;
    fw->have_last_command = 0;
    fw->armed = 0;
    fw->watchdog_tripped = 0;
    fw->saturated[0] = fw->saturated[1] = 0;
}

/* controllers/pid.py's pid_step, which the twin runs on float32: the same operations in the same
 * order, so the twin's duties are this function's to the bit (tests/firmwares/test_firmware_c.py) */
static float pid_step(const fw_config_t *c, float dt, fw_pid_t *st, float error) {
    float d, i_next, pd, hi, lo, integral, u;
    if (c->kd > 0.0f) {
        float kp = c->kp > 1e-12f ? c->kp : 1e-12f;
        float tf = c->kd / (kp * FW_PID_DERIVATIVE_N);
        d = (tf * st->derivative + c->kd * (error - st->prev_error)) / (tf + dt);
    } else {
        d = 0.0f * error;
    }
    i_next = st->integral + c->ki * error * dt;
    pd = c->kp * error + d;
    hi = FW_PID_U_MAX - pd;
    lo = FW_PID_U_MIN - pd;
    /* clamping anti-windup: the integral rises only until the output reaches its limit,
     * and never further while the error pushes that way (it may always move back) */
    if (error > 0.0f && i_next > hi) {
        float m = st->integral > hi ? st->integral : hi;
        integral = i_next < m ? i_next : m;
    } else if (error < 0.0f && i_next < lo) {
        float m = st->integral < lo ? st->integral : lo;
        integral = i_next > m ? i_next : m;
    } else {
        integral = i_next;
    }
    u = c->kp * error + integral + d;
    u = u < FW_PID_U_MIN ? FW_PID_U_MIN : u > FW_PID_U_MAX ? FW_PID_U_MAX : u;
    st->integral = integral;
    st->derivative = d;
    st->prev_error = error;
    return u;
}

void fw_command(fw_state_t *fw, float w_left, float w_right, uint8_t flags, uint64_t now_us) {
    fw->setpoint[0] = w_left;
    fw->setpoint[1] = w_right;
    fw->last_command_us = now_us;
    fw->have_last_command = 1;
    if (!(flags & FW_ENABLE)) {
        disarm(fw); /* rule 3: no ENABLE stops and disarms */
    } else if ((flags & FW_ARM) && !fw->armed) {
        /* rule 3: only ARM arms, and it clears the watchdog's latch */
        fw->armed = 1;
        fw->watchdog_tripped = 0;
        pid_clear(fw);
    }
}

uint8_t fw_set_gains(fw_state_t *fw, float kp, float ki, float kd) {
    if (!(finite_f32(kp) && finite_f32(ki) && finite_f32(kd) && kp >= 0.0f && ki >= 0.0f && kd >= 0.0f)) {
        return FW_GAINS_REJECTED;
    }
    fw->cfg.kp = kp;
    fw->cfg.ki = ki;
    fw->cfg.kd = kd;
    return FW_GAINS_OK;
}

uint16_t fw_status(const fw_state_t *fw) {
    return (uint16_t)((fw->armed ? FW_STATUS_ARMED : 0u) | (fw->watchdog_tripped ? FW_STATUS_WATCHDOG : 0u) |
                      (fw->saturated[0] ? FW_STATUS_SAT_LEFT : 0u) | (fw->saturated[1] ? FW_STATUS_SAT_RIGHT : 0u));
}

uint32_t fw_dropped_frames(const fw_state_t *fw) {
    /* "frames the robot dropped (any reason above)": every reason the decoder counts */
    const fw_rx_stats_t *s = &fw->rx;
    return s->oversize + s->cobs_errors + s->crc_failures + s->version_mismatch + s->unknown_type + s->bad_length;
}

uint32_t fw_overruns(const fw_state_t *fw) { return fw->board_overruns + fw->tx_overruns; }

/* rule 6: the ticks run on the last applied COMMAND, this one included, so a host knows the
 * tick it took effect at and not only the telemetry period; held at 65535 (5.5 min at
 * 200 Hz, long past any watchdog) */
static uint16_t held_u16(uint32_t n) { return (uint16_t)(n > 0xFFFFu ? 0xFFFFu : n); }

int fw_send_telemetry(fw_state_t *fw, uint64_t now_us) {
    uint8_t p[LEN_TELEMETRY];
    put_u64(p, now_us);
    put_u32(p + 8, (uint32_t)fw->counts[0]);
    put_u32(p + 12, (uint32_t)fw->counts[1]);
    put_f32(p + 16, fw->measured[0]);
    put_f32(p + 20, fw->measured[1]);
    put_f32(p + 24, fw->duty[0]);
    put_f32(p + 28, fw->duty[1]);
    put_u16(p + 32, fw->have_last_seq ? fw->last_seq : 0u);
    put_u16(p + 34, (uint16_t)(fw_status(fw) | (fw->rejected ? FW_STATUS_COMMAND_REJECTED : 0u)));
    put_u16(p + 36, (uint16_t)fw_dropped_frames(fw));
    put_u16(p + 38, (uint16_t)fw_overruns(fw));
    put_u16(p + 40, (uint16_t)fw->stale_commands);
    put_u16(p + 42, fw->have_last_seq ? held_u16(fw->ticks - fw->command_tick) : 0u);
    put_u16(p + 44, fw->have_last_seq ? held_u16(fw->previous_ticks) : 0u);
    /* REJECTED reports the setpoints "since the last frame": cleared once it is out */
    if (send_frame(fw, FW_MSG_TELEMETRY, p, LEN_TELEMETRY) != 0) return -1;
    fw->rejected = 0;
    return 0;
}

void fw_tick(fw_state_t *fw, int32_t counts_l, int32_t counts_r, uint64_t now_us, float *duty_l, float *duty_r) {
    float ul = 0.0f, ur = 0.0f;
    fw->ticks++;
    fw->counts[0] = counts_l;
    fw->counts[1] = counts_r;
    if (!fw->have_prev_counts) {
        fw->prev_counts[0] = counts_l;
        fw->prev_counts[1] = counts_r;
        fw->have_prev_counts = 1;
    } else {
        /* differences of wrapping i32 counters: through u32, where wrapping is defined */
        int32_t dl = (int32_t)((uint32_t)counts_l - (uint32_t)fw->prev_counts[0]);
        int32_t dr = (int32_t)((uint32_t)counts_r - (uint32_t)fw->prev_counts[1]);
        fw->measured[0] = (float)dl * fw->rad_s_per_count;
        fw->measured[1] = (float)dr * fw->rad_s_per_count;
        fw->prev_counts[0] = counts_l;
        fw->prev_counts[1] = counts_r;
    }
    /* rule 2: only applied COMMANDs feed the watchdog; strictly longer than watchdog_us.
     * A command stamped after this tick's time (a board that reads the clock for the
     * UART later than for the timer) has waited no time at all, not 2^64 us */
    if (fw->armed && (!fw->have_last_command ||
                      (now_us > fw->last_command_us && now_us - fw->last_command_us > fw->cfg.watchdog_us))) {
        fw->watchdog_tripped = 1;
        disarm(fw);
    }
    if (fw->armed) {
        ul = pid_step(&fw->cfg, fw->dt_s, &fw->pid[0], fw->setpoint[0] - fw->measured[0]);
        ur = pid_step(&fw->cfg, fw->dt_s, &fw->pid[1], fw->setpoint[1] - fw->measured[1]);
        fw->duty[0] = ul;
        fw->duty[1] = ur;
        fw->saturated[0] = (uint8_t)(ul >= FW_PID_U_MAX || ul <= FW_PID_U_MIN);
        fw->saturated[1] = (uint8_t)(ur >= FW_PID_U_MAX || ur <= FW_PID_U_MIN);
    }
    *duty_l = ul;
    *duty_r = ur;
    /* rule 5: every telemetry_every ticks, right after the tick, from the first HELLO on */
    if (fw->telemetry_phase == 0 && fw->streaming) {
        (void)fw_send_telemetry(fw, now_us);
    }
    fw->telemetry_phase = (uint16_t)(fw->telemetry_phase + 1u);
    if (fw->telemetry_phase >= fw->cfg.telemetry_every) fw->telemetry_phase = 0;
}

void fw_sync_telemetry(fw_state_t *fw) { fw->telemetry_phase = 0; }

/* -- receive ------------------------------------------------------------------------ */

static void on_hello(fw_state_t *fw, const uint8_t *hello, size_t len) {
    uint8_t p[LEN_INFO];
    const fw_config_t *c = &fw->cfg;
    fw->streaming = 1;
    fw->have_last_seq = 0; /* rule 1: a new session numbers its commands afresh */
    put_u32(p, FW_LAYOUT_HASH);
    p[4] = FW_VERSION_MAJOR;
    p[5] = FW_VERSION_MINOR;
    put_u16(p + 6, FW_VERSION_PATCH);
    put_u32(p + 8, c->encoder_cpr);
    put_u16(p + 12, c->rate_hz);
    put_u16(p + 14, (uint16_t)(c->rate_hz / c->telemetry_every));
    put_u16(p + 16, (uint16_t)((c->watchdog_us + 500u) / 1000u));
    put_f32(p + 18, c->kp);
    put_f32(p + 22, c->ki);
    put_f32(p + 26, c->kd);
    put_f32(p + 30, c->wheel_limit_rad_s);
    put_f32(p + 34, c->supply_voltage_v);
    /* the HELLO's nonce, echoed byte for byte; 0 for a HELLO of the earlier layouts, which had none */
    memset(p + 38, 0, 4);
    if (len >= LEN_HELLO) memcpy(p + 38, hello + 4, 4);
    (void)send_frame(fw, FW_MSG_INFO, p, LEN_INFO);
}

static void on_command(fw_state_t *fw, uint16_t seq, const uint8_t *p, uint64_t now_us) {
    float wl = get_f32(p), wr = get_f32(p + 4), lim = fw->cfg.wheel_limit_rad_s;
    uint8_t flags = p[8];
    /* rule 1: newer in RFC 1982 arithmetic, 0 < (seq - last) mod 65536 < 32768 */
    if (fw->have_last_seq) {
        uint16_t d = (uint16_t)(seq - fw->last_seq);
        if (d == 0 || d >= 0x8000u) {
            fw->stale_commands++;
            return;
        }
    }
    /* rule 6: how long the COMMAND this one supersedes ran, within this session */
    fw->previous_ticks = fw->have_last_seq ? fw->ticks - fw->command_tick : 0u;
    fw->last_seq = seq;
    fw->have_last_seq = 1;
    /* rule 4: a pair with a setpoint that is not finite is applied as a stop of both
     * wheels (as hil/robot/emulator.py does): one garbled half says the other is suspect */
    if (!(finite_f32(wl) && finite_f32(wr))) {
        fw->rejected = 1;
        wl = wr = 0.0f;
    }
    if (wl > lim || wl < -lim || wr > lim || wr < -lim) {
        fw->rejected = 1;
        wl = wl > lim ? lim : wl < -lim ? -lim : wl;
        wr = wr > lim ? lim : wr < -lim ? -lim : wr;
    }
    if (flags & FW_ARM) fw->arm_seen = 1;
    fw->commands_applied++;
    fw->command_tick = fw->ticks;
    fw_command(fw, wl, wr, flags, now_us);
}

static void on_set_gains(fw_state_t *fw, uint16_t seq, const uint8_t *p) {
    uint8_t a[LEN_GAINS_ACK];
    uint8_t result = fw_set_gains(fw, get_f32(p), get_f32(p + 4), get_f32(p + 8));
    put_u16(a, seq);
    a[2] = result;
    put_f32(a + 3, fw->cfg.kp);
    put_f32(a + 7, fw->cfg.ki);
    put_f32(a + 11, fw->cfg.kd);
    (void)send_frame(fw, FW_MSG_GAINS_ACK, a, LEN_GAINS_ACK);
}

static void on_ping(fw_state_t *fw, const uint8_t *p, uint64_t now_us) {
    uint8_t a[LEN_PONG];
    memcpy(a, p, 8); /* the token, echoed byte for byte */
    put_u64(a + 8, now_us);
    (void)send_frame(fw, FW_MSG_PONG, a, LEN_PONG);
}

/* hil/protocol.py parse_body's order of checks, so the counts by reason agree */
static int on_body(fw_state_t *fw, const uint8_t *body, size_t n, uint64_t now_us) {
    uint8_t type;
    size_t len, want;
    uint16_t seq;
    if (n < FW_HEADER_LEN + FW_CRC_LEN) {
        fw->rx.bad_length++;
        return -1;
    }
    if (fw_crc16(body, n - FW_CRC_LEN) != get_u16(body + n - FW_CRC_LEN)) {
        fw->rx.crc_failures++;
        return -1;
    }
    if (body[0] != FW_PROTOCOL_VERSION) {
        fw->rx.version_mismatch++;
        return -1;
    }
    type = body[1];
    seq = get_u16(body + 2);
    switch (type) {
        case FW_MSG_HELLO: want = LEN_HELLO; break;
        case FW_MSG_INFO: want = LEN_INFO; break;
        case FW_MSG_COMMAND: want = LEN_COMMAND; break;
        case FW_MSG_SET_GAINS: want = LEN_SET_GAINS; break;
        case FW_MSG_PING: want = LEN_PING; break;
        case FW_MSG_TELEMETRY: want = LEN_TELEMETRY; break;
        case FW_MSG_GAINS_ACK: want = LEN_GAINS_ACK; break;
        case FW_MSG_PONG: want = LEN_PONG; break;
        default: fw->rx.unknown_type++; return -1;
    }
    len = n - FW_HEADER_LEN - FW_CRC_LEN;
    /* a HELLO is answered at any length from the hash's 4 bytes on (docs/protocol.md, "How
     * the protocol grows"): a host of another layout always hears an INFO back */
    if (type == FW_MSG_HELLO ? len < 4u : len != want) {
        fw->rx.bad_length++;
        return -1;
    }
    /* a valid frame of a robot-to-host type is a frame (as the Python decoder counts
     * it) that the robot has nothing to do with: an echoing line, say */
    switch (type) {
        case FW_MSG_HELLO: on_hello(fw, body + FW_HEADER_LEN, len); break;
        case FW_MSG_COMMAND: on_command(fw, seq, body + FW_HEADER_LEN, now_us); break;
        case FW_MSG_SET_GAINS: on_set_gains(fw, seq, body + FW_HEADER_LEN); break;
        case FW_MSG_PING: on_ping(fw, body + FW_HEADER_LEN, now_us); break;
        default: break;
    }
    return 0;
}

static int end_of_run(fw_state_t *fw, uint64_t now_us) {
    int n;
    uint8_t len = fw->run_len;
    fw->run_len = 0;
    if (len == 0) return 0; /* the delimiter pair between frames */
    n = fw_cobs_decode(fw->run, len);
    if (n < 0) {
        fw->rx.cobs_errors++;
    } else if (on_body(fw, fw->run, (size_t)n, now_us) == 0) {
        fw->rx.frames++;
        return 1;
    }
    fw->rx.bytes_dropped += len;
    fw->rx.resyncs++;
    return 0;
}

size_t fw_rx_bytes(fw_state_t *fw, const uint8_t *buf, size_t n, uint64_t now_us) {
    size_t i, frames = 0;
    fw->rx.bytes_in += (uint32_t)n;
    for (i = 0; i < n; i++) {
        uint8_t b = buf[i];
        if (fw->discarding) {
            if (b == 0) {
                fw->discarding = 0;
            } else {
                fw->rx.bytes_dropped++;
            }
        } else if (b == 0) {
            frames += (size_t)end_of_run(fw, now_us);
        } else if (fw->run_len == FW_RX_RUN_MAX) {
            /* a 65th byte: the run is dropped whole, and so is the rest up to the next 0x00 */
            fw->rx.bytes_dropped += FW_RX_RUN_MAX + 1u;
            fw->rx.oversize++;
            fw->rx.resyncs++;
            fw->run_len = 0;
            fw->discarding = 1;
        } else {
            fw->run[fw->run_len++] = b;
        }
    }
    return frames;
}

void fw_overrun(fw_state_t *fw, uint32_t n) { fw->board_overruns += n; }

/* -- set up and accessors ------------------------------------------------------------ */

fw_config_t fw_config_default(void) {
    fw_config_t c;
    c.encoder_cpr = 6400u;
    c.rate_hz = 200u;
    c.telemetry_every = 2u;
    c.watchdog_us = 200000UL;
    c.kp = 0.0127f;
    c.ki = 0.1573f;
    c.kd = 0.0f;
    c.wheel_limit_rad_s = 9.9f;
    c.supply_voltage_v = 12.0f;
    return c;
}

int fw_init(fw_state_t *fw, const fw_config_t *cfg) {
    memset(fw, 0, sizeof *fw);
    if (cfg->encoder_cpr == 0 || cfg->rate_hz == 0 || cfg->telemetry_every == 0 ||
        cfg->rate_hz % cfg->telemetry_every != 0 || !finite_f32(cfg->wheel_limit_rad_s) ||
        !(cfg->wheel_limit_rad_s > 0.0f) || !finite_f32(cfg->supply_voltage_v) ||
        !(cfg->supply_voltage_v > 0.0f)) {
        return -1;
    }
    fw->cfg = *cfg;
    if (fw_set_gains(fw, cfg->kp, cfg->ki, cfg->kd) != FW_GAINS_OK) {
        memset(fw, 0, sizeof *fw);
        return -1;
    }
    fw->dt_s = 1.0f / (float)cfg->rate_hz;
    /* twin/firmwares/dspic.py and docs/protocol.md: 2 pi / cpr * rate, in that order */
    fw->rad_s_per_count = FW_TWO_PI / (float)cfg->encoder_cpr * (float)cfg->rate_hz;
    fw_reset(fw);
    return 0;
}

int fw_armed(const fw_state_t *fw) { return fw->armed; }
int fw_watchdog_tripped(const fw_state_t *fw) { return fw->watchdog_tripped; }
int fw_saturated(const fw_state_t *fw, int side) { return fw->saturated[side ? 1 : 0]; }
float fw_measured(const fw_state_t *fw, int side) { return fw->measured[side ? 1 : 0]; }
float fw_duty(const fw_state_t *fw, int side) { return fw->duty[side ? 1 : 0]; }
float fw_setpoint(const fw_state_t *fw, int side) { return fw->setpoint[side ? 1 : 0]; }
int32_t fw_counts(const fw_state_t *fw, int side) { return fw->counts[side ? 1 : 0]; }
uint32_t fw_ticks(const fw_state_t *fw) { return fw->ticks; }
int fw_streaming(const fw_state_t *fw) { return fw->streaming; }
int fw_arm_seen(const fw_state_t *fw) { return fw->arm_seen; }
uint32_t fw_stale_commands(const fw_state_t *fw) { return fw->stale_commands; }
uint32_t fw_commands_applied(const fw_state_t *fw) { return fw->commands_applied; }
void fw_rx_stats(const fw_state_t *fw, fw_rx_stats_t *out) { *out = fw->rx; }
size_t fw_sizeof_state(void) { return sizeof(fw_state_t); }
size_t fw_sizeof_config(void) { return sizeof(fw_config_t); }

int fw_last_command_us(const fw_state_t *fw, uint64_t *out) {
    if (!fw->have_last_command) return -1;
    *out = fw->last_command_us;
    return 0;
}

void fw_pid_state(const fw_state_t *fw, int side, float *integral, float *derivative, float *prev_error) {
    const fw_pid_t *p = &fw->pid[side ? 1 : 0];
    *integral = p->integral;
    *derivative = p->derivative;
    *prev_error = p->prev_error;
}

void fw_gains(const fw_state_t *fw, float *kp, float *ki, float *kd) {
    *kp = fw->cfg.kp;
    *ki = fw->cfg.ki;
    *kd = fw->cfg.kd;
}
